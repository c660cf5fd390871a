"""The reward (paper Eq. 1-2): per car, the local reward's terms, and the regional reward that averages the local
ones over each car and its neighbours.
"""

from __future__ import annotations

import math

import numpy as np

from marl_hss_sumo.env.state import NONE
from marl_hss_sumo.jit import jit

REWARD = np.dtype([
    ("lo", "f8"), ("span", "f8"), ("collision", "f8"), ("high_speed", "f8"), ("headway", "f8"),
    ("merging_lane", "f8"), ("tau_h", "f8"), ("scale", "f8"), ("cap", "f8"), ("min_gap", "f8"), ("end_x", "f8"),
])  # fmt: skip


@jit
def rewards(r, road, cars, slots, crashed, centre):
    """Paper Eq. 1-2 for the cars in ``slots``: (terms (4, n) in ``reward.TERMS`` order, local, regional).
    The regional reward averages the local ones over each car and its neighbours among ``slots``."""
    n = slots.shape[0]
    terms, local = np.empty((4, n)), np.empty(n)
    for i in range(n):
        car = cars[slots[i]]
        v, d = car.speed, centre[slots[i]] - r.end_x
        gap = max(min(car.headway_gap, r.cap), r.min_gap)  # > 0: the log stays finite
        log_headway = math.log(gap / (r.tau_h * max(v, 1e-9))) if v > 0 else 0.0
        terms[0, i] = -r.collision * (1.0 if crashed[i] else 0.0)
        terms[1, i] = r.high_speed * min(max((v - r.lo) / r.span, 0.0), 1.0)
        terms[2, i] = r.headway * min(0.0, log_headway)
        terms[3, i] = r.merging_lane * (-math.exp(-(d * d) / r.scale) if car.lane == road.accel else 0.0)
        local[i] = terms[0, i] + terms[1, i] + terms[2, i] + terms[3, i]
    position = np.full(cars.shape[0] + 1, NONE, np.int64)  # slot -> index in ``slots``; the extra entry: none
    for i in range(n):
        position[slots[i]] = i
    regional = np.empty(n)
    for i in range(n):
        car, total, count = cars[slots[i]], local[i], 1
        for slot in (car.leader, car.follower, car.ahead, car.behind):
            j = position[slot]
            if j >= 0:
                total, count = total + local[j], count + 1
        regional[i] = total / count
    return terms, local, regional
