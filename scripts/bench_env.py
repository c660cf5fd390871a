"""SUMO steps per second of the co-simulation env against bare SUMO, 8 CAVs, moderate scenario (issue 4).

    python scripts/bench_env.py [--repeats 7] [--episodes 3] [--no-cvxpy] [--no-breakdown]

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

import argparse
import contextlib
import statistics
import time
from collections import defaultdict

import numpy as np

from marl_hss_sumo.env import MergeEnv
from marl_hss_sumo.scenario import draw_spawns, load_scenario

CAVS = 8


def eight_cav_seeds(traffic, count: int, start: int = 0) -> list[int]:
    """The first ``count`` seeds from ``start`` whose spawn draw gives exactly 8 CAVs."""
    seeds, seed = [], start
    while len(seeds) < count:
        if len(draw_spawns(traffic, seed)) == CAVS:
            seeds.append(seed)
        seed += 1
    return seeds


def random_actions(env: MergeEnv, rng: np.random.Generator) -> dict[str, int]:
    draws = rng.integers(0, 5, size=len(env.agents))
    return {agent: int(a) for agent, a in zip(env.agents, draws, strict=True)}


def run_env_episodes(env: MergeEnv, seeds: list[int], record: dict | None = None) -> dict[str, float]:
    """Random-policy episodes on the given seeds' spawns; seconds in ``env.step``, SUMO steps, resets."""
    step_s = reset_s = episode_s = 0.0
    sim_steps = 0
    for seed in seeds:
        spawns = draw_spawns(env.scenario.traffic, seed)
        rng = np.random.default_rng(seed)
        t_episode = time.perf_counter()
        env.reset(seed=seed, options={"spawns": spawns})
        reset_s += time.perf_counter() - t_episode
        t_start = env.sim.time
        if record is not None:
            env.sim._commands = record[seed] = []
        while env.agents:
            actions = random_actions(env, rng)
            t0 = time.perf_counter()
            env.step(actions)
            step_s += time.perf_counter() - t0
        episode_s += time.perf_counter() - t_episode
        sim_steps += round((env.sim.time - t_start) / env.dt)
    return {"step_s": step_s, "sim_steps": sim_steps, "reset_s": reset_s, "episode_s": episode_s}


class _Recorder:
    """Wraps a Simulation's actuation so one (c) episode's SUMO commands can be replayed bare."""

    def __init__(self, sim) -> None:
        self.sim = sim
        sim._commands = None
        set_speeds, move_lateral, step = sim.set_speeds, sim.move_lateral, sim.step

        def rec_set_speeds(names, speeds):
            if sim._commands is not None:
                sim._commands.append(("v", list(names), [float(v) for v in speeds]))
            return set_speeds(names, speeds)

        def rec_move_lateral(name, distance):
            if sim._commands is not None:
                sim._commands.append(("y", name, float(distance)))
            return move_lateral(name, distance)

        def rec_step(*args, **kwargs):
            if sim._commands is not None:
                sim._commands.append(("step",))
            events = step(*args, **kwargs)
            if events.crashes and sim._commands is not None:
                sim._commands.append(("crash",))
            return events

        sim.set_speeds, sim.move_lateral, sim.step = rec_set_speeds, rec_move_lateral, rec_step


def record_commands(scenario, seeds: list[int]) -> dict[int, list]:
    """The SUMO commands of one (c) episode per seed (no crash, so SUMO keeps every car for the replay)."""
    env = MergeEnv(scenario, shield="hss")
    _Recorder(env.sim)
    commands: dict[int, list] = {}
    run_env_episodes(env, seeds, record=commands)
    env.close()
    for seed, log in commands.items():
        if ("crash",) in log:
            raise SystemExit(f"seed {seed} crashed with the shield on: pick other seeds for the bare replay")
    return commands


