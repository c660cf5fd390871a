"""The guarantees in closed loop (Euler with the shield's own model), the paper barrier's documented
counterexamples, and the steady-following equilibria. No SUMO needed."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from marl_hss_sumo.shield import HybridSafetyShield, NeighbourState, ShieldParams
from marl_hss_sumo.shield.barriers import stopping_excess
from marl_hss_sumo.shield.rollout import equilibrium_gap, follow

DT = 0.067
A_MIN, A_MAX = -12.5, 6.0
PAPER = HybridSafetyShield(ShieldParams(barrier="paper"))
BRAKING = HybridSafetyShield(ShieldParams(barrier="braking"))  # at its default decay rate
BRAKING_ETAS = (0.0325, 0.3, 0.6, 1.0)  # the paper's rate and the sweep of docs/results.md
TAU = 0.5
TH_TOLERANCE = 0.01  # s: the barrier holds at the policy's dt, not between SUMO steps

# A leader programme: up to 6 segments of constant acceleration, each 1-100 steps, always ending with a
# braking-to-a-stop segment often enough (a_min is drawn with extra weight).
segment = st.tuples(
    st.integers(1, 100), st.one_of(st.just(A_MIN), st.floats(A_MIN, A_MAX), st.just(A_MAX), st.just(0.0))
)
programmes = st.lists(segment, min_size=1, max_size=6)


def leader_profile(segments: list[tuple[int, float]], brake_at_end: bool = True) -> np.ndarray:
    parts = [np.full(steps, accel) for steps, accel in segments]
    if brake_at_end:
        parts.append(np.full(60, A_MIN))  # 30 m/s to a stop takes 36 steps
    return np.concatenate(parts)[None, :]


def random_programmes(rng: np.random.Generator, n: int, steps: int, accel_high: float) -> np.ndarray:
    """Piecewise-constant accelerations, switching with probability 4 % a step; a_min drawn 30 % of the time."""
    accel = np.empty((n, steps))
    current = rng.uniform(A_MIN, accel_high, n)
    for t in range(steps):
        switch = rng.random(n) < 0.04
        fresh = np.where(rng.random(n) < 0.3, A_MIN, rng.uniform(A_MIN, accel_high, n))
        current = np.where(switch, fresh, current)
        accel[:, t] = current
    return accel


# -- braking barrier: forward invariant under the acceleration limits ---------------------------------------
@pytest.mark.parametrize("eta", BRAKING_ETAS)
@given(
    v_ego=st.floats(0.0, 40.0),
    v_leader=st.floats(0.0, 40.0),
    margin=st.one_of(st.just(0.0), st.floats(0.0, 60.0)),
    cos_heading=st.one_of(st.just(1.0), st.floats(0.8, 1.0)),
    segments=programmes,
)
def test_braking_barrier_is_forward_invariant(
    eta: float,
    v_ego: float,
    v_leader: float,
    margin: float,
    cos_heading: float,
    segments: list[tuple[int, float]],
) -> None:
    shield = HybridSafetyShield(ShieldParams(barrier="braking", braking_eta=eta))
    params = shield.params
    # Start anywhere in the safe set: h_b = margin >= 0.
    gap = (
        TAU * v_ego
        + params.x_buff(DT)
        + stopping_excess(np.array(v_ego), np.array(v_leader), params)
        + margin
    )
    rollout = follow(shield, gap, v_ego, v_leader, leader_profile(segments), DT, cos_heading=cos_heading)
    assert rollout.infeasible_steps[0] == 0
    assert not rollout.collided[0]
    assert rollout.min_h[0] >= -1e-6  # h_b(t) >= 0 at every step: the set itself is invariant
    assert rollout.min_headway[0] >= TAU - TH_TOLERANCE


@pytest.mark.parametrize("eta", BRAKING_ETAS)
def test_braking_barrier_from_30_ms_to_a_stop(eta: float) -> None:
    shield = HybridSafetyShield(ShieldParams(barrier="braking", braking_eta=eta))
    gap = equilibrium_gap(shield, 30.0, DT)
    profile = np.concatenate([np.zeros(20), np.full(60, A_MIN), np.zeros(40)])[None, :]
    rollout = follow(shield, gap, 30.0, 30.0, profile, DT)
    assert rollout.infeasible_steps[0] == 0 and not rollout.collided[0]
    assert rollout.min_h[0] >= -1e-9 and rollout.min_headway[0] >= TAU
    assert rollout.v_leader[0] == 0.0 and rollout.gap[0] >= shield.params.x_buff(DT)


@pytest.mark.parametrize("eta", BRAKING_ETAS)
def test_braking_barrier_many_adversarial_rollouts(eta: float) -> None:
    shield = HybridSafetyShield(ShieldParams(barrier="braking", braking_eta=eta))
    rng = np.random.default_rng(20240601)
    n, steps = 2000, 400
    v_ego, v_leader = rng.uniform(0, 35, n), rng.uniform(0, 35, n)
    gap = (
        TAU * v_ego + shield.params.x_buff(DT) + stopping_excess(v_ego, v_leader, shield.params)
    ) + rng.exponential(5.0, n)
    rollout = follow(
        shield, gap, v_ego, v_leader, random_programmes(rng, n, steps, A_MAX), DT, v_leader_max=50
    )
    assert rollout.infeasible_steps.sum() == 0
    assert not rollout.collided.any()
    assert rollout.min_headway.min() >= TAU - TH_TOLERANCE


@pytest.mark.slow
@pytest.mark.parametrize("eta", BRAKING_ETAS)
def test_braking_barrier_millions_of_adversarial_steps(eta: float) -> None:
    shield = HybridSafetyShield(ShieldParams(barrier="braking", braking_eta=eta))
    rng = np.random.default_rng(7)
    for _ in range(5):  # 5 × 4000 × 600 = 12 M steps
        n, steps = 4000, 600
        v_ego, v_leader = rng.uniform(0, 40, n), rng.uniform(0, 40, n)
        gap = (
            TAU * v_ego + shield.params.x_buff(DT) + stopping_excess(v_ego, v_leader, shield.params)
        ) + rng.exponential(3.0, n)
        rollout = follow(shield, gap, v_ego, v_leader, random_programmes(rng, n, steps, A_MAX), DT)
        assert rollout.infeasible_steps.sum() == 0
        assert rollout.min_headway.min() >= TAU - TH_TOLERANCE


# -- paper barrier: safe from scenario-like states, not forward invariant -----------------------------------
@given(
    v_ego=st.floats(25.0, 27.0),
    v_leader=st.floats(25.0, 27.0),
    gap=st.floats(37.0, 100.0),
    segments=programmes,
)
def test_paper_barrier_no_collision_from_scenario_states(
    v_ego: float, v_leader: float, gap: float, segments: list[tuple[int, float]]
) -> None:
    # Scenario-like: the leader never exceeds the scenario's top target speed (30 m/s).
    rollout = follow(PAPER, gap, v_ego, v_leader, leader_profile(segments), DT, v_leader_max=30.0)
    assert not rollout.collided[0]


def test_paper_barrier_many_scenario_rollouts() -> None:
    rng = np.random.default_rng(11)
    n, steps = 4000, 500
    rollout = follow(
        PAPER,
        rng.uniform(37, 100, n),
        rng.uniform(25, 27, n),
        rng.uniform(25, 27, n),
        random_programmes(rng, n, steps, A_MAX),
        DT,
        v_leader_max=30.0,
    )
    assert not rollout.collided.any()
    assert rollout.ever_infeasible.any()  # the limitation is real in these rollouts too


@given(
    v_ego=st.floats(25.0, 27.0),
    v_leader=st.floats(25.0, 27.0),
    gap=st.floats(37.0, 100.0),
    segments=st.lists(st.tuples(st.integers(1, 100), st.floats(A_MIN, 0.0)), min_size=1, max_size=6),
)
def test_paper_barrier_headway_holds_while_feasible(
    v_ego: float, v_leader: float, gap: float, segments: list[tuple[int, float]]
) -> None:
    """Over every rollout in which the QP stayed feasible, TH >= tau - 0.01 s — for a leader that does not
    accelerate (with an accelerating leader the held offset drifts: see the next test)."""
    rollout = follow(PAPER, gap, v_ego, v_leader, leader_profile(segments), DT, v_leader_max=30.0)
    if rollout.infeasible_steps[0] == 0:
        assert rollout.min_headway[0] >= TAU - TH_TOLERANCE
    assert not rollout.collided[0]


def test_paper_counterexample_hard_braking_makes_the_qp_infeasible() -> None:
    """Documented limitation: from a state in the safe set (h = 0) with the ego 6.8 m/s faster, a leader braking
    at a_min to a stop makes the QP infeasible; the shield flags it and brakes at a_min; TH falls below tau."""
    v_ego, v_leader = 30.0, 23.2
    gap = TAU * v_ego + PAPER.params.x_buff(DT)  # h_paper = 0: inside the paper's safe set
    profile = np.full((1, 120), A_MIN)
    rollout = follow(PAPER, gap, v_ego, v_leader, profile, DT)
    assert rollout.infeasible_steps[0] > 10
    assert rollout.min_headway[0] < TAU - TH_TOLERANCE
    assert not rollout.collided[0]
    # The very first step is infeasible: flagged, with the slack used, braking at a_min.
    state = NeighbourState(v=[v_ego], lead_gap=[gap], lead_v=[v_leader])
    first = PAPER.certify(state, np.array([v_ego + A_MAX * DT]), DT)
    assert first.infeasible[0] and first.slack[0] > 0 and first.a_safe[0] == pytest.approx(A_MIN)
    # The braking barrier does not count this state as safe at all.
    assert stopping_excess(np.array(v_ego), np.array(v_leader), BRAKING.params) > 0
    assert BRAKING.certify(state, np.array([v_ego + A_MAX * DT]), DT).h_lead[0] < 0


def test_paper_counterexample_accelerating_leader_erodes_the_headway_without_infeasibility() -> None:
    """Documented limitation: the paper holds tau·v_e over the step and x_buff covers one step of acceleration
    only; behind a leader accelerating at a_max the true h drifts towards -tau·a·dt/eta and TH < tau although
    every step is feasible."""
    gap = equilibrium_gap(PAPER, 15.0, DT)
    profile = np.full((1, 38), A_MAX)  # 15 -> 30 m/s
    rollout = follow(PAPER, gap, 15.0, 15.0, profile, DT, v_leader_max=30.0)
    assert rollout.infeasible_steps[0] == 0
    assert rollout.min_headway[0] < TAU - 0.04
    assert rollout.min_h[0] < -PAPER.params.x_buff(DT)
    # Same situation, braking barrier: TH stays above tau.
    rollout = follow(BRAKING, equilibrium_gap(BRAKING, 15.0, DT), 15.0, 15.0, profile, DT, v_leader_max=30.0)
    assert rollout.infeasible_steps[0] == 0 and rollout.min_headway[0] >= TAU


# -- equilibrium of steady following ------------------------------------------------------------------------
@pytest.mark.parametrize("barrier", ["paper", *(f"braking:{eta}" for eta in BRAKING_ETAS)])
@pytest.mark.parametrize("v", [0.5, 5.0, 15.0, 25.0, 30.0])
@pytest.mark.parametrize("dt", [0.067, 0.1])
def test_steady_following_converges_to_the_predicted_gap(barrier: str, v: float, dt: float) -> None:
    name, _, eta = barrier.partition(":")
    shield = HybridSafetyShield(ShieldParams(barrier=name, braking_eta=float(eta or 1.0)))
    gap_eq = equilibrium_gap(shield, v, dt)
    # Start 10 m behind the equilibrium, both at v; the ego asks for full acceleration, the leader cruises.
    rollout = follow(shield, gap_eq + 10.0, v, v, np.zeros((1, 1500)), dt)
    assert rollout.gap[0] == pytest.approx(gap_eq, abs=1e-3)
    assert rollout.v_ego[0] == pytest.approx(v, abs=1e-4)


def test_equilibrium_formulas() -> None:
    """Closed forms at dt = 0.067 s, v = 25 m/s (docs/shield.md)."""
    x_buff = 6.1 * DT * 0.5
    h_paper = 12.5 * DT**2 / 0.0325
    h_braking = DT * (25.0 + 12.5 * DT / 2)  # divided by the braking barrier's decay rate
    slow_braking = HybridSafetyShield(ShieldParams(barrier="braking", braking_eta=0.0325))
    assert equilibrium_gap(PAPER, 25.0, DT) == pytest.approx(12.5 + x_buff + h_paper)
    assert equilibrium_gap(BRAKING, 25.0, DT) == pytest.approx(12.5 + x_buff + h_braking / 1.0)
    assert equilibrium_gap(slow_braking, 25.0, DT) == pytest.approx(12.5 + x_buff + h_braking / 0.0325)
    assert equilibrium_gap(PAPER, 25.0, DT) / 25.0 == pytest.approx(0.5772, abs=1e-4)
    assert equilibrium_gap(BRAKING, 25.0, DT) / 25.0 == pytest.approx(
        0.5763, abs=1e-4
    )  # the paper barrier's efficiency
    assert equilibrium_gap(slow_braking, 25.0, DT) / 25.0 == pytest.approx(2.6042, abs=1e-4)
