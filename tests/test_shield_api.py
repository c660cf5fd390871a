"""The shield's public face: validated configuration and inputs, telemetry, control limits, no SUMO/torch."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from marl_hss_sumo.shield import HybridSafetyShield, NeighbourState, Obstacles, ShieldParams, ShieldResult

DT = 0.067


@pytest.mark.parametrize(
    ("field", "value", "allowed"),
    [
        ("tau", 0.0, "greater than 0"),
        ("tau", float("nan"), "finite number"),
        ("eta", 1.5, "less than or equal to 1"),
        ("a_min", 1.0, "less than 0"),
        ("a_max", -1.0, "greater than 0"),
        ("slack_weight", 1e18, "less than or equal to 1000000000000"),
        ("barrier", "cbf", "'paper'"),
        ("solver", "osqp", "'closed_form' or 'cvxpy'"),
        ("cvxpy_mode", "fast", "'compiled' or 'problem'"),
    ],
)
def test_params_reject_bad_values_naming_field_and_range(field: str, value: object, allowed: str) -> None:
    with pytest.raises(ValueError, match=rf"(?s)ShieldParams\n{field}\n.*{re.escape(allowed)}"):
        ShieldParams(**{field: value})


def test_params_are_frozen_and_default_to_the_paper() -> None:
    params = ShieldParams()
    assert (params.tau, params.eta, params.a_min, params.a_max) == (0.5, 0.0325, -12.5, 6.0)
    assert params.barrier == "paper" and params.solver == "closed_form"
    assert params.x_buff(1 / 15) == pytest.approx(6.1 / 15 * 0.5)
    with pytest.raises(ValueError, match="frozen"):
        params.tau = 1.0  # type: ignore[misc]


def test_state_defaults_mean_nothing_around() -> None:
    state = NeighbourState.empty(3)
    assert len(state) == 3
    assert np.all(np.isinf(state.lead_gap)) and np.all(state.cos_heading == 1.0)
    assert not state.lane_change.any()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"v": [1.0, -1.0]}, "v must be finite and >= 0"),
        ({"v": [[1.0]]}, "1-D"),
        ({"v": [1.0, 2.0], "lead_gap": [1.0, 2.0, 3.0]}, r"lead_gap must have shape \(2,\)"),
        ({"v": [1.0], "lead_gap": [float("nan")]}, "lead_gap must be a number or"),
        ({"v": [1.0], "lead_gap": [10.0], "lead_v": [-3.0]}, "lead_v must be finite"),
        ({"v": [1.0], "cos_heading": [0.0]}, r"cos_heading must be in \(0, 1\]"),
    ],
)
def test_state_rejects_bad_arrays(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        NeighbourState(**kwargs)


def test_absent_neighbour_speed_is_ignored() -> None:
    state = NeighbourState(v=[10.0], lead_gap=[np.inf], lead_v=[np.nan])
    assert state.lead_v[0] == 0.0


def test_certify_validates_its_arguments() -> None:
    shield = HybridSafetyShield()
    state = NeighbourState(v=[10.0, 12.0])
    with pytest.raises(ValueError, match="v_ll must have shape"):
        shield.certify(state, np.array([10.0]), DT)
    with pytest.raises(ValueError, match="dt must be"):
        shield.certify(state, np.array([10.0, 12.0]), 0.0)
    with pytest.raises(ValueError, match="v_ll must be finite"):
        shield.certify(state, np.array([10.0, np.nan]), DT)


def test_no_leader_passes_the_request_through() -> None:
    shield = HybridSafetyShield()
    state = NeighbourState(v=[20.0])
    result = shield.certify(state, np.array([20.2]), DT)
    assert result.v_safe[0] == pytest.approx(20.2)
    assert not result.intervened[0] and not result.infeasible[0] and result.lc_allowed[0]
    assert np.isinf(result.h_lead[0]) and result.slack[0] == 0.0


def test_close_leader_intervenes_and_reports_telemetry() -> None:
    shield = HybridSafetyShield()
    state = NeighbourState(v=[25.0], lead_gap=[13.0], lead_v=[25.0])
    result = shield.certify(state, np.array([25.0 + 6.0 * DT]), DT)
    assert result.intervened[0] and not result.infeasible[0]
    assert result.v_safe[0] < 25.0 + 6.0 * DT
    assert result.a_safe[0] == pytest.approx((result.v_safe[0] - 25.0) / DT)
    # The certified speed satisfies the invariance condition exactly (active constraint).
    assert result.h_lead_next[0] == pytest.approx((1 - 0.0325) * result.h_lead[0], abs=1e-9)
    summary = result.summary()
    assert summary["interventions"] == 1 and summary["infeasible"] == 0 and summary["vehicles"] == 1


def test_infeasible_is_flagged_and_brakes_at_a_min() -> None:
    shield = HybridSafetyShield()
    state = NeighbourState(v=[30.0], lead_gap=[2.0], lead_v=[0.0])  # a wall 2 m ahead at 30 m/s
    result = shield.certify(state, np.array([30.4]), DT)
    assert result.infeasible[0] and result.slack[0] > 0.0
    assert result.a_safe[0] == pytest.approx(-12.5)
    assert result.summary()["infeasible"] == 1


def test_braking_at_standstill_does_not_reverse() -> None:
    shield = HybridSafetyShield()
    state = NeighbourState(v=[0.3], lead_gap=[-0.5], lead_v=[0.0])
    result = shield.certify(state, np.array([0.5]), DT)
    assert result.infeasible[0] and result.v_safe[0] == 0.0
    assert result.a_safe[0] >= -12.5


def test_limited_is_separate_from_intervened() -> None:
    shield = HybridSafetyShield()
    result = shield.certify(NeighbourState(v=[20.0]), np.array([25.0]), DT)  # asks for +75 m/s²
    assert result.limited[0] and not result.intervened[0]
    assert result.v_safe[0] == pytest.approx(20.0 + 6.0 * DT)


def test_empty_step_is_fine() -> None:
    for solver in ("closed_form", "cvxpy"):
        result = HybridSafetyShield(ShieldParams(solver=solver)).certify(
            NeighbourState.empty(0), np.zeros(0), DT
        )
        assert isinstance(result, ShieldResult) and len(result) == 0


speeds = st.floats(0.0, 45.0)
gaps = st.one_of(st.floats(-10.0, 200.0), st.just(np.inf))


@given(
    v=st.lists(speeds, min_size=1, max_size=8),
    data=st.data(),
    barrier=st.sampled_from(["paper", "braking"]),
    dt=st.sampled_from([0.01, 0.067, 0.1, 0.2]),
)
def test_control_limits_always_hold(v: list[float], data: st.DataObject, barrier: str, dt: float) -> None:
    n = len(v)
    state = NeighbourState(
        v=v,
        lead_gap=data.draw(st.lists(gaps, min_size=n, max_size=n)),
        lead_v=data.draw(st.lists(speeds, min_size=n, max_size=n)),
        cos_heading=data.draw(st.lists(st.floats(0.5, 1.0), min_size=n, max_size=n)),
    )
    v_ll = np.array(data.draw(st.lists(st.floats(-100.0, 100.0), min_size=n, max_size=n)))
    result = HybridSafetyShield(ShieldParams(barrier=barrier)).certify(state, v_ll, dt)
    dv = result.v_safe - state.v
    assert np.all(dv >= -12.5 * dt - 1e-12) and np.all(dv <= 6.0 * dt + 1e-12)
    assert np.all(result.v_safe >= 0.0)
    assert np.all((result.a_safe >= -12.5 - 1e-9) & (result.a_safe <= 6.0 + 1e-9))
    # Infeasible means braking as hard as allowed; feasible means the barrier condition holds.
    assert np.allclose(
        result.v_safe[result.infeasible], np.maximum(state.v + -12.5 * dt, 0.0)[result.infeasible]
    )
    feasible = ~result.infeasible
    assert np.all(result.slack[feasible] <= 1e-6)


def test_shield_imports_neither_sumo_nor_torch_nor_cvxpy() -> None:
    code = (
        "import sys, numpy as np\n"
        "from marl_hss_sumo.shield import HybridSafetyShield, NeighbourState\n"
        "HybridSafetyShield().certify(NeighbourState(v=[1.0]), np.array([1.0]), 0.067)\n"
        "bad = [m for m in ('torch', 'traci', 'libsumo', 'sumolib', 'cvxpy') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("barrier", ["paper", "braking"])
@pytest.mark.parametrize("solver", ["closed_form", "cvxpy"])
def test_several_obstacles_per_car_certify_against_the_closest_bound(barrier, solver):
    """A car with its leader and two more obstacles (a wall, a second lane's leader) gets the smallest of the
    three single-obstacle answers, and their flags or-ed; other cars are unaffected."""
    shield = HybridSafetyShield(ShieldParams(barrier=barrier, solver=solver))
    v, request = np.array([25.0, 22.0]), np.array([26.0, 23.0])
    more = Obstacles(vehicle=[0, 0], gap=[60.0, 9.0], v=[0.0, 18.0])
    both = shield.certify(
        NeighbourState(v=v, lead_gap=[40.0, 30.0], lead_v=[25.0, 22.0], ahead=more), request, DT
    )
    singles = [
        shield.certify(NeighbourState(v=v[:1], lead_gap=[gap], lead_v=[speed]), request[:1], DT)
        for gap, speed in ((40.0, 25.0), (60.0, 0.0), (9.0, 18.0))
    ]
    assert both.v_safe[0] == pytest.approx(min(r.v_safe[0] for r in singles), abs=1e-6)
    assert both.infeasible[0] == any(r.infeasible[0] for r in singles)
    assert both.h_lead[0] == pytest.approx(min(r.h_lead[0] for r in singles))
    alone = shield.certify(NeighbourState(v=v[1:], lead_gap=[30.0], lead_v=[22.0]), request[1:], DT)
    assert both.v_safe[1] == pytest.approx(alone.v_safe[0], abs=1e-6)


def test_obstacles_must_name_a_vehicle_of_the_state():
    with pytest.raises(ValueError, match="ahead.vehicle must index"):
        NeighbourState(v=[10.0], ahead=Obstacles(vehicle=[1], gap=[5.0], v=[0.0]))
    with pytest.raises(ValueError, match="one length"):
        Obstacles(vehicle=[0, 1], gap=[5.0], v=[0.0])
