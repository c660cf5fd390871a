"""The lateral rule (paper Eq. 20-21): refuse a lane change into a gap that is too small, abort one that becomes
unsafe midway, allow a safe one — for both barrier families."""

from __future__ import annotations

import numpy as np
import pytest

from marl_hss_sumo.shield import HybridSafetyShield, NeighbourState, ShieldParams

DT = 0.067
BARRIERS = ["paper", "braking"]


def lane_change_state(
    tl_gap: float, tr_gap: float, in_progress: bool = False, v: float = 25.0
) -> NeighbourState:
    return NeighbourState(
        v=[v],
        tl_gap=[tl_gap],
        tl_v=[v],
        tr_gap=[tr_gap],
        tr_v=[v],
        lane_change=[True],
        lc_in_progress=[in_progress],
    )


def certify(barrier: str, state: NeighbourState):
    shield = HybridSafetyShield(ShieldParams(barrier=barrier))
    return shield.certify(state, state.v.copy(), DT)


@pytest.mark.parametrize("barrier", BARRIERS)
def test_safe_lane_change_is_allowed(barrier: str) -> None:
    result = certify(barrier, lane_change_state(tl_gap=120.0, tr_gap=120.0))
    assert result.lc_allowed[0] and not result.lc_refused[0] and not result.lc_aborted[0]
    assert result.h_tl[0] > 0 and result.h_tr[0] > 0


@pytest.mark.parametrize("barrier", BARRIERS)
@pytest.mark.parametrize(("tl_gap", "tr_gap"), [(5.0, 120.0), (120.0, 5.0), (5.0, 5.0)])
def test_lane_change_into_a_small_gap_is_refused(barrier: str, tl_gap: float, tr_gap: float) -> None:
    result = certify(barrier, lane_change_state(tl_gap, tr_gap))
    assert not result.lc_allowed[0] and result.lc_refused[0] and not result.lc_aborted[0]
    assert result.summary()["lc_refused"] == 1


@pytest.mark.parametrize("barrier", BARRIERS)
def test_lane_change_that_becomes_unsafe_midway_is_aborted(barrier: str) -> None:
    """A target-rear vehicle closing in fast: allowed at the start, aborted (return to the origin lane) later."""
    shield = HybridSafetyShield(ShieldParams(barrier=barrier))
    ego_v, rear_v = 25.0, 33.0
    tr_gap = 60.0 if barrier == "paper" else 100.0
    decisions = []
    for step in range(200):
        state = NeighbourState(
            v=[ego_v], tr_gap=[tr_gap], tr_v=[rear_v], lane_change=[True], lc_in_progress=[step > 0]
        )
        result = shield.certify(state, np.array([ego_v]), DT)
        decisions.append((result.lc_allowed[0], result.lc_aborted[0]))
        if not result.lc_allowed[0]:
            break
        tr_gap += DT * (ego_v - rear_v)
    assert decisions[0] == (True, False)  # it may start
    assert decisions[-1] == (False, True)  # and is called off midway
    assert result.h_tr[0] >= 0  # called off before the rear vehicle's barrier is even violated


@pytest.mark.parametrize("barrier", BARRIERS)
def test_no_lane_change_means_no_lateral_check(barrier: str) -> None:
    state = NeighbourState(v=[25.0], tl_gap=[1.0], tl_v=[0.0], tr_gap=[1.0], tr_v=[40.0], lane_change=[False])
    result = certify(barrier, state)
    assert result.lc_allowed[0] and not result.lc_refused[0]
    assert np.isinf(result.h_tl[0]) and np.isinf(result.h_tr[0])


@pytest.mark.parametrize("barrier", BARRIERS)
def test_empty_target_lane_is_safe(barrier: str) -> None:
    result = certify(barrier, lane_change_state(np.inf, np.inf))
    assert result.lc_allowed[0]


