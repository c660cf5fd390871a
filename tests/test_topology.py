"""The pure-Python neighbour search agrees with the numpy reference, bit for bit (no SUMO needed)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from marl_hss_sumo.env.topology import NONE, Topology, compute_topology, compute_topology_small

LANES = (-2.0, -6.0, -10.0)
FIELDS = tuple(f.name for f in dataclasses.fields(Topology) if f.name != "any_moving")  # the arrays


def _random_case(rng: np.random.Generator, n: int):
    x = rng.uniform(300.0, 440.0, n)
    if n > 2:  # exact ties and near-ties in position
        x[1] = x[0]
        x[2] = np.nextafter(x[0], np.inf)
    length = np.full(n, 5.0) if rng.random() < 0.5 else rng.uniform(3.0, 12.0, n)
    y = rng.choice(LANES, n) + rng.choice([0.0, 0.0, 0.3, -0.3, 1.1, -1.9, 2.0], n)
    moving = rng.random(n) < 0.4
    lane_a = np.where(moving, rng.choice(LANES, n), np.nan)
    lane_b = np.where(moving, rng.choice(LANES, n), np.nan)
    changing = (rng.random(n) < 0.4) | moving
    target_y = np.where(changing, rng.choice(LANES, n), np.nan)
    sees_wall = rng.random(n) < 0.5
    return x, y, length, 1.0, moving, lane_a, lane_b, changing, target_y, sees_wall, 420.0


@pytest.mark.parametrize("seed", range(300))
def test_small_topology_is_the_numpy_reference(seed):
    rng = np.random.default_rng(seed)
    args = _random_case(rng, int(rng.integers(1, 11)))
    if seed % 7 == 0:  # nobody changing lanes: the fast branches
        args = (*args[:4], np.zeros_like(args[4]), *args[5:7], np.zeros_like(args[7]), *args[8:])
    reference, small = compute_topology(*args), compute_topology_small(*args)
    for name in FIELDS:
        expected, got = getattr(reference, name), getattr(small, name)
        assert got.dtype == expected.dtype and got.tobytes() == expected.tobytes(), name
    assert small.any_moving == reference.any_moving
    assert compute_topology_small(*args, followers=False).follower is None


def test_small_topology_simple_platoon():
    x = np.array([100.0, 130.0, 160.0])
    flags = np.zeros(3, dtype=bool)
    nan = np.full(3, np.nan)
    y = np.full(3, -2.0)
    topo = compute_topology_small(x, y, np.full(3, 5.0), 1.0, flags, nan, nan, flags, nan, flags, 420.0)
    assert topo.leader.tolist() == [1, 2, NONE] and topo.follower.tolist() == [NONE, 0, 1]
    assert topo.leader_gap.tolist() == [25.0, 25.0, np.inf]
