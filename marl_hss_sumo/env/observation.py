"""Observations (paper §II-B): the ego and its nearest vehicles, normalised, flattened.

Rows are [ego, nearest 1..k within the perception range, sorted by |Δx|]; features are
[present, x, y, vx, vy, heading]. The ego row is absolute, the others are relative to the ego (x, y, vx, vy);
heading is every row's own world yaw (the road's direction on its straight sections). Positions are in the road's
frame (x: the front bumper's world x less half a length along the heading; y: road-frame lateral). Not clipped, as
the reference (the ego's x/150 grows to ≈ 6). The rows are assembled by
:func:`marl_hss_sumo.env.kernels.observations`; ``tests/test_meaning.py`` pins a hand-placed scene.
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