def test_lateral_rule_is_vectorised_and_independent_per_vehicle() -> None:
    state = NeighbourState(
        v=[25.0, 25.0, 25.0, 25.0],
        tl_gap=[120.0, 5.0, 120.0, 5.0],
        tl_v=[25.0] * 4,
        tr_gap=[120.0, 120.0, 120.0, 120.0],
        tr_v=[25.0] * 4,
        lane_change=[True, True, False, False],
        lc_in_progress=[False, True, False, False],
    )
    result = certify("paper", state)
    assert result.lc_allowed.tolist() == [True, False, True, True]
    assert result.lc_refused.tolist() == [False, False, False, False]
    assert result.lc_aborted.tolist() == [False, True, False, False]


def test_paper_lateral_uses_the_rear_vehicles_worst_case_speed() -> None:
    """x_safe of the target-rear barrier is tau·(v_r + a_max·dt), not tau·v_e (paper Eq. 21)."""
    v_rear = 20.0
    gap = 0.5 * (v_rear + 6.0 * DT) + 6.1 * DT * 0.5 + 0.1
    state = NeighbourState(v=[5.0], tr_gap=[gap], tr_v=[v_rear], lane_change=[True])
    result = certify("paper", state)
    assert result.h_tr[0] == pytest.approx(0.1)


def test_braking_family_is_stricter_at_equal_speeds() -> None:
    """Same-speed target gap of 30 m at 25 m/s: fine for the paper barrier, refused by the braking barrier at
    the paper's decay rate (its invariance condition reserves the worst-case one-step loss ≈ v·dt, divided by
    eta); at its own default rate 1.0 the braking barrier accepts it too."""
    assert certify("paper", lane_change_state(30.0, 30.0)).lc_allowed[0]
    slow = HybridSafetyShield(ShieldParams(barrier="braking", braking_eta=0.0325))
    state = lane_change_state(30.0, 30.0)
    assert not slow.certify(state, state.v.copy(), DT).lc_allowed[0]
    assert certify("braking", lane_change_state(30.0, 30.0)).lc_allowed[0]


# -- an allowed lane change lands inside the braking barrier's invariant set ---------------------------------
@pytest.mark.parametrize("eta", [0.0325, 0.3, 1.0])
def test_an_allowed_lane_change_never_leaves_the_ego_or_the_new_follower_with_h_below_zero(
    eta: float,
) -> None:
    """Random ego / target-lead / target-rear states; wherever the braking rule allows the change, step the ego
    at its certified speed, the target-lead braking at a_min and the rear accelerating up to a_max: both new
    pairs (ego behind target-lead, rear behind ego) still have h_b >= 0, so their QPs stay feasible forever."""
    from marl_hss_sumo.shield.barriers import leader_constraint

    params = ShieldParams(barrier="braking", braking_eta=eta)
    shield = HybridSafetyShield(params)
    rng = np.random.default_rng(int(eta * 1000))
    n = 20000
    v, tl_v, tr_v = rng.uniform(0, 35, n), rng.uniform(0, 35, n), rng.uniform(0, 35, n)
    tl_gap, tr_gap = rng.uniform(-2, 120, n), rng.uniform(-2, 120, n)
    state = NeighbourState(
        v=v, tl_gap=tl_gap, tl_v=tl_v, tr_gap=tr_gap, tr_v=tr_v, lane_change=np.ones(n, bool)
    )
    request = v + rng.uniform(params.a_min, params.a_max, n) * DT
    result = shield.certify(state, request, DT)
    ok = result.lc_allowed
    assert 0.05 < ok.mean() < 0.95  # both outcomes well represented
    v_next = result.v_safe
    tl_next = np.maximum(tl_v + params.a_min * DT, 0.0)
    tr_next = tr_v + rng.uniform(0.0, 1.0, n) * params.a_max * DT  # any rear behaviour up to a_max
    tl_gap_next = tl_gap + DT * (tl_next - v_next)
    tr_gap_next = tr_gap + DT * (v_next - tr_next)
    ones = np.ones(n)
    h_ego = leader_constraint(params, DT, tl_gap_next, v_next, tl_next, ones).h_now
    h_rear = leader_constraint(params, DT, tr_gap_next, tr_next, v_next, ones).h_now
    assert (h_ego[ok] >= -1e-9).all() and (h_rear[ok] >= -1e-9).all()
