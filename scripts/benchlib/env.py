"""SUMO steps per second of the co-simulation env against bare SUMO, 8 CAVs, moderate scenario.

    python scripts/bench.py env [--repeats 7] [--episodes 3] [--no-cvxpy] [--no-breakdown]

In one process (one libsumo simulation at a time, each closed before the next opens), interleaved over
``--repeats`` rounds of ``--episodes`` episodes each (the same spawns, 8 CAVs, for every variant):

  (a) bare SUMO   the same 8 CAVs driven by SUMO alone: the speeds (setSpeed) and lateral moves (changeSublane)
                  that (c) commanded, replayed with no getters, no Python model: the floor
  (b) shield off  ``MergeEnv(shield="none")``, random policy
  (c) shield on   ``MergeEnv(shield="hss")``, closed form (the default), random policy
  (d) cvxpy       (c) with ``shield.solver=cvxpy``

Steps/s count SUMO steps and time only ``env.step`` (the reset is reported separately, as is the cost of a whole
episode: reset + 100 policy steps + the random policy). Reported: the median over the rounds, and the ratio of
time per SUMO step to (a) measured in the same run; "best": the fastest round of each (on a shared machine the
least disturbed one). Then one instrumented run of (c) says where the time of one
SUMO step goes (each part's exclusive time; the instrumentation itself adds ≈ 0.3 µs per wrapped call).
"""

from __future__ import annotations

import contextlib
import statistics
import time
from collections import defaultdict

from benchlib.episodes import CAVS, eight_cav_seeds, run_env_episodes
from benchlib.replay import record_commands, replay_bare
from marl_hss_sumo.env import MergeEnv
from marl_hss_sumo.scenario import load_scenario


def run_variant(name: str, seeds: list[int]) -> dict[str, float]:
    overrides = ["shield.solver=cvxpy"] if name == "d" else []
    env = MergeEnv(load_scenario("moderate", overrides), shield="none" if name[0] == "b" else "hss")
    run_env_episodes(env, seeds[:1])  # warm-up (cvxpy compiles its problem for each vehicle count)
    result = run_env_episodes(env, seeds)
    env.close()
    return result


# -- where the time goes ------------------------------------------------------------------------------------
class Timers:
    """Inclusive seconds and calls of wrapped functions, by label."""

    def __init__(self) -> None:
        self.inclusive: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)

    def wrap(self, owner, attr: str, label: str) -> None:
        func = getattr(owner, attr, None)
        if func is None:
            return
        inclusive, calls, clock = self.inclusive, self.calls, time.perf_counter

        def timed(*args, **kwargs):
            t0 = clock()
            try:
                return func(*args, **kwargs)
            finally:
                inclusive[label] += clock() - t0
                calls[label] += 1

        setattr(owner, attr, timed)


class ApiProxy:
    """libsumo with ``simulationStep`` timed; everything else passes through."""

    def __init__(self, module, timers: Timers) -> None:
        self._module = module
        timers.wrap(self, "_simulation_step", "libsumo simulationStep")
        self.simulationStep = self._simulation_step

    def _simulation_step(self):
        return self._module.simulationStep()

    def __getattr__(self, name):
        return getattr(self._module, name)


# (label, parent label or None): exclusive time = inclusive - children's inclusive
PARTS = [
    ("libsumo simulationStep", "Simulation.step"),
    ("Simulation.step", "_simulate"),
    ("Simulation.kinematics", None),  # in _simulate and _after_step, counted in both
    ("Simulation.set_speeds", "_actuate"),
    ("Simulation.move_lateral", "_actuate"),
    ("motion.substep_groups", "_simulate"),
    ("_actuate", "_simulate"),
    ("_simulate", None),
    ("_after_step", None),
    ("_observe", None),
    ("_rewards", None),
    ("infos", None),
    ("apply_actions", None),
    ("_account", None),
]