def run_bare(scenario, seeds: list[int], commands: dict[int, list]) -> dict[str, float]:
    """(a): the recorded commands replayed through libsumo directly (setSpeed, changeSublane, simulationStep)."""
    env = MergeEnv(scenario, shield="none")  # only for its Simulation and its reset (same insertion)
    sim = env.sim
    step_s = 0.0
    sim_steps = 0
    for seed in seeds:
        env.reset(seed=seed, options={"spawns": draw_spawns(scenario.traffic, seed)})
        api = sim.api
        set_speed, change_sublane, simulation_step = (
            api.vehicle.setSpeed,
            api.vehicle.changeSublane,
            api.simulationStep,
        )
        ids = sim._sumo_id  # names -> this episode's SUMO ids, resolved before the clock starts
        log = [
            ("v", [ids[n] for n in e[1]], e[2])
            if e[0] == "v"
            else ("y", ids[e[1]], e[2])
            if e[0] == "y"
            else e
            for e in commands[seed]
        ]
        t0 = time.perf_counter()
        for entry in log:
            kind = entry[0]
            if kind == "v":
                for vid, v in zip(entry[1], entry[2], strict=True):
                    set_speed(vid, v)
            elif kind == "y":
                change_sublane(entry[1], entry[2])
            else:
                simulation_step()
                sim_steps += 1
        step_s += time.perf_counter() - t0
    env.close()
    return {"step_s": step_s, "sim_steps": sim_steps, "reset_s": 0.0, "episode_s": 0.0}


def run_variant(name: str, seeds: list[int]) -> dict[str, float]:
    overrides = ["shield.solver=cvxpy"] if name == "d" else []
    env = MergeEnv(load_scenario("moderate", overrides), shield="none" if name[0] == "b" else "hss")
    run_env_episodes(env, seeds[:1])  # warm-up (cvxpy compiles its problem for each vehicle count)
    result = run_env_episodes(env, seeds)
    env.close()
    return result


# -- where the time goes ------------------------------------------------------------------------------------
class _Timers:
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


class _ApiProxy:
    """libsumo with ``simulationStep`` timed; everything else passes through."""

    def __init__(self, module, timers: _Timers) -> None:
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
    ("kernels.substep", "_simulate"),
    ("_actuate", "_simulate"),
    ("_simulate", None),
    ("_after_step", None),
    ("_observe", None),
    ("_rewards", None),
    ("_infos", None),
    ("_apply_actions", None),
    ("_accumulate", None),
]


def breakdown(seeds: list[int]) -> None:
    from marl_hss_sumo.env import kernels

    timers = _Timers()
    env = MergeEnv(load_scenario("moderate"), shield="hss")
    env.sim.api = _ApiProxy(env.sim.api, timers)
    timers.wrap(kernels, "substep", "kernels.substep")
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


# -- main ---------------------------------------------------------------------------------------------------
LABELS = {
    "a": "(a) bare SUMO (replayed setSpeed/changeSublane)",
    "b": "(b) env, shield off",
    "c": "(c) env, shield on, closed form",
    "d": "(d) env, shield on, cvxpy",
}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--repeats", type=int, default=7, help="rounds over all variants (median reported)")
    parser.add_argument("--episodes", type=int, default=3, help="8-CAV episodes per variant per round")
    parser.add_argument("--no-cvxpy", action="store_true", help="skip (d)")
    parser.add_argument("--no-breakdown", action="store_true", help="skip the per-part breakdown")
    args = parser.parse_args()

    scenario = load_scenario("moderate")
    seeds = eight_cav_seeds(scenario.traffic, args.episodes)
    variants = ["a", "b", "c"] + ([] if args.no_cvxpy else ["d"])
    commands = record_commands(scenario, seeds)
    results: dict[str, list[dict[str, float]]] = {v: [] for v in variants}
    for _ in range(args.repeats):
        for v in variants:
            results[v].append(run_bare(scenario, seeds, commands) if v == "a" else run_variant(v, seeds))

    def median(v: str, key: str, per: str) -> float:
        return statistics.median(r[key] / r[per] for r in results[v])

    us = {v: median(v, "step_s", "sim_steps") * 1e6 for v in variants}
    steps = {v: statistics.median(r["sim_steps"] for r in results[v]) / args.episodes for v in variants}
    print(f"moderate, {CAVS} CAVs, random policy, seeds {seeds}, median of {args.repeats} rounds × "
          f"{args.episodes} episodes")  # fmt: skip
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
            episode = f"{statistics.median(r['episode_s'] for r in results[v]) / args.episodes * 1e3:11.1f}"
        print(
            f"{LABELS[v]:<50}{1e6 / us[v]:13,.0f}{us[v]:9.1f}{us[v] / us['a']:7.2f}{best[v]:9.1f}"
            f"{best[v] / best['a']:8.2f}{steps[v]:9.0f}{episode}"
        )
    resets = statistics.median(r["reset_s"] for r in results["c"]) / args.episodes * 1e3
    print(f"reset (c): {resets:.2f} ms per episode; ms/episode = reset + env.step + the random policy")
    if not args.no_breakdown:
        with contextlib.suppress(KeyboardInterrupt):
            breakdown(seeds)


if __name__ == "__main__":
    main()
