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
relative); the spaces, the state and the compiled kernel follow the table. A feature behind an ``option`` (a
bool of the scenario's ``observation`` section) is a column only where that option is on: :data:`CONNECTED`, 1
for a connected car (a CAV) and 0 for a human-driven one, which only mixed scenarios turn on, so the pure-CAV
observation stays the paper's.

The nearest vehicles are of both kinds: every car on the road is a candidate row, and only the agents (the
``ego`` rows of :func:`observations_of`) get an observation.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from gymnasium import spaces

from marl_hss_sumo.jit import jit
from marl_hss_sumo.scenario import ObservationConfig

Raw = Callable[..., np.ndarray]


@dataclass(frozen=True)
class Feature:
    """One column of an observation row: ``raw(x, y, speed, heading, agent)`` of every car (arrays, road frame,
    SI units; ``agent`` the cars' kinds, True for a CAV), divided by ``scale`` (the name of an
    ``ObservationConfig`` setting, or a number); ``relative``: the other cars' rows hold it less the ego's;
    ``option``: the ``ObservationConfig`` switch that adds the column (None: always there)."""

    name: str
    raw: Raw
    scale: str | float
    relative: bool = True
    option: str | None = None

    def used(self, config: ObservationConfig) -> bool:
        return self.option is None or bool(getattr(config, self.option))

    def scale_of(self, config: ObservationConfig) -> float:
        return getattr(config, self.scale) if isinstance(self.scale, str) else float(self.scale)


PRESENT = "present"  # every row's first column: 1 where the row holds a car, else the row is zeros
CONNECTED = Feature(
    "connected",
    lambda x, y, speed, heading, agent: agent.astype(float),
    1.0,
    relative=False,
    option="connected",
)
"""1 for a connected car (a CAV: it shares its state over V2X), 0 for a human-driven one; behind
``observation.connected``, which the mixed scenarios turn on."""
KINEMATICS = (
    Feature("x", lambda x, y, speed, heading, agent: x, "x_scale"),
    Feature("y", lambda x, y, speed, heading, agent: y, "y_scale"),
    Feature("vx", lambda x, y, speed, heading, agent: speed * np.cos(heading), "v_scale"),
    Feature("vy", lambda x, y, speed, heading, agent: speed * np.sin(heading), "v_scale"),
    Feature("heading", lambda x, y, speed, heading, agent: heading, "heading_scale", relative=False),
    CONNECTED,
)
"""The features after ``present``, in column order (those behind an option only where it is on)."""
FEATURES = (PRESENT, *(feature.name for feature in KINEMATICS if feature.option is None))
"""The names of a row's columns with every option off (the paper's observation): :func:`features` of a config."""
RELATIVE = np.array([feature.relative for feature in KINEMATICS if feature.option is None])
""":func:`observations`' ``relative`` with every option off: per kinematic column, whether the other cars' rows
hold it less the ego's (:func:`relative` of a config)."""


def used(config: ObservationConfig) -> tuple[Feature, ...]:
    """The features after ``present`` that ``config`` observes, in column order."""
    return tuple(feature for feature in KINEMATICS if feature.used(config))


def features(config: ObservationConfig) -> tuple[str, ...]:
    """The names of a row's columns under ``config``."""
    return (PRESENT, *(feature.name for feature in used(config)))


def relative(config: ObservationConfig) -> np.ndarray:
    """Per kinematic column under ``config``: whether the other cars' rows hold it less the ego's."""
    return np.array([feature.relative for feature in used(config)])


def observation_space(config: ObservationConfig) -> spaces.Box:
    size = (config.neighbours + 1) * len(features(config))
    return spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)


def state_space(config: ObservationConfig, max_agents: int) -> spaces.Box:
    return spaces.Box(-np.inf, np.inf, shape=(max_agents * len(features(config)) + 1,), dtype=np.float32)


def kinematics(
    x: np.ndarray, y: np.ndarray, speed: np.ndarray, heading: np.ndarray, config: ObservationConfig,
    agent: np.ndarray | None = None,
):  # fmt: skip
    """(N, kinematic columns) the normalised features of :func:`used` of each vehicle, absolute; ``agent``: the
    cars' kinds (default: all CAVs)."""
    if agent is None:
        agent = np.ones(np.shape(x), bool)
    columns = used(config)
    scale = np.array([feature.scale_of(config) for feature in columns])
    raw = np.array([feature.raw(x, y, speed, heading, agent) for feature in columns]).T
    return raw / scale


def of_cars(cars: np.ndarray, config: ObservationConfig) -> tuple[np.ndarray, np.ndarray]:
    """(x of each car's centre, its normalised :func:`kinematics`) of the car records ``cars``."""
    centre = cars["x"] - 0.5 * cars["length"] * np.cos(cars["heading"])
    return centre, kinematics(centre, cars["y"], cars["speed"], cars["heading"], config, ~cars["background"])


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
def observations_groups(kin, x, y, k, reach, relative, starts, ego):
    """:func:`observations_of` of each group's rows ``starts[g]:starts[g + 1]`` of the arrays, stacked: one row
    per ``ego`` row, in order."""
    egos = 0
    for i in range(ego.shape[0]):
        egos += ego[i]
    obs = np.zeros((egos, (k + 1) * (kin.shape[1] + 1)), np.float32)
    out = 0
    for g in range(starts.shape[0] - 1):
        a, b = starts[g], starts[g + 1]
        if a < b:
            part = observations_of(kin[a:b], x[a:b], y[a:b], k, reach, relative, ego[a:b])
            obs[out : out + part.shape[0]] = part
            out += part.shape[0]
    return obs


@jit
def observations(kin, x, y, k, reach, relative):
    """:func:`observations_of` with every row an ego."""
    return observations_of(kin, x, y, k, reach, relative, np.ones(kin.shape[0], np.bool_))


@jit
def observations_of(kin, x, y, k, reach, relative, ego):
    """float32 (egos, (k+1)·(1 + kin's columns)), one row per ``ego`` row, in order: the ego row [1, kin], then
    the k visible cars among all rows (within ``reach``) nearest in |Δx| (ties: the lower index first), [1, kin,
    less the ego's where ``relative``]; absent rows zero."""
    n, features = kin.shape[0], kin.shape[1] + 1
    egos = 0
    for i in range(n):
        egos += ego[i]
    obs = np.zeros((egos, (k + 1) * features), np.float32)
    keys, order = np.empty(n), np.empty(n, np.int64)
    row = -1
    for i in range(n):
        if not ego[i]:
            continue
        row += 1
        obs[row, 0] = 1.0
        for f in range(features - 1):
            obs[row, 1 + f] = kin[i, f]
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
            obs[row, base] = 1.0
            for f in range(features - 1):
                obs[row, base + 1 + f] = kin[j, f] - kin[i, f] if relative[f] else kin[j, f]
    return obs
