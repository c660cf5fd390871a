"""The shield over any barrier: scalar compiled functions of one vehicle and its obstacles.

Every longitudinal invariance condition h(t+1) + (eta - 1)·h(t) >= 0 of this shield is one inequality on the
ego's next-step speed v (the only decision variable), of the form

    g(v) = k·v + beta·max(0, v² - w²)  <=  K                                            (*)

with c = cos(psi + beta) of the ego and w = max(0, v_o + a_min·dt) the leader's worst-case next speed. Each
barrier (:mod:`.paper`, :mod:`.braking`; :mod:`.registry` lists them) gives its own k, K, g and v_cbf, and its
target-rear row for the lateral rule; :mod:`.dispatch` picks the one the constants record names.

A car may have several obstacles ahead (its leader, a lane's dead end, the leaders of both lanes while it moves
between them): one *row* each. Each row's feasible set is an interval below its v_cbf, so the exact minimiser
of the one-variable program is the request clipped to the smallest v_cbf over the car's rows. :func:`certify_rows`
is that program for any number of cars and rows; :class:`~marl_hss_sumo.shield.HybridSafetyShield` and the
environment's compiled step both call it. See docs/shield.md for the derivations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from marl_hss_sumo.jit import jit, record, record_dtype

from ..params import ShieldParams
from . import braking, registry
from .common import _max, _min
from .dispatch import barrier_speed, leader_row, lhs, rear_row

CONSTANTS = np.dtype([
    ("dt", "f8"), ("decay", "f8"), ("tau", "f8"), ("x_buff", "f8"), ("a_min", "f8"), ("a_max", "f8"),
    ("brake", "f8"), ("beta", "f8"), ("tolerance", "f8"), ("barrier", "i8"),
])  # fmt: skip
"""The scalars of one shield at one step length, as a numba record (:func:`constants`); ``barrier`` is the
barrier's code (:func:`.registry.code`)."""

RESULT = record_dtype([
    ("v_safe", "f8"), ("v_ref", "f8"), ("v_barrier", "f8"), ("h_lead", "f8"), ("h_lead_next", "f8"),
    ("slack", "f8"), ("intervened", "?"), ("infeasible", "?"), ("lc_allowed", "?"),
    ("h_tl", "f8"), ("h_tl_next", "f8"), ("h_tr", "f8"), ("h_tr_next", "f8"),
])  # fmt: skip
"""Per car: what :func:`certify_rows` returns (``ShieldResult`` documents each field)."""
CLOSED_FORM = np.empty(0)
"""``certify_rows``' ``solved`` when no solver ran: the exact closed form answers."""


def constants(params: ShieldParams, dt: float) -> np.record:
    """The record the kernels read: ``params`` at step length ``dt``."""
    return record(
        CONSTANTS, dt=dt, decay=params.decay, tau=params.tau, x_buff=params.x_buff(dt), a_min=params.a_min,
        a_max=params.a_max, brake=params.brake, tolerance=params.tolerance,
        beta=registry.barrier(params.barrier).beta(params), barrier=registry.code(params.barrier),
    )  # fmt: skip


@jit
def limits(s, v, v_ll):
    """(v_min, v_max, v_ref): the control limits (no reversing: braking stops at a standstill) and the request
    clipped to them."""
    v_min = _max(v + s.a_min * s.dt, 0.0)
    v_max = v + s.a_max * s.dt
    return v_min, v_max, _min(_max(v_ll, v_min), v_max)


@jit
def next_barrier(s, h_now, decay):
    """h(t+1) = (1 - eta)·h(t) + [h(t+1) + (eta - 1)·h(t)] (+inf when nobody is there)."""
    return math.inf if math.isinf(h_now) else (1.0 - s.decay) * h_now + decay


