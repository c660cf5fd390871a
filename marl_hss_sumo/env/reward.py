"""Reward (paper Eq. 1–2, reference §5): collision, high speed, headway cost, merging-lane cost.

r_i = -w_c·crashed + w_v·clip((v - 10)/20, 0, 1) + w_m·r_m + w_h·min(0, ln(d / (τ_h·v)))
with r_m = -exp(-(x - 420)² / 1000) on the acceleration lane. The agent's training reward averages r over
the ego and its neighbouring CAVs (leader and follower in its own path and in the other lane family).
d is the bumper gap to the physical leader (the paper's Δx; the reference used centres), capped.
"""

from __future__ import annotations

import numpy as np

from marl_hss_sumo.scenario import RewardConfig

MIN_GAP_FOR_LOG = 0.1  # [m] the headway log is undefined at contact; clamp so the cost stays finite
TERMS = ("collision", "high_speed", "headway", "merging_lane")  # local_rewards' terms, in summation order


def local_rewards(
    config: RewardConfig,
    speed: np.ndarray,
    centre_x: np.ndarray,
    on_accel_lane: np.ndarray,
    headway_gap: np.ndarray,
    crashed: np.ndarray,
    merge_end_x: float,
) -> dict[str, np.ndarray]:
    """Weighted terms per vehicle; their sum is the local reward."""
    lo, hi = config.reward_speed_range
    speed_term = np.minimum(np.maximum((speed - lo) / (hi - lo), 0.0), 1.0)  # np.clip, without its overhead
    merging = np.where(
        on_accel_lane, -np.exp(-((centre_x - merge_end_x) ** 2) / config.merging_lane_scale), 0.0
    )
    gap = np.maximum(np.minimum(headway_gap, config.headway_cap), MIN_GAP_FOR_LOG)
    # gap >= MIN_GAP_FOR_LOG > 0 and the divisor > 0: the log's argument is finite and positive
    log_headway = np.where(speed > 0, np.log(gap / (config.headway_time * np.maximum(speed, 1e-9))), 0.0)
    weighted = (
        -config.collision * crashed.astype(float),
        config.high_speed * speed_term,
        config.headway * np.minimum(0.0, log_headway),
        config.merging_lane * merging,
    )
    return dict(zip(TERMS, weighted, strict=True))


def regional_average(local: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """Mean of the local rewards over each vehicle and its neighbours (``neighbours``: (N, K), -1 = none)."""
    valid = neighbours >= 0
    values = np.where(valid, local[np.where(valid, neighbours, 0)], 0.0)
    return (local + values.sum(axis=1)) / (1 + valid.sum(axis=1))
