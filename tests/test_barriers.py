"""Every registered barrier: the interface, the kernels' switch on its code, its equilibrium and its cvxpy rows."""

from __future__ import annotations

import numpy as np
import pytest

from marl_hss_sumo.shield import HybridSafetyShield, NeighbourState, ShieldParams
from marl_hss_sumo.shield.barriers import constants, dispatch, registry
from marl_hss_sumo.shield.rollout import equilibrium_gap, follow

DT = 0.067


def states(seed: int = 0, n: int = 200) -> np.ndarray:
    rng = np.random.default_rng(seed)
    gap = np.where(rng.random(n) < 0.1, np.inf, rng.uniform(-5.0, 120.0, n))
    return np.stack([gap, rng.uniform(0.0, 40.0, n), rng.uniform(0.0, 40.0, n), rng.uniform(0.8, 1.0, n)], 1)


@pytest.mark.parametrize("name", registry.NAMES)
def test_a_barrier_defines_the_interface_and_its_code_is_in_the_record(name: str) -> None:
    module = registry.barrier(name)
    params = ShieldParams(barrier=name)
    assert all(callable(getattr(module, attribute)) for attribute in registry.INTERFACE)
    assert constants(params, DT)["barrier"] == registry.code(name) == registry.NAMES.index(name)
    assert params.decay == module.decay(params)


def test_an_unknown_barrier_is_refused_naming_every_registered_one() -> None:
    with pytest.raises(ValueError) as err:
        ShieldParams(barrier="no-such-barrier")
    assert "barrier" in str(err.value) and all(repr(name) in str(err.value) for name in registry.NAMES)
    with pytest.raises(ValueError, match=", ".join(registry.NAMES)):
        registry.barrier("no-such-barrier")


@pytest.mark.parametrize("name", registry.NAMES)
def test_the_switch_calls_the_selected_barriers_own_rows(name: str) -> None:
    module, s = registry.barrier(name), constants(ShieldParams(barrier=name), DT)
    for gap, v, lead_v, c in states():
        for lead_brake in (0.0, 15.0):  # the shield's |a_min|, and a leader that brakes harder
            row = dispatch.leader_row(s, gap, v, lead_v, c, lead_brake)
            assert row == module.leader_row(s, gap, v, lead_v, c, lead_brake)
        k, w, bound, _ = row
        assert dispatch.lhs(s, k, w, v) == module.lhs(s, k, w, v)
        assert dispatch.barrier_speed(s, k, w, bound) == module.barrier_speed(s, k, w, bound)
        rear = (s, gap, lead_v, v, c, v + 0.5)
        assert dispatch.rear_row(*rear) == module.rear_row(*rear)


@pytest.mark.parametrize("name", registry.NAMES)
def test_the_barrier_speed_is_where_the_leader_row_binds(name: str) -> None:
    module, s = registry.barrier(name), constants(ShieldParams(barrier=name), DT)
    for gap, v, lead_v, c in states(1):
        for lead_brake in (0.0, 15.0):
            k, w, bound, _ = module.leader_row(s, gap, v, lead_v, c, lead_brake)
            v_cbf = module.barrier_speed(s, k, w, bound)
            if np.isfinite(gap) and v_cbf > 0.0:
                assert module.lhs(s, k, w, v_cbf) == pytest.approx(bound, rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("name", registry.NAMES)
@pytest.mark.parametrize("v", [5.0, 25.0])
def test_steady_following_settles_at_the_barriers_equilibrium_gap(name: str, v: float) -> None:
    shield = HybridSafetyShield(ShieldParams(barrier=name))
    gap_eq = equilibrium_gap(shield, v, DT)
    rollout = follow(shield, gap_eq + 10.0, v, v, np.zeros((1, 1500)), DT)
    assert rollout.gap[0] == pytest.approx(gap_eq, abs=1e-3)
    assert rollout.v_ego[0] == pytest.approx(v, abs=1e-4)


@pytest.mark.parametrize("name", registry.NAMES)
def test_cvxpy_with_the_barriers_rows_agrees_with_the_closed_form(name: str) -> None:
    pytest.importorskip("cvxpy")
    rows = states(2, 12)
    state = NeighbourState(v=rows[:, 1], lead_gap=rows[:, 0], lead_v=rows[:, 2], cos_heading=rows[:, 3])
    v_ll = rows[:, 1] + 6.0 * DT
    exact = HybridSafetyShield(ShieldParams(barrier=name)).certify(state, v_ll, DT)
    for mode in ("compiled", "problem"):
        solved = HybridSafetyShield(ShieldParams(barrier=name, solver="cvxpy", cvxpy_mode=mode)).certify(
            state, v_ll, DT
        )
        assert not solved.solver_fallback
        np.testing.assert_allclose(solved.v_safe, exact.v_safe, atol=1e-6)
