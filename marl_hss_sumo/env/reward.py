"""The reward (paper Eq. 1-2): per car, the local reward as a sum of named terms, and the regional reward that
averages the local ones over each car and its neighbours.

Each term is a compiled function of the same arguments (the constants ``r`` and ``road``, the car's record,
whether it crashed in this step, its centre's x) that returns its weighted value. :data:`TERMS` names them in
summation order and :func:`local_terms` calls them in that order; adding a term is one function, its name in
:data:`TERMS`, its call in :func:`local_terms`, and its weight in :data:`REWARD` (:func:`reward_constants`).
"""

from __future__ import annotations

import math

import numpy as np

from marl_hss_sumo.env.state import NONE
from marl_hss_sumo.jit import jit, record
from marl_hss_sumo.scenario import RewardConfig
from marl_hss_sumo.sumo import network as road_network

MIN_GAP_FOR_LOG = 0.1  # [m] the headway log is undefined at contact; clamp so the cost stays finite

REWARD = np.dtype([
    ("lo", "f8"), ("span", "f8"), ("collision", "f8"), ("high_speed", "f8"), ("headway", "f8"),
    ("merging_lane", "f8"), ("tau_h", "f8"), ("scale", "f8"), ("cap", "f8"), ("min_gap", "f8"), ("end_x", "f8"),
])  # fmt: skip
"""The reward's constants: each term's weight (the field named after it) and the terms' own settings."""


def reward_constants(config: RewardConfig) -> np.void:
    """The reward kernel's record of a scenario's ``reward`` section."""
    lo, hi = config.reward_speed_range
    return record(
        REWARD, lo=lo, span=hi - lo, collision=config.collision, high_speed=config.high_speed,
        headway=config.headway, merging_lane=config.merging_lane, tau_h=config.headway_time,
        scale=config.merging_lane_scale, cap=config.headway_cap, min_gap=MIN_GAP_FOR_LOG,
        end_x=road_network.MERGE_END_X,
    )  # fmt: skip


@jit
def collision(r, road, car, crashed, centre):
    """A penalty for a crash in this step."""
    return -r.collision * (1.0 if crashed else 0.0)


@jit
def high_speed(r, road, car, crashed, centre):
    """The speed's place in the reward speed range, clipped to [0, 1]."""
    return r.high_speed * min(max((car.speed - r.lo) / r.span, 0.0), 1.0)


@jit
def headway(r, road, car, crashed, centre):
    """A cost of a time headway below ``tau_h``: log(gap / (tau_h·v)) when negative (the gap clamped to
    [min_gap, cap], so the log stays finite)."""
    v = car.speed
    gap = max(min(car.headway_gap, r.cap), r.min_gap)  # > 0: the log stays finite
    log_headway = math.log(gap / (r.tau_h * max(v, 1e-9))) if v > 0 else 0.0
    return r.headway * min(0.0, log_headway)


@jit
def merging_lane(r, road, car, crashed, centre):
    """A cost of staying on the acceleration lane, growing towards its end."""
    d = centre - r.end_x
    return r.merging_lane * (-math.exp(-(d * d) / r.scale) if car.lane == road.accel else 0.0)


TERMS = ("collision", "high_speed", "headway", "merging_lane")
"""The local reward's terms, in summation order: :func:`local_terms`' order."""


@jit
def local_terms(r, road, car, crashed, centre):
    """The value of each term of :data:`TERMS` for one car, in that order."""
    return (
        collision(r, road, car, crashed, centre),
        high_speed(r, road, car, crashed, centre),
        headway(r, road, car, crashed, centre),
        merging_lane(r, road, car, crashed, centre),
    )


@jit
def rewards(r, road, cars, slots, crashed, centre):
    """Paper Eq. 1-2 for the cars in ``slots``: (terms (len(TERMS), n) in :data:`TERMS` order, local, regional).
    The local reward sums the terms in that order; the regional reward averages the local ones over each car and
    its neighbours among ``slots``."""
    n = slots.shape[0]
    terms, local = np.empty((len(TERMS), n)), np.empty(n)
    for i in range(n):
        values = local_terms(r, road, cars[slots[i]], crashed[i], centre[slots[i]])
        total = values[0]
        terms[0, i] = total
        for k in range(1, len(values)):
            terms[k, i] = values[k]
            total += values[k]
        local[i] = total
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
