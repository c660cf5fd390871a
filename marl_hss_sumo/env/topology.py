"""Who is whose leader, target-lane leader and target-lane rear vehicle: pure numpy on one step's snapshot.

Lanes are found from lateral positions, not from SUMO's lane ids, because SUMO's neighbour queries do not look
from the ramp onto the main road (docs/architecture.md §4) and a car in the middle of a lane change is in two
lanes at once. A car *occupies* the lateral band its body covers, plus both lanes while it moves between them;
car j is in car i's path when j's occupancy overlaps i's body.

Positions are in the road's frame (docs/shield.md §5a): x is the front bumper's world x, y the road-frame
lateral coordinate ``Simulation`` reports (the ramp lane mapped onto the acceleration lane's band), so one lane
is one band of y along its whole length. Gaps are bumper to bumper.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

LATERAL_MARGIN = 0.25  # [m] bands closer than this count as overlapping: a margin for the sublane steps
NONE = -1  # index of "no vehicle"


@dataclass
class Topology:
    """Per-vehicle neighbour indices (NONE when absent) and bumper gaps (inf when absent)."""

    leader: np.ndarray  # own path (both lanes while moving between them), for the QP
    leader_gap: np.ndarray
    wall_gap: np.ndarray  # to the end of the acceleration lane for cars that may still end there, else inf
    target_lead: np.ndarray
    target_lead_gap: np.ndarray
    target_rear: np.ndarray
    target_rear_gap: np.ndarray
    follower: np.ndarray  # own path, for the regional reward
    physical_leader: np.ndarray  # body overlaps body: the time-headway metric
    physical_gap: np.ndarray
    # cars moving sideways: the leaders in the lane they left and the lane they steer to (more barriers)
    origin_leader: np.ndarray
    origin_leader_gap: np.ndarray
    goal_leader: np.ndarray
    goal_leader_gap: np.ndarray
    any_moving: bool


def _overlaps(lo_a: np.ndarray, hi_a: np.ndarray, lo_b: np.ndarray, hi_b: np.ndarray) -> np.ndarray:
    """(N, M) True where interval a_i overlaps interval b_j."""
    return (lo_a[:, None] < hi_b + LATERAL_MARGIN) & (lo_b < hi_a[:, None] + LATERAL_MARGIN)


def _band(lane_y: np.ndarray, half_width: float, where: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The lateral interval a car centred on ``lane_y`` covers; empty where ``where`` is False."""
    return np.where(where, lane_y - half_width, np.inf), np.where(where, lane_y + half_width, -np.inf)


