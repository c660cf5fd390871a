"""Seeded random-policy episodes on the real env, timed in ``env.step`` alone.

Imports nothing of the package but ``MergeEnv``'s methods and ``draw_spawns``, so that ``bench against`` can run
it on another commit's package too.
"""

from __future__ import annotations

import time

import numpy as np

from marl_hss_sumo.scenario import draw_spawns

CAVS = 8


def eight_cav_seeds(traffic, count: int, start: int = 0) -> list[int]:
    """The first ``count`` seeds from ``start`` whose spawn draw gives exactly 8 CAVs."""
    seeds, seed = [], start
    while len(seeds) < count:
        if len(draw_spawns(traffic, seed)) == CAVS:
            seeds.append(seed)
        seed += 1
    return seeds


def random_actions(env, rng: np.random.Generator) -> dict[str, int]:
    draws = rng.integers(0, 5, size=len(env.agents))
    return {agent: int(a) for agent, a in zip(env.agents, draws, strict=True)}


def run_env_episodes(env, seeds: list[int], recorder=None) -> dict[str, float]:
    """Random-policy episodes on the given seeds (the spawns their reset draws); seconds in ``env.step``, SUMO
    steps, seconds in the resets and in the whole episodes. A :class:`~benchlib.replay.CommandRecorder` of the env's
    simulation keeps each episode's commands in ``recorder.episodes[seed]``."""
    step_s = reset_s = episode_s = 0.0
    sim_steps = 0
    for seed in seeds:
        rng = np.random.default_rng(seed)
        if recorder is not None:
            recorder.stop()  # a reset's commands belong to no episode
        t_episode = time.perf_counter()
        env.reset(seed=seed)
        reset_s += time.perf_counter() - t_episode
        t_start = env.sim.time
        if recorder is not None:
            recorder.start(seed)
        while env.agents:
            actions = random_actions(env, rng)
            t0 = time.perf_counter()
            env.step(actions)
            step_s += time.perf_counter() - t0
        episode_s += time.perf_counter() - t_episode
        sim_steps += round((env.sim.time - t_start) / env.dt)
    if recorder is not None:
        recorder.stop()
    return {"step_s": step_s, "sim_steps": sim_steps, "reset_s": reset_s, "episode_s": episode_s}
