"""The two barrier families as vectorised numpy, one entry per vehicle.

Every longitudinal invariance condition h(t+1) + (eta - 1)·h(t) >= 0 of this shield is one inequality on the
ego's next-step speed v (the only decision variable), of the form

    g(v) = k·v + beta·max(0, v² - w²)  <=  K                                            (*)

- ``paper`` (Eq. 17-19): h = Δx - tau·v_e - x_buff with the offset held over the step, so beta = 0 and
  (*) is c·dt·v <= eta·h + dt·w: the reference's clip.
- ``braking`` (our extension): H = Δx - tau·v_e - x_buff - max(0, v_e² - v_o²)/(2|a_min|), evaluated at the
  *true* next state (v, w), so k = c·dt + tau and beta = 1/(2|a_min|). g is convex and increasing on v >= 0,
  so (*) is an interval [0, v_cbf] with a closed form, and the program stays convex for cvxpy.

Here c = cos(psi + beta) of the ego, w = max(0, v_o + a_min·dt) the leader's worst-case next speed.
See docs/shield.md for the derivations (invariance proof, equilibria).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .params import ShieldParams

FloatArray = np.ndarray

_BIG = 1e30  # stands in for +inf where a formula would otherwise compute inf/inf


@dataclass(slots=True)
class SpeedConstraint:
    """(*) for N vehicles, plus the barrier value now. K = +inf: no vehicle, no constraint."""

    k: FloatArray
    beta: float
    w: FloatArray
    bound: FloatArray
    """K of (*)."""
    h_now: FloatArray
    eta: float

    def lhs(self, v: FloatArray) -> FloatArray:
        """g(v)."""
        if self.beta == 0.0:
            return self.k * v
        return self.k * v + self.beta * np.maximum(0.0, v * v - self.w * self.w)

    def max_speed(self) -> FloatArray:
        """v_cbf: the largest v >= 0 with g(v) <= K (negative when none, +inf when unconstrained)."""
        v_linear = self.bound / self.k
        if self.beta == 0.0:
            return v_linear
        # g is linear below w and quadratic above; the quadratic root is >= v_linear exactly when
        # v_linear <= w (g <= linear part there), so the answer is the smaller of the two.
        finite_bound = np.minimum(self.bound, _BIG)
        constant = 2.0 * (self.beta * self.w * self.w + finite_bound)
        discriminant = np.maximum(self.k * self.k + 2.0 * self.beta * constant, 0.0)
        v_quadratic = constant / (self.k + np.sqrt(discriminant))  # cancellation-free root form
        return np.where(np.isinf(self.bound), np.inf, np.minimum(v_linear, v_quadratic))

    def shortfall(self, v: FloatArray) -> FloatArray:
        """(1 - eta)·h(t) - h(t+1) at next speed v, clipped at 0: the slack the program needs [m]."""
        return np.maximum(self.lhs(v) - self.bound, 0.0)

    def h_next(self, v: FloatArray) -> FloatArray:
        """h(t+1) at next speed v under the worst case (identity: h(t+1) = (1 - eta)·h(t) + K - g(v))."""
        return (1.0 - self.eta) * self.h_now + self.bound - self.lhs(v)

    def decay(self, v: FloatArray) -> FloatArray:
        """h(t+1) + (eta - 1)·h(t) = K - g(v): >= 0 is the invariance condition (+inf: no vehicle)."""
        return self.bound - self.lhs(v)


def worst_case_leader_speed(v_leader: FloatArray, params: ShieldParams, dt: float) -> FloatArray:
    """v_o^ll = max(0, v_o + a_min·dt): the vehicle ahead brakes as hard as it can."""
    return np.maximum(v_leader + params.a_min * dt, 0.0)


def worst_case_rear_speed(v_rear: FloatArray, params: ShieldParams, dt: float) -> FloatArray:
    """v_r + a_max·dt: the vehicle behind accelerates as hard as it can."""
    return v_rear + params.a_max * dt


def stopping_excess(v_follower: FloatArray, v_leader: FloatArray, params: ShieldParams) -> FloatArray:
    """max(0, v_f² - v_l²)/(2|a_min|): how much further the follower needs to stop when both brake at a_min."""
    return np.maximum(v_follower * v_follower - v_leader * v_leader, 0.0) / (2.0 * params.brake)


def leader_constraint(
    params: ShieldParams,
    dt: float,
    gap: FloatArray,
    v_ego: FloatArray,
    v_leader: FloatArray,
    cos_heading: FloatArray,
) -> SpeedConstraint:
    """The invariance condition (*) w.r.t. a vehicle ahead (own-lane leader or target-lane leader)."""
    x_buff = params.x_buff(dt)
    w = worst_case_leader_speed(v_leader, params, dt)
    eta, tau = params.decay, params.tau
    if params.barrier == "paper":
        h_now = gap - tau * v_ego - x_buff
        return SpeedConstraint(cos_heading * dt, 0.0, w, eta * h_now + dt * w, h_now, eta)
    excess_now = stopping_excess(v_ego, v_leader, params)
    reserve = tau * v_ego + excess_now  # the speed-dependent part of x_safe now
    h_now = gap - x_buff - reserve
    # K = Δx + dt·w - x_buff - (1 - eta)·H(t), regrouped so that Δx = +inf gives K = +inf (not inf - inf).
    bound = eta * (gap - x_buff) + dt * w + (1.0 - eta) * reserve
    return SpeedConstraint(cos_heading * dt + tau, 1.0 / (2.0 * params.brake), w, bound, h_now, eta)


def rear_barrier(
    params: ShieldParams,
    dt: float,
    gap: FloatArray,
    v_rear: FloatArray,
    v_ego: FloatArray,
    cos_heading: FloatArray,
    v_ego_next: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(h(t), h(t+1), h(t+1) + (eta - 1)·h(t)) of the target-rear vehicle following the ego, the ego moving at
    ``v_ego_next``; +inf throughout where there is no rear vehicle.

    The rear vehicle's worst case is accelerating at a_max; ``paper`` uses that speed in x_safe (Eq. 21 as the
    reference reads it), ``braking`` evaluates the barrier at the present and at the worst-case next state.
    """
    x_buff = params.x_buff(dt)
    eta, tau = params.decay, params.tau
    v_rear_next = worst_case_rear_speed(v_rear, params, dt)
    closing = dt * (cos_heading * v_ego_next - v_rear_next)  # change of the gap over the step
    if params.barrier == "paper":
        h_now = gap - tau * v_rear_next - x_buff
        return h_now, h_now + closing, eta * h_now + closing
    excess_now = stopping_excess(v_rear, v_ego, params)
    excess_next = stopping_excess(v_rear_next, v_ego_next, params)
    h_now = gap - tau * v_rear - x_buff - excess_now
    h_next = gap + closing - tau * v_rear_next - x_buff - excess_next
    # regrouped so that gap = +inf gives +inf, not inf - inf
    decay = (
        eta * (gap - x_buff)
        + closing
        - tau * v_rear_next
        - excess_next
        + (1.0 - eta) * (tau * v_rear + excess_now)
    )
    return h_now, h_next, decay