def _nearest(mask: np.ndarray, gaps: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    masked = np.where(mask, gaps, np.inf)
    index = masked.argmin(axis=1)
    best = masked[rows, index]
    return np.where(best < np.inf, index, NONE), best


def compute_topology(
    x: np.ndarray,
    y: np.ndarray,
    length: np.ndarray,
    half_width: float,
    moving: np.ndarray,
    lane_a_y: np.ndarray,
    lane_b_y: np.ndarray,
    changing: np.ndarray,
    target_y: np.ndarray,
    sees_wall: np.ndarray,
    wall_x: float,
) -> Topology:
    """All arrays length N.

    - A car ``moving`` sideways from the lane centred at ``lane_a_y`` to the one at ``lane_b_y`` (a lane
      change under way, or its abort) occupies both lanes until it settles: followers in either lane treat it
      as their leader. A car's own leader is the nearest car ahead whose occupancy overlaps its body; a moving
      car also gets the leaders in both lanes (``origin_leader``, ``goal_leader``): it may still end up in
      either, so it must stay safe behind both.
    - ``changing`` marks cars whose lane change into the lane at ``target_y`` the lateral rule checks
      (requested or under way): their target-lane lead and rear vehicles are found.
    - Cars marked ``sees_wall`` treat the dead end at ``wall_x`` as a stationary obstacle ahead.
    Values of the lane arrays where the flags are False are ignored. Vectorised over all pairs (N is small).
    """
    n = len(x)
    rows = np.arange(n)
    body_lo, body_hi = y - half_width, y + half_width
    occ_lo, occ_hi = body_lo, body_hi
    if moving.any():
        occ_lo = np.where(moving, np.minimum(body_lo, np.minimum(lane_a_y, lane_b_y) - half_width), body_lo)
        occ_hi = np.where(moving, np.maximum(body_hi, np.maximum(lane_a_y, lane_b_y) + half_width), body_hi)
    ahead_gap = (x - length) - x[:, None]  # [i, j]: j's rear to i's front
    ahead = ahead_gap > -length  # j's front is ahead of i's front
    ahead[rows, rows] = False
    behind_gap = (x[:, None] - length[:, None]) - x  # [i, j]: i's rear to j's front
    behind = ~ahead
    behind[rows, rows] = False

    path = _overlaps(body_lo, body_hi, occ_lo, occ_hi)  # [i, j]: j occupies a lane i's body is in
    leader, leader_gap = _nearest(path & ahead, ahead_gap, rows)
    follower, _ = _nearest(path.T & behind, behind_gap, rows)
    if moving.any():
        # the metric's leader: bodies that overlap, not lanes being entered or left
        bodies = _overlaps(body_lo, body_hi, body_lo, body_hi)
        physical_leader, physical_gap = _nearest(bodies & ahead, ahead_gap, rows)
        (origin_leader, origin_leader_gap), (goal_leader, goal_leader_gap) = (
            _nearest(_overlaps(*_band(lane_y, half_width, moving), occ_lo, occ_hi) & ahead, ahead_gap, rows)
            for lane_y in (lane_a_y, lane_b_y)
        )
    else:
        physical_leader, physical_gap = leader, leader_gap
        origin_leader, goal_leader = np.full(n, NONE), np.full(n, NONE)
        origin_leader_gap, goal_leader_gap = np.full(n, np.inf), np.full(n, np.inf)
    if changing.any():
        target_lo = np.where(changing, target_y - half_width, np.inf)
        target_hi = np.where(changing, target_y + half_width, -np.inf)
        in_target = _overlaps(target_lo, target_hi, occ_lo, occ_hi) & changing[:, None]
        target_lead, target_lead_gap = _nearest(in_target & ahead, ahead_gap, rows)
        target_rear, target_rear_gap = _nearest(in_target & behind, behind_gap, rows)
    else:
        target_lead, target_rear = np.full(n, NONE), np.full(n, NONE)
        target_lead_gap, target_rear_gap = np.full(n, np.inf), np.full(n, np.inf)
    wall_gap = np.where(sees_wall & (x <= wall_x), wall_x - x, np.inf)
    return Topology(
        leader, leader_gap, wall_gap, target_lead, target_lead_gap, target_rear, target_rear_gap, follower,
        physical_leader, physical_gap, origin_leader, origin_leader_gap, goal_leader, goal_leader_gap,
        bool(moving.any()),
    )  # fmt: skip


def compute_topology_small(
    x: np.ndarray,
    y: np.ndarray,
    length: np.ndarray,
    half_width: float,
    moving: np.ndarray,
    lane_a_y: np.ndarray,
    lane_b_y: np.ndarray,
    changing: np.ndarray,
    target_y: np.ndarray,
    sees_wall: np.ndarray,
    wall_x: float,
    followers: bool = True,
) -> Topology:
    """:func:`compute_topology` as plain Python loops over the pairs: the same result, bit for bit (the same
    float operations, ties to the lowest index as ``argmin``), several times faster for the few cars of this
    road (numpy's fixed cost per call dominates 8×8 matrices). ``followers=False`` skips ``follower`` (None).

    The lane arrays must be finite where ``moving`` (``target_y`` where ``changing``), as the env keeps them.
    """
    xs, ys, neg = x.tolist(), y.tolist(), (-length).tolist()
    rear = (x - length).tolist()
    mv, ch = moving.tolist(), changing.tolist()
    n, hw, m, inf = len(xs), half_width, LATERAL_MARGIN, math.inf
    blo = [v - hw for v in ys]
    bhi = [v + hw for v in ys]
    any_moving, any_changing = True in mv, True in ch
    olo, ohi = blo, bhi
    if any_moving:
        la, lb = lane_a_y.tolist(), lane_b_y.tolist()
        olo, ohi = list(blo), list(bhi)
        for i in range(n):
            if mv[i]:
                olo[i] = min(blo[i], min(la[i], lb[i]) - hw)
                ohi[i] = max(bhi[i], max(la[i], lb[i]) + hw)
    ohm = [v + m for v in ohi]  # occupancy top + margin
    bhm = [v + m for v in bhi]  # body top + margin
    others = range(n)
    leader, leader_gap = [NONE] * n, [inf] * n
    follower, follower_gap = [NONE] * n, [inf] * n
    physical, physical_gap = leader, leader_gap
    if any_moving:
        physical, physical_gap = [NONE] * n, [inf] * n
    for i in range(n):
        xi, ri, bloi, bhmi, ohmi, oloi = xs[i], rear[i], blo[i], bhm[i], ohm[i], olo[i]
        lg = fg = pg = inf
        li = fi = pi = NONE
        for j in others:
            if j == i:
                continue
            g = rear[j] - xi
            if g > neg[j]:  # j ahead of i
                if g < lg and bloi < ohm[j] and olo[j] < bhmi:  # j occupies a lane i's body is in
                    lg, li = g, j
                if any_moving and g < pg and bloi < bhm[j] and blo[j] < bhmi:  # bodies overlap
                    pg, pi = g, j
            elif followers:
                b = ri - xs[j]
                if b < fg and blo[j] < ohmi and oloi < bhm[j]:  # i occupies a lane j's body is in
                    fg, fi = b, j
        leader[i], leader_gap[i] = li, lg
        follower[i], follower_gap[i] = fi, fg
        if any_moving:
            physical[i], physical_gap[i] = pi, pg

    def nearest_ahead(i: int, lo: float, hi_m: float) -> tuple[int, float]:
        xi, best, arg = xs[i], inf, NONE
        for j in others:
            if j != i:
                g = rear[j] - xi
                if g > neg[j] and g < best and lo < ohm[j] and olo[j] < hi_m:
                    best, arg = g, j
        return arg, best

    origin, origin_gap, goal, goal_gap = [NONE] * n, [inf] * n, [NONE] * n, [inf] * n
    if any_moving:
        for i in range(n):
            if mv[i]:
                origin[i], origin_gap[i] = nearest_ahead(i, la[i] - hw, (la[i] + hw) + m)
                goal[i], goal_gap[i] = nearest_ahead(i, lb[i] - hw, (lb[i] + hw) + m)
    target_lead, target_lead_gap, target_rear, target_rear_gap = [NONE] * n, [inf] * n, [NONE] * n, [inf] * n
    if any_changing:
        ty = target_y.tolist()
        for i in range(n):
            if ch[i]:
                lo, hi_m = ty[i] - hw, (ty[i] + hw) + m
                target_lead[i], target_lead_gap[i] = nearest_ahead(i, lo, hi_m)
                xi, ri, best, arg = xs[i], rear[i], inf, NONE
                for j in others:
                    if j != i and not rear[j] - xi > neg[j]:  # j behind i
                        b = ri - xs[j]
                        if b < best and lo < ohm[j] and olo[j] < hi_m:
                            best, arg = b, j
                target_rear[i], target_rear_gap[i] = arg, best
    walls = sees_wall.tolist()
    wall_gap = [wall_x - xs[i] if walls[i] and xs[i] <= wall_x else inf for i in range(n)]
    index = np.array(
        [leader, target_lead, target_rear, physical, origin, goal, follower if followers else leader]
    )
    gap = np.array(
        [leader_gap, wall_gap, target_lead_gap, target_rear_gap, physical_gap, origin_gap, goal_gap]
    )
    return Topology(
        index[0], gap[0], gap[1], index[1], gap[2], index[2], gap[3], index[6] if followers else None,
        index[3], gap[4], index[4], gap[5], index[5], gap[6], any_moving,
    )  # fmt: skip