@jit
def rear_check(s, v, c, v_safe, tr_gap, tr_v, tr_tau, tr_brake):
    """(h, h(t+1), the invariance condition) of a target-rear vehicle. One with a reaction time ``tr_tau`` (a
    human driver; nan: a CAV, the barrier's own rule) must stay safe keeping its speed for ``tr_tau`` and then
    braking at ``tr_brake``; no shield keeps a human's barrier from decaying, so it must hold now and at the
    worst-case next state."""
    if tr_tau == tr_tau:  # a human follower: it does not cooperate, its own reaction time and braking
        h_tr, h_tr_next, _ = braking.follower_row(s, tr_gap, tr_v, v, c, v_safe, tr_tau, tr_brake)
        return h_tr, h_tr_next, h_tr_next
    return rear_row(s, tr_gap, tr_v, v, c, v_safe)


@jit
def lane_change(
    s, v, c, v_safe, tl_gap, tl_v, tl_brake, tr_gap, tr_v, tr_tau, tr_brake, tr2_gap, tr2_v, tr2_tau, tr2_brake
):  # fmt: skip
    """Paper Eq. 20-21 at the certified speed: (allowed, h_tl, h_tl(t+1), h_tr, h_tr(t+1)). Both neighbours need
    h(t) >= 0 and the invariance condition (+inf: nobody there). The target lead brakes at worst at
    max(``tl_brake``, |a_min|); the target rear is checked by :func:`rear_check`, and so is a second rear
    (``tr2_*``, gap +inf: none), the target lane's own car behind an HDV that is only half in it."""
    k, w, bound, h_tl = leader_row(s, tl_gap, v, tl_v, c, tl_brake)
    tl_decay = bound - lhs(s, k, w, v_safe)
    h_tr, h_tr_next, tr_decay = rear_check(s, v, c, v_safe, tr_gap, tr_v, tr_tau, tr_brake)
    worst = _min(_min(h_tl, tl_decay), _min(h_tr, tr_decay))
    if tr2_gap < math.inf:
        h_tr2, _, tr2_decay = rear_check(s, v, c, v_safe, tr2_gap, tr2_v, tr2_tau, tr2_brake)
        worst = _min(worst, _min(h_tr2, tr2_decay))
    return worst >= -s.tolerance, h_tl, next_barrier(s, h_tl, tl_decay), h_tr, h_tr_next


@jit
def certify_rows(
    s, v, c, v_ll, owner, gap, lead_v, lead_brake, tl_gap, tl_v, tl_brake, tr_gap, tr_v, tr_tau, tr_brake, tr2_gap,
    tr2_v, tr2_tau, tr2_brake, changing, solved, out,
):  # fmt: skip
    """The shield for n cars (``v``, ``c``, ``v_ll``, the target-lane neighbours and ``changing``: length n) and
    their obstacle rows (``owner``, ``gap``, ``lead_v``, ``lead_brake``: row r is an obstacle ahead of car
    ``owner[r]`` that brakes at worst at max(lead_brake, |a_min|); :func:`lane_change` for the others). A car
    without a row is unconstrained. ``solved``: per car, a solver's answer to use instead of the closed form
    (nan: none), or :data:`CLOSED_FORM`. Writes ``out``, a ``RESULT`` array of length n (the caller's: numba
    would rebuild the record dtype to return one, ≈ 40 µs), the lateral rule evaluated at each car's final v_safe."""
    n = v.shape[0]
    for i in range(n):
        row = out[i]
        row.v_barrier = row.h_lead = row.h_lead_next = math.inf
        row.slack = 0.0
    for r in range(owner.shape[0]):
        row = out[owner[r]]
        k, w, bound, h_now = leader_row(s, gap[r], v[owner[r]], lead_v[r], c[owner[r]], lead_brake[r])
        row.v_barrier = _min(row.v_barrier, barrier_speed(s, k, w, bound))
        row.h_lead = _min(row.h_lead, h_now)
    for i in range(n):
        row = out[i]
        v_min, v_max, row.v_ref = limits(s, v[i], v_ll[i])
        best = _min(row.v_ref, row.v_barrier)
        if solved.shape[0] and solved[i] == solved[i]:
            best = solved[i]
        row.v_safe = _min(_max(best, v_min), v_max)  # below v_min (infeasible): braking at a_min wins
        row.intervened = (row.v_ref - row.v_safe) > s.tolerance  # v_safe <= v_ref: the barrier only lowers
        row.infeasible = row.v_barrier < v_min - s.tolerance
        row.lc_allowed, row.h_tl, row.h_tl_next, row.h_tr, row.h_tr_next = (
            True,
            math.inf,
            math.inf,
            math.inf,
            math.inf,
        )
        if changing[i]:
            row.lc_allowed, row.h_tl, row.h_tl_next, row.h_tr, row.h_tr_next = lane_change(
                s, v[i], c[i], row.v_safe, tl_gap[i], tl_v[i], tl_brake[i], tr_gap[i], tr_v[i], tr_tau[i],
                tr_brake[i], tr2_gap[i], tr2_v[i], tr2_tau[i], tr2_brake[i],
            )  # fmt: skip
    for r in range(owner.shape[0]):  # telemetry at the certified speed
        row = out[owner[r]]
        k, w, bound, h_now = leader_row(s, gap[r], v[owner[r]], lead_v[r], c[owner[r]], lead_brake[r])
        decay = bound - lhs(s, k, w, row.v_safe)
        row.slack = _max(row.slack, _max(-decay, 0.0))  # the barrier shortfall (1 - eta)·h(t) - h(t+1) [m]
        row.h_lead_next = _min(row.h_lead_next, next_barrier(s, h_now, decay))


