"""``paper`` (Eq. 17-19): h = Δx - tau·v_e - x_buff with the offset held over the step.

(*) is linear (beta = 0): c·dt·v <= eta·h + dt·w, the reference's clip. The target-rear vehicle's worst case is
accelerating at a_max, and that speed enters x_safe (Eq. 21 as the reference reads it).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from marl_hss_sumo.jit import jit

from .common import CvxpyRows, worst_speed

if TYPE_CHECKING:
    from ..params import ShieldParams


def decay(params: ShieldParams) -> float:
    """The CBF decay rate: ``eta``."""
    return params.eta


def beta(params: ShieldParams) -> float:
    """The quadratic coefficient of (*): none."""
    return 0.0


@jit
def leader_row(s, gap, v, lead_v, c, lead_brake):
    """(k, w, K, h(t)) of (*) w.r.t. a vehicle ``gap`` ahead at speed ``lead_v`` (gap = +inf: none, K = +inf) that
    brakes at worst at max(``lead_brake``, |a_min|)."""
    w = worst_speed(s, lead_v, lead_brake)
    h_now = gap - s.tau * v - s.x_buff
    return c * s.dt, w, s.decay * h_now + s.dt * w, h_now


@jit
def lhs(s, k, w, v):
    """g(v) of (*): k·v."""
    return k * v


@jit
def barrier_speed(s, k, w, bound):
    """v_cbf: the largest v with k·v <= K."""
    return bound / k


@jit
def rear_row(s, gap, v_rear, v, c, v_next):
    """(h(t), h(t+1), h(t+1) + (eta - 1)·h(t)) of the target-rear vehicle ``gap`` behind the ego, the ego moving
    at ``v_next`` and the rear vehicle's a_max speed in x_safe."""
    v_rear_next = v_rear + s.a_max * s.dt
    closing = s.dt * (c * v_next - v_rear_next)  # change of the gap over the step
    h_now = gap - s.tau * v_rear_next - s.x_buff
    return h_now, h_now + closing, s.decay * h_now + closing


def equilibrium_gap(params: ShieldParams, v: float, dt: float) -> float:
    """The bumper gap behind a leader cruising at v (c = 1): eta·h_eq = dt·(v - w), gap = tau·v + x_buff + h_eq."""
    w = max(0.0, v + params.a_min * dt)
    return params.tau * v + params.x_buff(dt) + dt * (v - w) / params.decay


def cvxpy_rows(program) -> CvxpyRows:
    """None beyond the linear row k·v <= K."""
    return CvxpyRows()