def breakdown(seeds: list[int]) -> None:
    from marl_hss_sumo.env import merge_env, motion

    timers = Timers()
    env = MergeEnv(load_scenario("moderate"), shield="hss")
    env.sim.api = ApiProxy(env.sim.api, timers)
    timers.wrap(motion, "substep_groups", "motion.substep_groups")
    for attr in ("apply_actions", "infos"):  # the stages that are the concern modules' functions
        timers.wrap(merge_env, attr, attr)
    for attr in ("step", "kinematics", "set_speeds", "move_lateral"):
        timers.wrap(env.sim, attr, f"Simulation.{attr}")
    for label, _ in PARTS:
        if label.startswith("_"):
            timers.wrap(env, label, label)
    run_env_episodes(env, seeds[:1])  # warm-up
    timers.inclusive.clear()
    timers.calls.clear()
    result = run_env_episodes(env, seeds)
    env.close()
    steps = result["sim_steps"]
    exclusive = dict(timers.inclusive)
    for label, parent in PARTS:
        if parent is not None and label in exclusive and parent in exclusive:
            exclusive[parent] -= exclusive[label]
    accounted = sum(exclusive.values())
    total = result["step_s"]
    print(f"\nwhere one SUMO step goes: (c) shield on, closed form; {steps} SUMO steps, "
          f"{total / steps * 1e6:.1f} µs per SUMO step in env.step (instrumented)")  # fmt: skip
    print(f"  {'part':<28}{'µs/SUMO step':>13}{'share':>8}{'calls/SUMO step':>17}")
    rows = [(label, exclusive[label]) for label, _ in PARTS if label in exclusive]
    rows.append(("rest of MergeEnv.step", total - accounted))
    for label, seconds in rows:
        calls = timers.calls.get(label)
        per = f"{calls / steps:17.2f}" if calls else " " * 17
        print(f"  {label:<28}{seconds / steps * 1e6:13.1f}{seconds / total:8.1%}{per}")


# -- the table ----------------------------------------------------------------------------------------------
LABELS = {
    "a": "(a) bare SUMO (replayed setSpeed/changeSublane)",
    "b": "(b) env, shield off",
    "c": "(c) env, shield on, closed form",
    "d": "(d) env, shield on, cvxpy",
}


def run(repeats: int = 7, episodes: int = 3, cvxpy: bool = True, with_breakdown: bool = True) -> None:
    scenario = load_scenario("moderate")
    seeds = eight_cav_seeds(scenario.traffic, episodes)
    variants = ["a", "b", "c"] + (["d"] if cvxpy else [])
    commands = record_commands(scenario, seeds)
    results: dict[str, list[dict[str, float]]] = {v: [] for v in variants}
    for _ in range(repeats):
        for v in variants:
            results[v].append(replay_bare(scenario, seeds, commands) if v == "a" else run_variant(v, seeds))

    def median(v: str, key: str, per: str) -> float:
        return statistics.median(r[key] / r[per] for r in results[v])

    us = {v: median(v, "step_s", "sim_steps") * 1e6 for v in variants}
    steps = {v: statistics.median(r["sim_steps"] for r in results[v]) / episodes for v in variants}
    print(f"moderate, {CAVS} CAVs, random policy, seeds {seeds}, median of {repeats} rounds × "
          f"{episodes} episodes")  # fmt: skip
    best = {v: min(r["step_s"] / r["sim_steps"] for r in results[v]) * 1e6 for v in variants}
    header = (
        f"{'variant':<50}{'SUMO steps/s':>13}{'µs/step':>9}{'× (a)':>7}{'best µs':>9}{'best ×':>8}"
        f"{'steps/ep':>9}{'ms/episode':>11}"
    )
    print(header)
    print("-" * len(header))
    for v in variants:
        if v == "a":
            episode = ""
        else:
            episode = f"{statistics.median(r['episode_s'] for r in results[v]) / episodes * 1e3:11.1f}"
        print(
            f"{LABELS[v]:<50}{1e6 / us[v]:13,.0f}{us[v]:9.1f}{us[v] / us['a']:7.2f}{best[v]:9.1f}"
            f"{best[v] / best['a']:8.2f}{steps[v]:9.0f}{episode}"
        )
    resets = statistics.median(r["reset_s"] for r in results["c"]) / episodes * 1e3
    print(f"reset (c): {resets:.2f} ms per episode; ms/episode = reset + env.step + the random policy")
    if with_breakdown:
        with contextlib.suppress(KeyboardInterrupt):
            breakdown(seeds)
