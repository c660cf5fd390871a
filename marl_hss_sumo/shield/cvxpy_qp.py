"""The longitudinal program of all N vehicles as one cvxpy problem (DPP, Clarabel).

    minimise    Σ_i (v_i - v_ref_i)² + K_eps·Σ_i eps_i
    subject to  k_i·v_i + beta·max(0, v_i² - w_i²) <= K_i + eps_i      (invariance, see barriers/certify.py)
                v_min_i <= v_i <= v_max_i,   eps_i >= 0

v_ref is the request clipped to the control limits (moved 0.5 m/s beyond a limit it sits on): the same
minimiser, and bounded multipliers, which is what makes the linear slack penalty exact (docs/shield.md). The
solver sees it in the scaled variable y = v - v_min (see LongitudinalProgram). The problem is built once per
(N, barrier) with ``cp.Parameter``s; re-solving only writes parameter values.

Two ways to re-solve:
- ``problem``: ``Problem.solve`` (cvxpy re-runs its reduction chain from the cached parameter program: ≈ 1 ms).
- ``compiled``: cvxpy's compiled parameter program maps the parameter values to Clarabel's (q, A, b) directly
  and the Clarabel solver object is updated in place; cvxpy's per-call bookkeeping is skipped.

cvxpy and clarabel are imported only when this module is used.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .barriers import SpeedConstraint, registry

# "AlmostSolved" is only ~5e-5 accurate: treated as a failure (the closed form answers, flagged).
_ACCEPTED = frozenset({"Solved"})
# Clarabel's default is 1e-8; tighter so that the answer agrees with the closed form to 1e-6 or better.
_TOLERANCE = 1e-10
# In a batch one infeasible vehicle (objective K_eps·eps) would loosen a relative gap for every vehicle.
_TOLERANCE_RELATIVE = 1e-14


def _clarabel_settings(clarabel: Any) -> Any:
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.presolve_enable = False  # presolve forbids in-place data updates; nothing to presolve anyway
    settings.tol_gap_abs = _TOLERANCE
    settings.tol_gap_rel = _TOLERANCE_RELATIVE
    settings.tol_feas = _TOLERANCE
    return settings


class LongitudinalProgram:
    """One cvxpy problem for N vehicles and one barrier (its name): the linear part k·v <= K of (*), which every
    barrier has, and the barrier's own rows beyond it (its ``cvxpy_rows``).

    The decision variable is y = v - v_min (the speed above the braking limit), and each barrier row is divided
    by dt: an affine change of variables and a row scaling, so the minimiser is the same, but every number the
    solver sees is O(1) (y in [0, (a_max - a_min)·dt]); with v itself the second-order cone of v² is badly
    conditioned (v² ≈ 900 against a gap of 1e-4) and Clarabel stalls.
    """

    def __init__(self, n: int, slack_weight: float, barrier: str) -> None:
        import cvxpy as cp

        self.n = n
        self.barrier = barrier
        self.y = cp.Variable(n, name="y")
        self.slack = cp.Variable(n, name="eps")
        self.target = cp.Parameter(n, name="y_ref")
        self.span = cp.Parameter(n, name="y_max", nonneg=True)
        self.linear_coefficient = cp.Parameter(n, name="k", nonneg=True)
        self.linear_bound = cp.Parameter(n, name="K1")
        constraints = [
            cp.multiply(self.linear_coefficient, self.y) <= self.linear_bound + self.slack,
            self.slack >= 0.0,
            self.y >= 0.0,
            self.y <= self.span,
        ]
        self._parameters = [self.target, self.span, self.linear_coefficient, self.linear_bound]
        self.rows = registry.barrier(barrier).cvxpy_rows(self)
        constraints += self.rows.constraints
        self._parameters += self.rows.parameters
        objective = cp.Minimize(cp.sum_squares(self.y - self.target) + slack_weight * cp.sum(self.slack))
        self.problem = cp.Problem(objective, constraints)
        if not self.problem.is_dpp():
            raise AssertionError("the shield's program must be DPP")
        self._compiled: dict[str, Any] | None = None
        self.last_status = ""

    # -- parameters ------------------------------------------------------------------------------------------
    def _values(
        self, constraint: SpeedConstraint, v_ref: np.ndarray, v_min: np.ndarray, v_max: np.ndarray, dt: float
    ) -> dict[Any, np.ndarray]:
        # A request on a control limit would put the optimum on a bound with a zero multiplier, where an
        # interior-point answer is only sqrt(tolerance) accurate; pushing it outside leaves the minimiser
        # unchanged (the feasible interval lies inside the limits) and keeps the bound strictly active.
        margin = 0.5  # [m/s]; the bound multiplier becomes 2·margin instead of 0
        target = np.where(v_ref <= v_min + 1e-9, -margin, v_ref - v_min)
        target = np.where(v_ref >= v_max - 1e-9, (v_max - v_min) + margin, target)
        # Rows whose right-hand side exceeds g at the top of the box are inactive: capping them one unit above
        # it changes nothing inside the box, keeps every parameter finite (no leader: K = +inf) and keeps the
        # cone's epigraph variable (t >= y²) bounded, which Clarabel needs to converge to full accuracy.
        span = v_max - v_min
        k = constraint.k / dt
        linear_bound = np.minimum((constraint.bound - constraint.k * v_min) / dt, k * span + 1.0)
        values = {
            self.target: target,
            self.span: span,
            self.linear_coefficient: k,
            self.linear_bound: linear_bound,
        }
        if self.rows.values is not None:
            values.update(self.rows.values(constraint, v_min, span, dt))
        return values

    # -- Problem.solve path -----------------------------------------------------------------------------------
    def solve_problem(
        self, constraint: SpeedConstraint, v_ref: np.ndarray, v_min: np.ndarray, v_max: np.ndarray, dt: float
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Solve through ``Problem.solve``; None when Clarabel reports no solution."""
        import cvxpy as cp

        for parameter, value in self._values(constraint, v_ref, v_min, v_max, dt).items():
            parameter.value = value
        try:
            self.problem.solve(solver=cp.CLARABEL, **_clarabel_options())
        except cp.SolverError:
            self.last_status = "SolverError"
            return None
        self.last_status = str(self.problem.status)
        if self.problem.status != cp.OPTIMAL or self.y.value is None:
            return None
        return np.asarray(self.y.value, dtype=float) + v_min, np.asarray(self.slack.value, dtype=float)

    # -- compiled path ----------------------------------------------------------------------------------------
    def _compile(self) -> dict[str, Any]:
        """Compile once: cvxpy's parameter program, flattened to "parameter vector -> Clarabel data" maps.

        cvxpy compiles the DPP problem into an affine map from the stacked parameter vector to the conic data
        [A | b] (``reduced_A``, a sparse tensor over a fixed sparsity pattern) and to q. Applying that map is
        two sparse mat-vecs; ``ParamConeProg.apply_parameters`` does the same but rebuilds scipy matrices and
        index arrays each call (≈ 0.8 ms). The sparsity pattern is fixed, so Clarabel is updated in place.
        """
        import clarabel
        import cvxpy as cp
        import scipy.sparse as sp
        from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import dims_to_solver_cones

        for parameter in self._parameters:
            if parameter.value is None:
                parameter.value = np.ones(self.n)
        data, _chain, _inverse = self.problem.get_problem_data(cp.CLARABEL)
        program = data["param_prob"]
        reduced = program.reduced_A
        reduced.cache()
        indices, indptr, shape = reduced.problem_data_index
        n_columns = program.x.size
        a_end = indptr[n_columns]  # [A | b] is stored column by column: A's entries first, then b's
        layout = [
            (parameter, program.param_id_to_col[parameter.id], parameter.size)
            for parameter in self._parameters
            if parameter.id in program.param_id_to_col
        ]
        return {
            "clarabel": clarabel,
            "settings": _clarabel_settings(clarabel),
            "P": sp.triu(data["P"]).tocsc(),
            "cones": dims_to_solver_cones(data["dims"]),
            "data_map": sp.csr_array(reduced.reduced_mat),
            "q_map": sp.csr_array(program.q),
            "layout": layout,
            "parameter_size": program.total_param_size,
            "a_end": a_end,
            "a_indices": np.asarray(indices[:a_end]),
            "a_indptr": np.asarray(indptr[: n_columns + 1]),
            "b_rows": np.asarray(indices[a_end:]),
            "shape": (shape[0], n_columns),
            "y_col": program.var_id_to_col[self.y.id],
            "slack_col": program.var_id_to_col[self.slack.id],
            "solver": None,
        }

    def solve_compiled(
        self, constraint: SpeedConstraint, v_ref: np.ndarray, v_min: np.ndarray, v_max: np.ndarray, dt: float
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Apply parameters through the compiled maps and call Clarabel directly."""
        if self._compiled is None:
            self._compiled = self._compile()
        compiled = self._compiled
        values = self._values(constraint, v_ref, v_min, v_max, dt)
        parameter_vector = np.empty(compiled["parameter_size"] + 1)
        for parameter, column, size in compiled["layout"]:
            parameter_vector[column : column + size] = values[parameter]
        parameter_vector[-1] = 1.0  # the constant column of the affine maps
        flat = compiled["data_map"] @ parameter_vector
        a_end = compiled["a_end"]
        a_data = -flat[:a_end]  # cvxpy's [A | b] describes A·x <= b; Clarabel wants A·x + s = b, s in K
        b = np.zeros(compiled["shape"][0])
        b[compiled["b_rows"]] = flat[a_end:]
        q = (compiled["q_map"] @ parameter_vector)[:-1]
        solver = compiled["solver"]
        if solver is None:
            a_matrix = _csc_matrix(a_data, compiled["a_indices"], compiled["a_indptr"], compiled["shape"])
            solver = compiled["clarabel"].DefaultSolver(
                compiled["P"], q, a_matrix, b, compiled["cones"], compiled["settings"]
            )
            compiled["solver"] = solver
        else:
            solver.update(q=q, A=a_data, b=b)
        solution = solver.solve()
        self.last_status = str(solution.status)
        if self.last_status not in _ACCEPTED:
            compiled["solver"] = None  # rebuild next time, do not trust a solver in a failed state
            return None
        x = np.asarray(solution.x)
        n = self.n
        y_col, slack_col = compiled["y_col"], compiled["slack_col"]
        return x[y_col : y_col + n] + v_min, x[slack_col : slack_col + n].copy()


def _csc_matrix(data: np.ndarray, indices: np.ndarray, indptr: np.ndarray, shape: tuple[int, int]) -> Any:
    import scipy.sparse as sp

    return sp.csc_matrix((data, indices, indptr), shape=shape)


def _clarabel_options() -> dict[str, Any]:
    return {"tol_gap_abs": _TOLERANCE, "tol_gap_rel": _TOLERANCE_RELATIVE, "tol_feas": _TOLERANCE}
