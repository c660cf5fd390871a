"""The Hybrid Safety Shield: one ``certify`` between any controller and the simulator.

Per step and per vehicle (paper Section IV-A/B):
1. longitudinal: the smallest correction of the requested speed v_ll that satisfies the leader's invariance
   condition within the control limits v + a_min·dt <= v_safe <= v + a_max·dt; if none exists the vehicle
   brakes at a_min and ``infeasible`` says so;
2. lateral: a lane change may start or continue only while the target-lead and target-rear invariance
   conditions hold at v_safe; otherwise ``lc_allowed`` is False (refuse, or return to the origin lane).
"""

from __future__ import annotations

import functools
import math

import numpy as np

from .barriers import SpeedConstraint, leader_constraint, rear_barrier
from .params import ShieldParams
from .state import NeighbourState, ShieldResult


class HybridSafetyShield:
    """``HybridSafetyShield(params).certify(state, v_ll, dt) -> ShieldResult``.

    Stateless between calls except for cached cvxpy problems (one per number of vehicles), so one instance can
    serve any number of vehicles and episodes.
    """

    def __init__(self, params: ShieldParams | None = None) -> None:
        self.params = params if params is not None else ShieldParams()
        self._programs: dict[int, object] = {}

    def __repr__(self) -> str:
        return f"HybridSafetyShield({self.params!r})"

    # -- the one face ---------------------------------------------------------------------------------------
    def certify(self, state: NeighbourState, v_ll: np.ndarray, dt: float) -> ShieldResult:
        """Certify the low-level speed requests ``v_ll`` (= v + a_ll·dt) of all vehicles in ``state``.

        ``dt`` is the simulator's step length [s]. Vehicles are independent (each assumes the worst of its
        neighbours), so the order of the arrays is kept and nothing couples the entries.
        """
        params = self.params
        _check_dt(dt)
        v = state.v
        v_request = np.asarray(v_ll, dtype=float)
        if v_request.shape != v.shape:
            raise ValueError(f"certify: v_ll must have shape {v.shape} like state.v, got {v_request.shape}")
        if not np.isfinite(v_request).all():
            raise ValueError("certify: v_ll must be finite")
        tolerance = params.tolerance
        v_min, v_max, v_ref, lead, v_barrier, v_safe, solver_fallback = self._longitudinal(
            state, v_request, dt
        )
        infeasible = v_barrier < v_min - tolerance
        lhs = lead.lhs(v_safe)
        slack = np.maximum(lhs - lead.bound, 0.0)  # barrier shortfall (1 - eta)·h(t) - h(t+1) [m]
        h_lead_next = (1.0 - params.decay) * lead.h_now + lead.bound - lhs

        lane_change = state.lane_change
        if lane_change.any():
            lc_allowed, h_tl, h_tl_next, h_tr, h_tr_next = self._lateral(state, v_safe, dt)
            refused = lane_change & ~lc_allowed
            lc_refused, lc_aborted = refused & ~state.lc_in_progress, refused & state.lc_in_progress
        else:  # nothing to check: shared read-only telemetry arrays (cheap; writes raise instead of leaking)
            lc_allowed, never, unchecked = _constants(v.shape[0])
            h_tl = h_tl_next = h_tr = h_tr_next = unchecked
            lc_refused = lc_aborted = never
        return ShieldResult(
            v_safe=v_safe,
            a_safe=(v_safe - v) / dt,
            v_requested=v_request,
            v_barrier=v_barrier,
            intervened=(v_ref - v_safe) > tolerance,  # v_safe <= v_ref always: the barrier only lowers
            limited=np.abs(v_ref - v_request) > tolerance,
            infeasible=infeasible,
            slack=slack,
            h_lead=lead.h_now,
            h_lead_next=h_lead_next,
            lc_allowed=lc_allowed,
            lc_refused=lc_refused,
            lc_aborted=lc_aborted,
            h_tl=h_tl,
            h_tl_next=h_tl_next,
            h_tr=h_tr,
            h_tr_next=h_tr_next,
            solver_fallback=solver_fallback,
        )

    def certify_speeds(
        self, state: NeighbourState, v_ll: np.ndarray, dt: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
        """``(v_safe, intervened, infeasible, lc_allowed, solver_fallback)`` of :meth:`certify`, the same values,
        without the rest of the telemetry: for a simulator's hot loop (≈ half the cost for a few vehicles).

        Like :meth:`NeighbourState.trusted`, the caller guarantees ``v_ll`` is finite and shaped like
        ``state.v``. ``lc_allowed`` may be a shared read-only array.
        """
        _check_dt(dt)
        v_request = np.asarray(v_ll, dtype=float)
        v_min, _, v_ref, _, v_barrier, v_safe, fallback = self._longitudinal(state, v_request, dt)
        tolerance = self.params.tolerance
        if state.lane_change.any():
            lc_allowed = self._lateral(state, v_safe, dt)[0]
        else:
            lc_allowed = _constants(v_safe.shape[0])[0]
        return v_safe, (v_ref - v_safe) > tolerance, v_barrier < v_min - tolerance, lc_allowed, fallback

    def lane_change_allowed(self, state: NeighbourState, v_safe: np.ndarray, dt: float) -> np.ndarray:
        """The lateral rule alone at given certified speeds: for a caller that lowers :meth:`certify_speeds`'
        ``v_safe`` further (e.g. the minimum over several obstacle rows of one car) and must check the lane change
        at the speed the car will really drive. True where no lane change is requested."""
        _check_dt(dt)
        if not state.lane_change.any():
            return _constants(state.v.shape[0])[0]
        return self._lateral(state, np.asarray(v_safe, dtype=float), dt)[0]

    # -- parts -----------------------------------------------------------------------------------------------
    def _longitudinal(self, state: NeighbourState, v_request: np.ndarray, dt: float):
        """Control limits, the leader's constraint and the certified speed (shared by both faces)."""
        params = self.params
        v = state.v
        # Control limits; speeds never go negative (no reversing), so braking stops at a standstill.
        v_min = np.maximum(v + params.a_min * dt, 0.0)
        v_max = v + params.a_max * dt
        v_ref = np.minimum(np.maximum(v_request, v_min), v_max)

        lead = leader_constraint(params, dt, state.lead_gap, v, state.lead_v, state.cos_heading)
        v_barrier = lead.max_speed()
        solver_fallback = False
        if params.solver == "cvxpy" and v.shape[0] > 0:
            solved = self._solve_cvxpy(lead, v_ref, v_min, v_max, dt)
            if solved is None:
                solver_fallback = True  # Clarabel gave no answer: the exact closed form answers instead
                v_safe = _clip_to_barrier(v_ref, v_barrier, v_min, v_max)
            else:  # clip the solver's round-off outside the limits
                v_safe = np.minimum(np.maximum(solved, v_min), v_max)
        else:
            v_safe = _clip_to_barrier(v_ref, v_barrier, v_min, v_max)
        return v_min, v_max, v_ref, lead, v_barrier, v_safe, solver_fallback

    def _lateral(
        self, state: NeighbourState, v_safe: np.ndarray, dt: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Paper Eq. 20-21 with the selected barrier family, evaluated at the certified speed v_safe."""
        lane_change = state.lane_change
        params = self.params
        # Vehicles that do not change lanes are not checked: mask their neighbours out as absent.
        tl_gap = np.where(lane_change, state.tl_gap, np.inf)
        tr_gap = np.where(lane_change, state.tr_gap, np.inf)
        target_lead = leader_constraint(params, dt, tl_gap, state.v, state.tl_v, state.cos_heading)
        h_tl = target_lead.h_now
        tl_decay = target_lead.decay(v_safe)  # h(t+1) + (eta - 1)·h(t)
        h_tl_next = (1.0 - params.decay) * h_tl + tl_decay
        h_tr, h_tr_next, tr_decay = rear_barrier(
            params, dt, tr_gap, state.tr_v, state.v, state.cos_heading, v_safe
        )
        # Eq. 20 for both neighbours at once: h(t) >= 0 and the decay >= 0 (+inf: nobody there)
        worst = np.minimum(np.minimum(h_tl, tl_decay), np.minimum(h_tr, tr_decay))
        allowed = worst >= -params.tolerance
        return allowed, h_tl, h_tl_next, h_tr, h_tr_next

    def _solve_cvxpy(
        self, constraint: SpeedConstraint, v_ref: np.ndarray, v_min: np.ndarray, v_max: np.ndarray, dt: float
    ) -> np.ndarray | None:
        from .cvxpy_qp import LongitudinalProgram

        n = v_ref.shape[0]
        program = self._programs.get(n)
        if program is None:
            program = LongitudinalProgram(n, self.params.slack_weight, constraint.beta > 0.0)
            self._programs[n] = program
        assert isinstance(program, LongitudinalProgram)
        if self.params.cvxpy_mode == "compiled":
            solved = program.solve_compiled(constraint, v_ref, v_min, v_max, dt)
        else:
            solved = program.solve_problem(constraint, v_ref, v_min, v_max, dt)
        return None if solved is None else solved[0]


@functools.lru_cache(maxsize=64)
def _constants(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read-only (all True, all False, all +inf) arrays of length n."""
    arrays = (np.ones(n, dtype=bool), np.zeros(n, dtype=bool), np.full(n, np.inf))
    for array in arrays:
        array.flags.writeable = False
    return arrays


def _check_dt(dt: float) -> None:
    if not (isinstance(dt, int | float) and math.isfinite(dt) and 0.0 < dt <= 1.0):
        raise ValueError(f"certify: dt must be a step length in (0, 1] s, got {dt!r}")


def _clip_to_barrier(
    v_ref: np.ndarray, v_barrier: np.ndarray, v_min: np.ndarray, v_max: np.ndarray
) -> np.ndarray:
    """The exact minimiser: the request, lowered to the barrier's bound, kept within the control limits.

    When the bound lies below v_min (infeasible) the lower limit wins: braking at a_min.
    """
    return np.minimum(np.maximum(np.minimum(v_ref, v_barrier), v_min), v_max)
