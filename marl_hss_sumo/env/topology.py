"""The one neighbour search: who is ahead of, behind and beside each car, in its own path and in the lanes it
is changing between or into.

Lanes are found from lateral positions, not from SUMO's lane ids, because SUMO's neighbour queries do not look
from the ramp onto the main road (docs/architecture.md §4) and a car in the middle of a lane change is in two
lanes at once. A car *occupies* the lateral band its body covers, plus both lanes while it moves between them;
car j is in car i's path when j's occupancy overlaps i's body. A background car (an HDV) sends no intention:
off both lane centres, it occupies both lanes it is between (docs/shield.md, "Among human drivers").
"""

from __future__ import annotations

import math

import numpy as np

from marl_hss_sumo.env.state import CAR, LANE_CHANGE, NONE, committed
from marl_hss_sumo.jit import jit, record_dtype

LATERAL_MARGIN = 0.25  # [m] bands closer than this count as overlapping: a margin for the sublane steps

TOPOLOGY = record_dtype([
    ("leader", "i8"), ("leader_gap", "f8"),  # own path (both lanes while moving between them): the barrier
    ("wall_gap", "f8"),  # to the dead end, for cars that may still end there; else inf
    ("target_lead", "i8"), ("target_lead_gap", "f8"), ("target_rear", "i8"), ("target_rear_gap", "f8"),
    ("physical_leader", "i8"), ("physical_gap", "f8"),  # the nearest car whose *body* overlaps: the TH metric
    ("origin_leader", "i8"), ("origin_gap", "f8"), ("goal_leader", "i8"), ("goal_gap", "f8"),  # moving sideways
    ("follower", "i8"),  # own path, for the regional reward
    # behind a target rear that is an HDV between lanes: the nearest car whose body is in the target lane
    ("target_rear2", "i8"), ("target_rear2_gap", "f8"),
    # the nearest HDV between lanes ahead in the own path (cars of either lane may pass it): the barrier
    ("squeezer", "i8"), ("squeezer_gap", "f8"),
])  # fmt: skip
"""Per car (indices into the search's cars, NONE when absent; gaps inf when absent)."""


@jit
def _nearest_ahead(i, lo, hi_m, x, rear, neg, occ_hi_m, occ_lo):
    """The nearest car ahead of i whose occupancy overlaps the band (lo, hi_m - margin)."""
    best, arg = math.inf, NONE
    for j in range(x.shape[0]):
        if j != i:
            g = rear[j] - x[i]
            if g > neg[j] and g < best and lo < occ_hi_m[j] and occ_lo[j] < hi_m:
                best, arg = g, j
    return arg, best


