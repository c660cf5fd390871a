"""Observations (paper §II-B, reference §3): the ego and its nearest vehicles, normalised, flattened.

Rows are [ego, nearest 1..k within the perception range, sorted by |Δx|]; features are
[present, x, y, vx, vy, heading]. The ego row is absolute, the others are relative to the ego (x, y, vx, vy);
heading is every row's own world yaw (the road's direction on its straight sections). Positions are in the road's
frame (x: the front bumper's world x less half a length along the heading; y: road-frame lateral). Not clipped, as
the reference (the ego's x/150 grows to ≈ 6). ``tests/test_meaning.py`` pins a hand-placed scene.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from marl_hss_sumo.scenario import ObservationConfig

FEATURES = ("present", "x", "y", "vx", "vy", "heading")


def observation_space(config: ObservationConfig) -> spaces.Box:
    size = (config.neighbours + 1) * len(FEATURES)
    return spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)


def state_space(config: ObservationConfig, max_agents: int) -> spaces.Box:
    return spaces.Box(-np.inf, np.inf, shape=(max_agents * len(FEATURES) + 1,), dtype=np.float32)


def kinematics(
    x: np.ndarray, y: np.ndarray, speed: np.ndarray, heading: np.ndarray, config: ObservationConfig
):
    """(N, 5) normalised [x, y, vx, vy, heading] of each vehicle, absolute."""
    scale = np.array([config.x_scale, config.y_scale, config.v_scale, config.v_scale, config.heading_scale])
    raw = np.array([x, y, speed * np.cos(heading), speed * np.sin(heading), heading]).T
    return raw / scale


def build_observations(
    kin: np.ndarray, x: np.ndarray, y: np.ndarray, config: ObservationConfig
) -> np.ndarray:
    """(N, (k+1)·6) observations of N vehicles from their absolute kinematics ``kin`` (see :func:`kinematics`)."""
    n, k = len(kin), config.neighbours
    obs = np.zeros((n, k + 1, len(FEATURES)), dtype=np.float32)
    obs[:, 0, 0] = 1.0
    obs[:, 0, 1:] = kin
    if n > 1 and k > 0:
        dx = x[None, :] - x[:, None]
        distance = np.hypot(dx, y[None, :] - y[:, None])
        visible = distance <= config.perception_range
        rows = np.arange(n)
        visible[rows, rows] = False  # not oneself
        order = np.argsort(np.where(visible, np.abs(dx), np.inf), axis=1, kind="stable")[:, :k]
        seen = visible[rows[:, None], order]  # (n, min(k, n))
        neighbours = kin[order]  # (n, m, 5)
        relative = neighbours - kin[:, None, :]
        relative[..., 4] = neighbours[..., 4]  # heading stays each car's own, not ego-relative
        m = order.shape[1]
        obs[:, 1 : m + 1, 0] = seen
        obs[:, 1 : m + 1, 1:] = np.where(seen[..., None], relative, 0.0)
    return obs.reshape(n, -1)
