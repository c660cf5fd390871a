"""What human drivers cost: episodes/s and SUMO steps/s of a scenario against the share of HDVs in its traffic.

    python scripts/bench.py mixed [--shares 0 0.25 0.5 0.75] [--rounds 5] [--episodes 8] [--scenario moderate]

The real path: ``MergeEnv(load_scenario(SCENARIO, ["traffic.hdv.share=S"]), shield="hss")`` (the scenario's
barrier), random-policy episodes on the seeds 0 … ``--episodes``-1, the same seeds for every share, so every
share draws the same cars on the same spawns and only turns a share of them into HDVs (SUMO drives those: Krauss
and SL2015 with SUMO's own safety on, no setSpeed, no shield row of their own, but still neighbours, leaders and
obstacles of the CAVs). One libsumo simulation at a time, each share's env opened, warmed up by one episode that
is not timed, and closed in turn; the shares interleaved over ``--rounds`` rounds (each round in another order)
so that the machine's load falls on all alike. Reported per share: the CAVs and HDVs per episode, the SUMO steps
per episode (a crash ends one early), episodes/s (the whole episode: reset, 100 policy steps, the random policy),
SUMO steps/s (``env.step`` alone), each with its ratio to the first share (0: pure-CAV traffic) measured in the
same run, and the reset's ms (random drivers, sigma > 0, make every reset reload SUMO); each the median over the
rounds.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from benchlib.episodes import random_actions
from marl_hss_sumo.env import MergeEnv
from marl_hss_sumo.scenario import load_scenario


def episodes(env, seeds: list[int]) -> dict[str, float]:
    """Random-policy episodes on ``seeds``: seconds of the whole episodes and of ``env.step``, SUMO steps, and the
    CAVs and HDVs that the resets placed."""
    episode_s = step_s = reset_s = 0.0
    sim_steps = cavs = hdvs = 0
    for seed in seeds:
        rng = np.random.default_rng(seed)
        t_episode = time.perf_counter()
        env.reset(seed=seed)
        reset_s += time.perf_counter() - t_episode
        cavs, hdvs = cavs + len(env.agents), hdvs + len(env.sim.background)
        t_start = env.sim.time
        while env.agents:
            actions = random_actions(env, rng)
            t0 = time.perf_counter()
            env.step(actions)
            step_s += time.perf_counter() - t0
        episode_s += time.perf_counter() - t_episode
        sim_steps += round((env.sim.time - t_start) / env.dt)
    return {
        "episode_s": episode_s,
        "step_s": step_s,
        "reset_s": reset_s,
        "sim_steps": sim_steps,
        "cavs": cavs,
        "hdvs": hdvs,
    }


def measure(scenario: str, share: float, seeds: list[int], warm_up: bool) -> dict[str, float]:
    env = MergeEnv(load_scenario(scenario, [f"traffic.hdv.share={share:g}"]), shield="hss")
    try:
        if warm_up:
            episodes(env, seeds[:1])
        return episodes(env, seeds)
    finally:
        env.close()


def run(shares: list[float], rounds: int = 5, n_episodes: int = 8, scenario: str = "moderate") -> list[dict]:
    """The table's rows (also printed), one per share in the order given; the first is the ratios' base."""
    seeds = list(range(n_episodes))
    results: dict[float, list[dict[str, float]]] = {s: [] for s in shares}
    for r in range(rounds):
        order = shares[r % len(shares) :] + shares[: r % len(shares)]  # each round starts at another share
        for share in order:
            results[share].append(measure(scenario, share, seeds, warm_up=True))
    rows = []
    for share in shares:
        runs = results[share]
        rows.append({
            "share": share,
            "cavs": runs[0]["cavs"] / n_episodes,
            "hdvs": runs[0]["hdvs"] / n_episodes,
            "sim_steps": statistics.median(x["sim_steps"] for x in runs) / n_episodes,
            "episodes_per_s": statistics.median(n_episodes / x["episode_s"] for x in runs),
            "steps_per_s": statistics.median(x["sim_steps"] / x["step_s"] for x in runs),
            "reset_ms": statistics.median(x["reset_s"] for x in runs) / n_episodes * 1e3,
        })  # fmt: skip
    base = rows[0]
    print(f"{scenario}, shield hss (the scenario's barrier), random policy, seeds 0-{n_episodes - 1}, "
          f"median of {rounds} interleaved rounds")  # fmt: skip
    print(f"| HDV share | CAVs / episode | HDVs / episode | SUMO steps / episode | episodes/s | × share "
          f"{base['share']:g} | SUMO steps/s (env.step) | × share {base['share']:g} | reset [ms] |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for row in rows:
        print(f"| {row['share']:g} | {row['cavs']:.2f} | {row['hdvs']:.2f} | {row['sim_steps']:.0f} "
              f"| {row['episodes_per_s']:.2f} "
              f"| {row['episodes_per_s'] / base['episodes_per_s']:.2f} | {row['steps_per_s']:.0f} "
              f"| {row['steps_per_s'] / base['steps_per_s']:.2f} | {row['reset_ms']:.0f} |")  # fmt: skip
    return rows
