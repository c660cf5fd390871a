"""cvxpy + Clarabel and the exact closed form solve the same program (both barriers, feasible and infeasible
states, both cvxpy paths), and the affine algebra of the paper gives the same constraint."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from marl_hss_sumo.shield import HybridSafetyShield, NeighbourState, ShieldParams
from marl_hss_sumo.shield.affine import invariance_row, longitudinal_system
from marl_hss_sumo.shield.barriers import leader_constraint
from marl_hss_sumo.shield.cvxpy_qp import LongitudinalProgram

pytest.importorskip("cvxpy")

DT = 0.067
AGREEMENT = 1e-6  # m/s: the two solvers agree to the QP's tolerance, far below SUMO's speed resolution


def shields(barrier: str, mode: str) -> tuple[HybridSafetyShield, HybridSafetyShield]:
    exact = HybridSafetyShield(ShieldParams(barrier=barrier))
    solver = HybridSafetyShield(ShieldParams(barrier=barrier, solver="cvxpy", cvxpy_mode=mode))
    return exact, solver


SHIELDS = {(b, m): shields(b, m) for b in ("paper", "braking") for m in ("compiled", "problem")}


@st.composite
def steps(draw: st.DrawFn) -> tuple[NeighbourState, np.ndarray]:
    n = draw(st.integers(1, 8))
    floats = lambda lo, hi: st.lists(st.floats(lo, hi), min_size=n, max_size=n)  # noqa: E731
    v = np.array(draw(floats(0.0, 40.0)))
    gap = draw(st.lists(st.one_of(st.floats(-5.0, 150.0), st.just(np.inf)), min_size=n, max_size=n))
    state = NeighbourState(
        v=v, lead_gap=gap, lead_v=draw(floats(0.0, 40.0)), cos_heading=draw(floats(0.8, 1.0))
    )
    accel = np.array(draw(floats(-30.0, 15.0)))  # beyond the control limits on purpose
    return state, v + accel * DT


@pytest.mark.parametrize("mode", ["compiled", "problem"])
@pytest.mark.parametrize("barrier", ["paper", "braking"])
@given(step=steps())
def test_cvxpy_agrees_with_closed_form(
    barrier: str, mode: str, step: tuple[NeighbourState, np.ndarray]
) -> None:
    state, v_ll = step
    exact, solver = SHIELDS[(barrier, mode)]
    expected = exact.certify(state, v_ll, DT)
    # Exclude near-degenerate optima (request within 1e-4 m/s of a bound but not on it): there an interior-point
    # answer is only ~sqrt(tolerance) accurate; test_degenerate_request_on_the_barrier_is_still_close bounds it.
    v_min, v_max = np.maximum(state.v - 12.5 * DT, 0.0), state.v + 6.0 * DT
    for bound in (v_min, v_max, expected.v_barrier):
        distance = np.abs(v_ll - bound)
        assume(not np.any((distance > 1e-9) & (distance < 1e-4)))
    got = solver.certify(state, v_ll, DT)
    if got.solver_fallback:  # Clarabel declined (reported, answered by the closed form): nothing to compare
        return
    np.testing.assert_allclose(got.v_safe, expected.v_safe, rtol=0, atol=AGREEMENT)
    assert np.array_equal(got.infeasible, expected.infeasible)


@pytest.mark.parametrize("barrier", ["paper", "braking"])
def test_cvxpy_agrees_on_many_batches_and_rarely_falls_back(barrier: str) -> None:
    rng = np.random.default_rng(3)
    exact, solver = SHIELDS[(barrier, "compiled")]
    fallbacks = 0
    for n in (1, 8, 32):
        for _ in range(40):
            v = rng.uniform(0, 35, n)
            gap = np.where(rng.random(n) < 0.2, np.inf, rng.uniform(-5, 80, n))
            state = NeighbourState(
                v=v, lead_gap=gap, lead_v=rng.uniform(0, 35, n), cos_heading=rng.uniform(0.8, 1, n)
            )
            v_ll = v + rng.uniform(-20, 10, n) * DT
            expected, got = exact.certify(state, v_ll, DT), solver.certify(state, v_ll, DT)
            if got.solver_fallback:
                fallbacks += 1
                np.testing.assert_array_equal(got.v_safe, expected.v_safe)  # the fallback is the closed form
                continue
            np.testing.assert_allclose(got.v_safe, expected.v_safe, rtol=0, atol=AGREEMENT)
    assert fallbacks <= 6  # of 120 batches, most of them with several infeasible vehicles


@pytest.mark.parametrize("barrier", ["paper", "braking"])
def test_slack_absorbs_exactly_the_infeasibility(barrier: str) -> None:
    """Infeasible rows: v = v_min and eps·dt = the barrier shortfall at v_min; feasible rows: eps = 0."""
    params = ShieldParams(barrier=barrier)
    v = np.array([30.0, 25.0, 20.0])
    gap = np.array([2.0, 40.0, 20.0])
    lead_v = np.array([0.0, 25.0, 20.0])
    constraint = leader_constraint(params, DT, gap, v, lead_v, np.ones(3))
    v_min, v_max = np.maximum(v - 12.5 * DT, 0), v + 6.0 * DT
    program = LongitudinalProgram(3, params.slack_weight, barrier)
    # the compiled closed form's shortfall at its answer (v_min where infeasible)
    closed_form = HybridSafetyShield(params).certify(
        NeighbourState(v, lead_gap=gap, lead_v=lead_v), v_max, DT
    )
    for solve in (program.solve_compiled, program.solve_problem):
        speed, slack = solve(constraint, v_max, v_min, v_max, DT)
        infeasible = constraint.v_cbf < v_min
        assert infeasible.tolist() == [True, False, False]
        np.testing.assert_allclose(speed[0], v_min[0], atol=AGREEMENT)
        np.testing.assert_allclose(slack * DT, closed_form.slack * infeasible, atol=1e-6)


@pytest.mark.parametrize("barrier", ["paper", "braking"])
def test_rebuilding_each_call_gives_the_same_answer(barrier: str) -> None:
    params = ShieldParams(barrier=barrier)
    v = np.array([25.0, 25.0])
    constraint = leader_constraint(params, DT, np.array([13.0, np.inf]), v, np.array([25.0, 0.0]), np.ones(2))
    v_min, v_max = v - 12.5 * DT, v + 6.0 * DT
    speed, _ = LongitudinalProgram(2, params.slack_weight, barrier).solve_problem(
        constraint, v_max, v_min, v_max, DT
    )
    expected = np.minimum(np.maximum(np.minimum(v_max, constraint.v_cbf), v_min), v_max)
    np.testing.assert_allclose(speed, expected, atol=AGREEMENT)


def test_degenerate_request_on_the_barrier_is_still_close() -> None:
    """A request exactly on the barrier's bound is a degenerate optimum (zero multiplier): an interior-point
    solution is then only ~sqrt(tolerance) accurate. Documented; bounded here."""
    exact, solver = SHIELDS[("braking", "compiled")]
    state = NeighbourState(v=[25.0], lead_gap=[17.0], lead_v=[24.0])
    bound = exact.certify(state, np.array([30.0]), DT).v_barrier
    assert 25.0 - 12.5 * DT < bound[0] < 25.0 + 6.0 * DT  # the bound binds, inside the control limits
    for offset in (0.0, 1e-7, 1e-6, 1e-5):
        got = solver.certify(state, bound + offset, DT)
        assert abs(got.v_safe[0] - bound[0]) < 3e-5


def test_affine_algebra_gives_the_paper_constraint() -> None:
    """Eq. 11 for s = [x_e, x_o], g = diag(c·dt, dt), u = [v_e, w] is the shield's paper row c·dt·v <= eta·h + dt·w."""
    params = ShieldParams()
    rng = np.random.default_rng(0)
    for _ in range(50):
        gap, v_e, v_o, cos = rng.uniform(0, 80), rng.uniform(0, 35), rng.uniform(0, 35), rng.uniform(0.8, 1)
        barrier, s, f_s, g_s = longitudinal_system(gap, v_e, cos, params.tau, params.x_buff(DT), DT)
        a_row, b = invariance_row(barrier, s, f_s, g_s, params.eta)
        w = max(0.0, v_o + params.a_min * DT)
        constraint = leader_constraint(
            params, DT, np.array([gap]), np.array([v_e]), np.array([v_o]), np.array([cos])
        )
        # A·[v, w] <= b  <=>  a_row[0]·v <= b - a_row[1]·w
        assert a_row[0] == pytest.approx(constraint.k[0])
        assert b - a_row[1] * w == pytest.approx(constraint.bound[0])
        assert barrier.value(s) == pytest.approx(constraint.h_now[0])