@jit
def neighbours(road, cars, lane_changes, idx, followers, out):
    """The one neighbour search: fills ``out``, a ``TOPOLOGY`` array, for the cars in slots ``idx`` (indices into
    ``idx``). The caller allocates it (numba would rebuild the record dtype to return one, ≈ 40 µs)."""
    n, hw, m, inf = idx.shape[0], road.half_width, LATERAL_MARGIN, math.inf
    x, rear, neg = np.empty(n), np.empty(n), np.empty(n)
    blo, bhi, olo, ohi = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    moving, changing, spread = np.zeros(n, np.bool_), np.zeros(n, np.bool_), np.zeros(n, np.bool_)
    for i in range(n):
        car, change = cars[idx[i]], lane_changes[idx[i]]
        x[i], rear[i], neg[i] = car.x, car.x - car.length, -car.length
        blo[i], bhi[i] = car.y - hw, car.y + hw
        olo[i], ohi[i] = blo[i], bhi[i]
        moving[i], changing[i] = change.goal == change.goal, change.target == change.target
        if moving[i]:  # it occupies both lanes until it settles
            a, b = change.origin, change.goal
            olo[i] = min(blo[i], min(a, b) - hw)
            ohi[i] = max(bhi[i], max(a, b) + hw)
        elif car.background and road.accel_y + road.settle < car.y < road.main_y - road.settle:
            # an HDV off both lane centres is moving between them (its intention is not sent): it occupies both
            # lanes, as an agent does while it moves sideways, so that the cars of either lane see it in time
            olo[i], ohi[i] = min(blo[i], road.accel_y - hw), max(bhi[i], road.main_y + hw)
            spread[i] = True
    ohm, bhm = ohi + m, bhi + m
    for i in range(n):
        o = out[i]
        o.leader = o.follower = o.target_lead = o.target_rear = o.origin_leader = o.goal_leader = NONE
        o.physical_leader = o.target_rear2 = o.squeezer = NONE
        o.target_rear2_gap = o.squeezer_gap = inf
        o.leader_gap = o.wall_gap = o.target_lead_gap = o.target_rear_gap = o.physical_gap = inf
        o.origin_gap = o.goal_gap = fg = inf
        for j in range(n):
            if j == i:
                continue
            g = rear[j] - x[i]
            if g > neg[j]:  # j ahead of i
                # j occupies a lane i's body is in
                if g < o.leader_gap and blo[i] < ohm[j] and olo[j] < bhm[i]:
                    o.leader, o.leader_gap = j, g
                if spread[j] and g < o.squeezer_gap and blo[i] < ohm[j] and olo[j] < bhm[i]:
                    o.squeezer, o.squeezer_gap = j, g
                if g < o.physical_gap and blo[i] < bhm[j] and blo[j] < bhm[i]:  # bodies overlap
                    o.physical_leader, o.physical_gap = j, g
            elif followers:
                g = rear[i] - x[j]
                if g < fg and blo[j] < ohm[i] and olo[i] < bhm[j]:  # i occupies a lane j's body is in
                    o.follower, fg = j, g
        change, y = lane_changes[idx[i]], cars[idx[i]].y
        if moving[i]:  # it may still end up in either lane: it must stay safe behind both leaders
            o.origin_leader, o.origin_gap = _nearest_ahead(
                i, change.origin - hw, (change.origin + hw) + m, x, rear, neg, ohm, olo
            )
            o.goal_leader, o.goal_gap = _nearest_ahead(
                i, change.goal - hw, (change.goal + hw) + m, x, rear, neg, ohm, olo
            )
        if changing[i]:
            lo, hi_m = change.target - hw, (change.target + hw) + m
            o.target_lead, o.target_lead_gap = _nearest_ahead(i, lo, hi_m, x, rear, neg, ohm, olo)
            for j in range(n):
                if j != i and not rear[j] - x[i] > neg[j]:  # j behind i
                    g = rear[i] - x[j]
                    if g < o.target_rear_gap and lo < ohm[j] and olo[j] < hi_m:
                        o.target_rear, o.target_rear_gap = j, g
            if o.target_rear >= 0 and spread[o.target_rear]:
                # an HDV half in the target lane does not hide the target lane's own cars behind it: SUMO lets
                # them pass it, and the lane change must be safe for the nearest of them too
                for j in range(n):
                    if j != i and j != o.target_rear and not rear[j] - x[i] > neg[j]:
                        g = rear[i] - x[j]
                        if g < o.target_rear2_gap and lo < bhm[j] and blo[j] < hi_m:
                            o.target_rear2, o.target_rear2_gap = j, g
        # the dead end matters to cars whose centre may still be on the acceleration lane when they reach it:
        # on it (or on the ramp), steering back to it, or changing lanes but still able to abort
        sees_wall = y < road.band_hi or change.goal == road.accel_y
        if changing[i] and not (moving[i] and committed(change, y)):
            sees_wall = True
        if sees_wall and x[i] <= road.wall_x:
            o.wall_gap = road.wall_x - x[i]


def snapshot_neighbours(road, kinematics) -> np.ndarray:
    """:func:`neighbours` of a bare snapshot (no lane changes under way), e.g. to inspect a moment."""
    n = len(kinematics)
    cars = np.zeros(n, CAR)
    cars["x"], cars["y"], cars["length"] = kinematics.x, kinematics.y, kinematics.length
    lane_changes = np.full(n, np.nan, LANE_CHANGE)
    out = np.empty(n, TOPOLOGY)
    neighbours(road, cars, lane_changes, np.arange(n), False, out)
    return out


@jit
def regional_neighbours(road, cars, lane_changes, idx):
    """After a policy step, for the cars in slots ``idx``: the headway gaps, and the regional reward's
    neighbours (own-path leader and follower; the nearest cars ahead and behind in the other lane family, main
    road against ramp and acceleration lane, within the perception range) into the cars' records."""
    n = idx.shape[0]
    topo = np.empty(n, TOPOLOGY)
    neighbours(road, cars, lane_changes, idx, True, topo)
    for i in range(n):
        car = cars[idx[i]]
        car.headway_gap = topo[i].physical_gap
        family, ahead, behind, ahead_dx, behind_dx = car.y > road.band_hi, NONE, NONE, math.inf, math.inf
        for j in range(n):
            other = cars[idx[j]]
            dx = other.x - car.x
            if (other.y > road.band_hi) != family and abs(dx) <= road.reach:
                if dx > 0:
                    if dx < ahead_dx:
                        ahead_dx, ahead = dx, j
                elif -dx < behind_dx:
                    behind_dx, behind = -dx, j
        leader, follower = topo[i].leader, topo[i].follower  # indices into idx, stored as slots
        car.leader = idx[leader] if leader >= 0 else NONE
        car.follower = idx[follower] if follower >= 0 else NONE
        car.ahead = idx[ahead] if ahead >= 0 else NONE
        car.behind = idx[behind] if behind >= 0 else NONE


@jit
def regional_neighbours_groups(road, cars, lane_changes, idx, starts):
    """:func:`regional_neighbours` of each group's cars ``idx[starts[g]:starts[g + 1]]``."""
    for g in range(starts.shape[0] - 1):
        if starts[g] < starts[g + 1]:
            regional_neighbours(road, cars, lane_changes, idx[starts[g] : starts[g + 1]])