@jit
def program_rows(s, v, c, v_ll, owner, gap, lead_v, lead_brake):
    """(k, w, K, v_min, v_max, v_ref) of every row, for a solver that takes (*) as data (cvxpy)."""
    rows = owner.shape[0]
    out = np.empty((6, rows))
    for r in range(rows):
        i = owner[r]
        out[0, r], out[1, r], out[2, r], _ = leader_row(s, gap[r], v[i], lead_v[r], c[i], lead_brake[r])
        out[3, r], out[4, r], out[5, r] = limits(s, v[i], v_ll[i])
    return out


@dataclass(frozen=True)
class SpeedConstraint:
    """(*) for N vehicles (one row each), as arrays: :func:`leader_row` and :func:`barrier_speed` vectorised."""

    k: np.ndarray
    beta: float
    w: np.ndarray
    bound: np.ndarray
    """K of (*): +inf where nobody is ahead."""
    h_now: np.ndarray | None = None
    v_cbf: np.ndarray | None = None
    barrier: str = "paper"
    """The barrier's name (the cvxpy program's rows are the barrier's)."""


@jit
def _leader_rows(s, gap, v, lead_v, c, lead_brake):
    out = np.empty((5, gap.shape[0]))
    for i in range(gap.shape[0]):
        k, w, bound, h_now = leader_row(s, gap[i], v[i], lead_v[i], c[i], lead_brake[i])
        out[0, i], out[1, i], out[2, i], out[3, i], out[4, i] = (
            k,
            w,
            bound,
            h_now,
            barrier_speed(s, k, w, bound),
        )
    return out


def leader_constraint(
    params: ShieldParams, dt: float, gap, v_ego, v_leader, cos_heading=1.0, lead_brake=0.0
) -> SpeedConstraint:
    """(*) w.r.t. a vehicle ahead, for arrays (or scalars) of gaps and speeds; ``lead_brake``: the leader's own
    worst-case deceleration where it is harsher than |a_min| (0: |a_min|)."""
    s = constants(params, dt)
    gap, v_ego, v_leader, cos_heading, lead_brake = (
        np.array(a, dtype=float).reshape(-1)
        for a in np.broadcast_arrays(gap, v_ego, v_leader, cos_heading, lead_brake)
    )
    k, w, bound, h_now, v_cbf = _leader_rows(s, gap, v_ego, v_leader, cos_heading, lead_brake)
    return SpeedConstraint(k, float(s["beta"]), w, bound, h_now, v_cbf, params.barrier)


def stopping_excess(v_follower, v_leader, params: ShieldParams):
    """:func:`.braking.stopping_excess` for arrays or scalars."""
    s = constants(params, 1.0)
    return np.vectorize(lambda a, b: braking.stopping_excess(s, a, b), otypes=[float])(v_follower, v_leader)
