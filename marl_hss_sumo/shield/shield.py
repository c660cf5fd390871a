"""The Hybrid Safety Shield: one ``certify`` between any controller and the simulator.

Per step and per vehicle (paper Section IV-A/B):
1. longitudinal: the smallest correction of the requested speed v_ll that satisfies the invariance condition of
   every obstacle ahead within the control limits v + a_min·dt <= v_safe <= v + a_max·dt; if none exists the
   vehicle brakes at a_min and ``infeasible`` says so;
2. lateral: a lane change may start or continue only while the target-lead and target-rear invariance
   conditions hold at v_safe; otherwise ``lc_allowed`` is False (refuse, or return to the origin lane).

The math is :mod:`.barriers` (compiled); this class validates, picks the solver and labels the result. The
environment's compiled step calls the same :func:`~.barriers.certify_rows`.
"""

from __future__ import annotations

import math

import numpy as np

from .barriers import CLOSED_FORM, RESULT, certify_rows, constants, program_rows
from .params import ShieldParams
from .state import NeighbourState, ShieldResult


class HybridSafetyShield:
    """``HybridSafetyShield(params).certify(state, v_ll, dt) -> ShieldResult``.

    Stateless between calls except for cached cvxpy problems (one per number of rows), so one instance can
    serve any number of vehicles and episodes.
    """

    def __init__(self, params: ShieldParams | None = None) -> None:
        self.params = params if params is not None else ShieldParams()
        self._programs: dict[int, object] = {}
        self._constants: dict[float, np.void] = {}

    def constants(self, dt: float) -> np.void:
        """The compiled kernels' record of the params at step length ``dt`` (the last few kept)."""
        record = self._constants.get(dt)
        if record is None:
            if len(self._constants) >= 8:
                self._constants.clear()
            record = self._constants[dt] = constants(self.params, dt)
        return record

    def __getstate__(self) -> dict[str, object]:
        """Only the params: the caches (records, cvxpy problems holding a Clarabel solver) are rebuilt on use."""
        return {"params": self.params}

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__init__(state["params"])  # type: ignore[misc, arg-type]

    def __repr__(self) -> str:
        return f"HybridSafetyShield({self.params!r})"

    def certify(self, state: NeighbourState, v_ll: np.ndarray, dt: float) -> ShieldResult:
        """Certify the low-level speed requests ``v_ll`` (= v + a_ll·dt) of all vehicles in ``state``.

        ``dt`` is the simulator's step length [s]. Vehicles are independent (each assumes the worst of its
        neighbours), so the order of the arrays is kept and nothing couples the entries.
        """
        if not (isinstance(dt, int | float) and math.isfinite(dt) and 0.0 < dt <= 1.0):
            raise ValueError(f"certify: dt must be a step length in (0, 1] s, got {dt!r}")
        v = state.v
        v_request = np.asarray(v_ll, dtype=float)
        if v_request.shape != v.shape:
            raise ValueError(f"certify: v_ll must have shape {v.shape} like state.v, got {v_request.shape}")
        if not np.isfinite(v_request).all():
            raise ValueError("certify: v_ll must be finite")
        s = self.constants(float(dt))
        owner, gap, lead_v, lead_brake = state.rows()
        solved, fallback = self.solve(s, v, state.cos_heading, v_request, owner, gap, lead_v, lead_brake)
        out = np.empty(v.shape[0], RESULT)
        n, none = v.shape[0], np.full(v.shape[0], np.inf)
        certify_rows(
            s, v, state.cos_heading, v_request, owner, gap, lead_v, lead_brake, state.tl_gap, state.tl_v,
            state.tl_brake, state.tr_gap, state.tr_v, state.tr_tau, state.tr_brake, none, np.zeros(n),
            np.full(n, np.nan), np.zeros(n), state.lane_change, solved, out,
        )  # fmt: skip
        refused = state.lane_change & ~out["lc_allowed"]
        return ShieldResult(
            v_safe=out["v_safe"], a_safe=(out["v_safe"] - v) / dt, v_requested=v_request,
            v_barrier=out["v_barrier"], intervened=out["intervened"],
            limited=np.abs(out["v_ref"] - v_request) > self.params.tolerance, infeasible=out["infeasible"],
            slack=out["slack"], h_lead=out["h_lead"], h_lead_next=out["h_lead_next"], lc_allowed=out["lc_allowed"],
            lc_refused=refused & ~state.lc_in_progress, lc_aborted=refused & state.lc_in_progress,
            h_tl=out["h_tl"], h_tl_next=out["h_tl_next"], h_tr=out["h_tr"], h_tr_next=out["h_tr_next"],
            solver_fallback=fallback,
        )  # fmt: skip

    def solve(self, s, v, c, v_ll, owner, gap, lead_v, lead_brake) -> tuple[np.ndarray, bool]:
        """(per car, the selected solver's speed before the control limits, or ``CLOSED_FORM``; whether the
        solver failed). The closed form needs no solve; cvxpy solves one variable per row and each car takes
        the minimum over its rows (exact: each row's feasible set is an interval below a bound)."""
        if self.params.solver != "cvxpy" or not owner.shape[0]:
            return CLOSED_FORM, False
        from .barriers import SpeedConstraint
        from .cvxpy_qp import LongitudinalProgram

        k, w, bound, v_min, v_max, v_ref = program_rows(s, v, c, v_ll, owner, gap, lead_v, lead_brake)
        program = self._programs.get(owner.shape[0])
        if program is None:
            program = LongitudinalProgram(owner.shape[0], self.params.slack_weight, self.params.barrier)
            self._programs[owner.shape[0]] = program
        assert isinstance(program, LongitudinalProgram)
        solve = program.solve_compiled if self.params.cvxpy_mode == "compiled" else program.solve_problem
        constraint = SpeedConstraint(k, s["beta"], w, bound, barrier=self.params.barrier)
        answer = solve(constraint, v_ref, v_min, v_max, s["dt"])
        if answer is None:  # Clarabel gave no answer: the exact closed form answers instead (flagged)
            return CLOSED_FORM, True
        solved = np.full(v.shape[0], np.inf)
        np.minimum.at(solved, owner, answer[0])
        return solved, False
