"""Observations (paper §II-B): the ego and its nearest vehicles, normalised, flattened.

Rows are [ego, nearest 1..k within the perception range, sorted by |Δx|]; a row's columns are the named features
of :data:`FEATURES`, in that order: ``present`` (1 in a row that holds a car), then each feature's raw value of
the car divided by its scale (a setting of the scenario's ``observation`` section, or a number). The ego row is
absolute; in the other rows a ``relative`` feature is the car's less the ego's, the others each car's own.
Positions are in the road's frame (x: the front bumper's world x less half a length along the heading; y:
road-frame lateral); heading is the world yaw (the road's direction on its straight sections). Not clipped, as
the reference (the ego's x/150 grows to ≈ 6). The rows are assembled by :func:`observations`;
``tests/test_meaning.py`` pins a hand-placed scene.

Adding a feature is one :class:`Feature` entry in :data:`FEATURES` (its name, raw value, scale and whether it is
relative); the spaces, the state and the compiled kernel follow the table.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from gymnasium import spaces

from marl_hss_sumo.jit import jit
from marl_hss_sumo.scenario import ObservationConfig

Raw = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Feature:
    """One column of an observation row: ``raw(x, y, speed, heading)`` of every car (arrays, road frame, SI
    units), divided by ``scale`` (the name of an ``ObservationConfig`` setting, or a number); ``relative``: the
    other cars' rows hold it less the ego's."""

    name: str
    raw: Raw
    scale: str | float
    relative: bool = True

    def scale_of(self, config: ObservationConfig) -> float:
        return getattr(config, self.scale) if isinstance(self.scale, str) else float(self.scale)


PRESENT = "present"  # every row's first column: 1 where the row holds a car, else the row is zeros
KINEMATICS = (
    Feature("x", lambda x, y, speed, heading: x, "x_scale"),
    Feature("y", lambda x, y, speed, heading: y, "y_scale"),
    Feature("vx", lambda x, y, speed, heading: speed * np.cos(heading), "v_scale"),
    Feature("vy", lambda x, y, speed, heading: speed * np.sin(heading), "v_scale"),
    Feature("heading", lambda x, y, speed, heading: heading, "heading_scale", relative=False),
)
"""The features after ``present``, in column order."""
FEATURES = (PRESENT, *(feature.name for feature in KINEMATICS))
"""The names of a row's columns."""
RELATIVE = np.array([feature.relative for feature in KINEMATICS])
""":func:`observations`' ``relative``: per kinematic column, whether the other cars' rows hold it less the ego's."""


def observation_space(config: ObservationConfig) -> spaces.Box:
    size = (config.neighbours + 1) * len(FEATURES)
    return spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)


def state_space(config: ObservationConfig, max_agents: int) -> spaces.Box:
    return spaces.Box(-np.inf, np.inf, shape=(max_agents * len(FEATURES) + 1,), dtype=np.float32)


def kinematics(
    x: np.ndarray, y: np.ndarray, speed: np.ndarray, heading: np.ndarray, config: ObservationConfig
):
    """(N, len(KINEMATICS)) the normalised :data:`KINEMATICS` of each vehicle, absolute."""
    scale = np.array([feature.scale_of(config) for feature in KINEMATICS])
    raw = np.array([feature.raw(x, y, speed, heading) for feature in KINEMATICS]).T
    return raw / scale


def of_cars(cars: np.ndarray, config: ObservationConfig) -> tuple[np.ndarray, np.ndarray]:
    """(x of each car's centre, its normalised :func:`kinematics`) of the car records ``cars``."""
    centre = cars["x"] - 0.5 * cars["length"] * np.cos(cars["heading"])
    return centre, kinematics(centre, cars["y"], cars["speed"], cars["heading"], config)


def state(kin: np.ndarray, alive: np.ndarray, progress: np.ndarray) -> np.ndarray:
    """The global state of B episodes, float32 (B, state_dim): per slot (present, its kinematics or zeros), then
    the episode's ``progress``; ``kin`` (B, pool, features) and ``alive`` (B, pool) per slot."""
    batch, n = alive.shape
    out = np.empty((batch, n * (1 + kin.shape[2]) + 1), np.float32)
    rows = out[:, :-1].reshape(batch, n, -1)  # a view: each episode's slots, one row each
    rows[:, :, 0] = alive
    np.multiply(kin, alive[:, :, None], out=rows[:, :, 1:], casting="same_kind")  # in float64, then cast
    out[:, -1] = progress
    return out


@jit
def observations_groups(kin, x, y, k, reach, relative, starts):
    """:func:`observations` of each group's rows ``starts[g]:starts[g + 1]`` of the arrays, stacked."""
    obs = np.zeros((kin.shape[0], (k + 1) * (kin.shape[1] + 1)), np.float32)
    for g in range(starts.shape[0] - 1):
        a, b = starts[g], starts[g + 1]
        if a < b:
            obs[a:b] = observations(kin[a:b], x[a:b], y[a:b], k, reach, relative)
    return obs


@jit
def observations(kin, x, y, k, reach, relative):
    """float32 (n, (k+1)·(1 + kin's columns)): the ego row [1, kin], then the k visible cars (within ``reach``)
    nearest in |Δx| (ties: the lower index first), [1, kin, less the ego's where ``relative``]; absent rows zero."""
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
            for f in range(features - 1):
                obs[i, base + 1 + f] = kin[j, f] - kin[i, f] if relative[f] else kin[j, f]
    return obs
