"""Who is whose leader, target-lane leader and target-lane rear vehicle: pure numpy on one step's snapshot.

Lanes are found from lateral positions, not from SUMO's lane ids, because SUMO's neighbour queries do not look
from the ramp onto the main road (SUMO_PROBE §3) and a car in the middle of a lane change is in two lanes at
once. A car *occupies* the lateral band its body covers, plus its target lane's centre band while it changes
lanes; car j is in car i's path when j's occupancy overlaps i's.

x is the front bumper (SUMO's position); gaps are bumper to bumper.
"""

from __future__ import annotations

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
    )  # fmt: skip
