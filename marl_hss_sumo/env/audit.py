"""Built-in policies and the safety audit (`marl-hss-sumo stress`): seeded episodes, collisions, headways."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from marl_hss_sumo.env.merge_env import FASTER, LANE_LEFT, MergeEnv

Policy = Callable[[MergeEnv, np.random.Generator], dict[str, int]]


def random_policy(env: MergeEnv, rng: np.random.Generator) -> dict[str, int]:
    return {agent: int(rng.integers(env.action_space(agent).n)) for agent in env.agents}


def aggressive_policy(env: MergeEnv, rng: np.random.Generator) -> dict[str, int]:
    """Always faster; on the acceleration lane, change into the main lane whenever it may start."""
    return {agent: LANE_LEFT if env.merge_possible(agent) else FASTER for agent in env.agents}


POLICIES: dict[str, Policy] = {"random": random_policy, "aggressive": aggressive_policy}


@dataclass
class AuditResult:
    scenario: str
    shield: str
    barrier: str
    policy: str
    episodes: int
    collisions: int
    episodes_with_collision: int
    crash_kinds: dict[str, int]
    min_time_headway: float
    shield_interventions: int
    infeasible_qps: int
    lane_change_aborts: int
    merge_rate: float
    avg_speed: float
    sim_steps: int
    sim_steps_per_s: float

    def as_dict(self) -> dict[str, object]:
        data = dict(self.__dict__)
        if not math.isfinite(self.min_time_headway):
            data["min_time_headway"] = None
        return data


def run_audit(env: MergeEnv, policy: str, episodes: int, seed: int = 0) -> AuditResult:
    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; use one of {sorted(POLICIES)}")
    act = POLICIES[policy]
    totals = {"collisions": 0, "crashed": 0, "interventions": 0, "infeasible": 0, "aborts": 0, "sim_steps": 0}
    kinds = {"rear-end": 0, "side": 0, "lane-end": 0}
    min_th, merge_rates, speeds = math.inf, [], []
    start = time.perf_counter()
    for episode in range(episodes):
        rng = np.random.default_rng([seed, episode])
        env.reset(seed=seed + episode)
        while env.agents:
            env.step(act(env, rng))
        metrics = env.episode_metrics()
        totals["collisions"] += int(metrics["crashes"])
        totals["crashed"] += int(metrics["crashed"])
        totals["interventions"] += int(metrics["shield_interventions"])
        totals["infeasible"] += int(metrics["infeasible_qps"])
        totals["aborts"] += int(metrics["lane_change_aborts"])
        totals["sim_steps"] += int(metrics["policy_steps"]) * env.scenario.simulation.policy_period
        for kind, key in (
            ("rear-end", "crashes_rear_end"),
            ("side", "crashes_side"),
            ("lane-end", "crashes_lane_end"),
        ):
            kinds[kind] += int(metrics[key])
        min_th = min(min_th, metrics["min_time_headway"])
        merge_rates.append(metrics["merge_rate"])
        speeds.append(metrics["avg_speed"])
    elapsed = time.perf_counter() - start
    return AuditResult(
        scenario=env.scenario.name,
        shield=env.shield_mode,
        barrier=env.scenario.shield.barrier if env.shield_mode == "hss" else "-",
        policy=policy,
        episodes=episodes,
        collisions=totals["collisions"],
        episodes_with_collision=totals["crashed"],
        crash_kinds=kinds,
        min_time_headway=min_th,
        shield_interventions=totals["interventions"],
        infeasible_qps=totals["infeasible"],
        lane_change_aborts=totals["aborts"],
        merge_rate=float(np.mean(merge_rates)) if merge_rates else math.nan,
        avg_speed=float(np.mean(speeds)) if speeds else math.nan,
        sim_steps=totals["sim_steps"],
        sim_steps_per_s=totals["sim_steps"] / elapsed if elapsed > 0 else math.nan,
    )
