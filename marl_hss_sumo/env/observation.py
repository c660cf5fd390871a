"""Observations (paper §II-B): the ego and its nearest vehicles, normalised, flattened.

Rows are [ego, nearest 1..k within the perception range, sorted by |Δx|]; features are
[present, x, y, vx, vy, heading]. The ego row is absolute, the others are relative to the ego (x, y, vx, vy);
heading is every row's own world yaw (the road's direction on its straight sections). Positions are in the road's
frame (x: the front bumper's world x less half a length along the heading; y: road-frame lateral). Not clipped, as
the reference (the ego's x/150 grows to ≈ 6). The rows are assembled by
:func:`observations`; ``tests/test_meaning.py`` pins a hand-placed scene.
"""

from __future__ import annotations

import math

import numpy as np
from gymnasium import spaces

from marl_hss_sumo.jit import jit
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


@jit
def observations_groups(kin, x, y, k, reach, starts):
    """:func:`observations` of each group's rows ``starts[g]:starts[g + 1]`` of the arrays, stacked."""
    obs = np.zeros((kin.shape[0], (k + 1) * (kin.shape[1] + 1)), np.float32)
    for g in range(starts.shape[0] - 1):
        a, b = starts[g], starts[g + 1]
        if a < b:
            obs[a:b] = observations(kin[a:b], x[a:b], y[a:b], k, reach)
    return obs


@jit
def observations(kin, x, y, k, reach):
    """float32 (n, (k+1)·6): the ego row [1, kin], then the k visible cars (within ``reach``) nearest in |Δx|
    (ties: the lower index first), [1, kin relative to the ego, own heading]; absent rows zero."""
    n, features = kin.shape[0], kin.shape[1] + 1
    obs = np.zeros((n, (k + 1) * features), np.float32)
    keys, order = np.empty(n), np.empty(n, np.int64)
    for i in range(n):
        obs[i, 0] = 1.0
        for f in range(features - 1):
            obs[i, 1 + f] = kin[i, f]
        seen = 0  # visible cars, kept sorted by (|dx|, index): insertion sort of at most n - 1
        for j in range(n):
            dx = x[j] - x[i]
            if j != i and k > 0 and math.hypot(dx, y[j] - y[i]) <= reach:
                key, pos = abs(dx), seen
                while pos > 0 and keys[pos - 1] > key:
                    keys[pos], order[pos] = keys[pos - 1], order[pos - 1]
                    pos -= 1
                keys[pos], order[pos] = key, j
                seen += 1
        for c in range(min(seen, k)):
            j, base = order[c], (c + 1) * features
            obs[i, base] = 1.0
            for f in range(features - 2):
                obs[i, base + 1 + f] = kin[j, f] - kin[i, f]
            obs[i, base + features - 1] = kin[j, features - 2]  # heading stays each car's own
    return obs
