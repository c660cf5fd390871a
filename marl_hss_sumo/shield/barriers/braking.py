"""``braking`` (our extension): H = Δx - tau·v_e - x_buff - max(0, v_e² - v_o²)/(2|a_min|), evaluated at the
*true* next state (v, w).

In (*), k = c·dt + tau and beta = 1/(2|a_min|). g is convex and increasing on v >= 0, so (*) is an interval
[0, v_cbf] with a closed form, and the program stays convex for cvxpy (a second-order cone). The target-rear
vehicle's barrier is evaluated at the present and at the worst-case next state (it accelerates at a_max).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from marl_hss_sumo.jit import jit

from .common import BIG, CvxpyRows, _max, _min, worst_speed

if TYPE_CHECKING:
    from ..params import ShieldParams


def decay(params: ShieldParams) -> float:
    """The CBF decay rate: ``braking_eta``."""
    return params.braking_eta


def beta(params: ShieldParams) -> float:
    """The quadratic coefficient of (*): 1/(2|a_min|)."""
    return 1.0 / (2.0 * params.brake)


@jit
def excess(v_follower, v_leader, brake):
    """max(0, v_f² - v_l²)/(2·brake): how much further the follower needs to stop when both brake at ``brake``."""
    return _max(v_follower * v_follower - v_leader * v_leader, 0.0) / (2.0 * brake)


@jit
def stopping_excess(s, v_follower, v_leader):
    """max(0, v_f² - v_l²)/(2|a_min|): how much further the follower needs to stop when both brake at a_min."""
    return excess(v_follower, v_leader, s.brake)


@jit
def leader_row(s, gap, v, lead_v, c, lead_brake):
    """(k, w, K, H(t)) of (*) w.r.t. a vehicle ``gap`` ahead at speed ``lead_v`` (gap = +inf: none, K = +inf) that
    brakes at worst at D = max(``lead_brake``, |a_min|).

    With D > |a_min| the stopping excess is max(0, v²/(2|a_min|) - v_o²/(2D)) = beta·max(0, v² - rho·v_o²),
    rho = |a_min|/D, so the returned w (the speed whose square enters g) is w·sqrt(rho); K keeps the true w."""
    w = worst_speed(s, lead_v, lead_brake)
    if lead_brake > s.brake:  # a leader that brakes harder than the ego can (docs/shield.md §5d)
        rho = s.brake / lead_brake
        reserve = s.tau * v + _max(v * v - rho * lead_v * lead_v, 0.0) / (2.0 * s.brake)
        bound = s.decay * (gap - s.x_buff) + s.dt * w + (1.0 - s.decay) * reserve
        return c * s.dt + s.tau, w * math.sqrt(rho), bound, gap - s.x_buff - reserve
    reserve = s.tau * v + stopping_excess(s, v, lead_v)  # the speed-dependent part of x_safe now
    # K = Δx + dt·w - x_buff - (1 - eta)·H(t), regrouped so that Δx = +inf gives K = +inf (not inf - inf)
    bound = s.decay * (gap - s.x_buff) + s.dt * w + (1.0 - s.decay) * reserve
    return c * s.dt + s.tau, w, bound, gap - s.x_buff - reserve


@jit
def lhs(s, k, w, v):
    """g(v) of (*): k·v + beta·max(0, v² - w²)."""
    return k * v + s.beta * _max(0.0, v * v - w * w)


@jit
def barrier_speed(s, k, w, bound):
    """v_cbf: the largest v >= 0 with g(v) <= K (negative when none, +inf when unconstrained)."""
    v_linear = bound / k
    if math.isinf(bound):
        return math.inf
    # g is linear below w and quadratic above; the quadratic root is >= v_linear exactly when v_linear <= w
    # (g <= its linear part there), so the answer is the smaller of the two
    constant = 2.0 * (s.beta * w * w + _min(bound, BIG))
    discriminant = _max(k * k + 2.0 * s.beta * constant, 0.0)
    return _min(v_linear, constant / (k + math.sqrt(discriminant)))  # cancellation-free root form


@jit
def rear_row(s, gap, v_rear, v, c, v_next):
    """(H(t), H(t+1), H(t+1) + (eta - 1)·H(t)) of the target-rear vehicle ``gap`` behind the ego, the ego moving
    at ``v_next``: a follower that reacts after tau and brakes at |a_min|, behind an ego braking at |a_min|."""
    return follower_row(s, gap, v_rear, v, c, v_next, s.tau, s.brake)


@jit
def follower_row(s, gap, v_rear, v, c, v_next, tau, brake):
    """:func:`rear_row` for a follower that keeps its speed for ``tau`` and then brakes at ``brake``, behind an ego
    that brakes no harder than ``brake``: x_safe = tau·v_r + x_buff + max(0, v_r² - v_e²)/(2·brake), the rear
    vehicle accelerating at a_max over the step. With (tau, |a_min|) it is the CAV follower's row; with a human
    driver's (tau, decel), the rule for a human follower (docs/shield.md, among human drivers)."""
    v_rear_next = v_rear + s.a_max * s.dt
    closing = s.dt * (c * v_next - v_rear_next)  # change of the gap over the step
    excess_now = excess(v_rear, v, brake)
    excess_next = excess(v_rear_next, v_next, brake)
    h_now = gap - tau * v_rear - s.x_buff - excess_now
    h_next = gap + closing - tau * v_rear_next - s.x_buff - excess_next
    # regrouped so that gap = +inf gives +inf, not inf - inf
    decay = (
        s.decay * (gap - s.x_buff) + closing - tau * v_rear_next - excess_next
        + (1.0 - s.decay) * (tau * v_rear + excess_now)
    )  # fmt: skip
    return h_now, h_next, decay


def equilibrium_gap(params: ShieldParams, v: float, dt: float) -> float:
    """The bumper gap behind a leader cruising at v (c = 1): eta·h_eq = dt·(v - w) + (v² - w²)/(2|a_min|),
    gap = tau·v + x_buff + h_eq."""
    w = max(0.0, v + params.a_min * dt)
    shortfall = dt * (v - w) + (v * v - w * w) / (2.0 * params.brake)
    return params.tau * v + params.x_buff(dt) + shortfall / params.decay


def cvxpy_rows(program) -> CvxpyRows:
    """g(v) <= K is the pair {k·v <= K, k·v + beta·(v² - w²) <= K}; the second, in y = v - v_min and divided by
    dt, is beta·y² + a·y <= K2 (a second-order cone)."""
    import cvxpy as cp

    n = program.n
    square = cp.Parameter(n, name="beta", nonneg=True)
    linear = cp.Parameter(n, name="a", nonneg=True)
    bound = cp.Parameter(n, name="K2")
    row = cp.multiply(square, cp.square(program.y)) + cp.multiply(linear, program.y) <= bound + program.slack

    def values(constraint, v_min, span, dt):
        k = constraint.k / dt
        coefficient = constraint.beta / dt
        w = constraint.w
        a = k + 2.0 * coefficient * v_min
        # g(v) = k·v + beta·(v² - w²) with v = v_min + y, its value at y = 0 moved to the right-hand side
        offset = (constraint.bound - constraint.k * v_min) / dt - coefficient * (v_min * v_min - w * w)
        return {
            square: np.full_like(v_min, coefficient),
            linear: a,
            bound: np.minimum(offset, coefficient * span * span + a * span + 1.0),
        }

    return CvxpyRows((row,), (square, linear, bound), values)
