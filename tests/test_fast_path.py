"""The numba fast path (env/fast.py) is the Python/numpy path, bit for bit: the kernel against the numpy
references on random states (no SUMO), and whole seeded episodes of both paths (SUMO)."""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
import pytest

from marl_hss_sumo.env import fast
from marl_hss_sumo.env.topology import Topology, compute_topology
from marl_hss_sumo.shield.params import ShieldParams
from marl_hss_sumo.shield.shield import HybridSafetyShield
from marl_hss_sumo.shield.state import NeighbourState

pytestmark = pytest.mark.skipif(
    not fast.load(), reason="numba is not installed (or MARL_HSS_SUMO_NO_NUMBA is set): no fast path to test"
)

LANES = (-2.0, -6.0, -10.0)
FIELDS = tuple(f.name for f in dataclasses.fields(Topology) if f.name != "any_moving")  # the arrays
HALF_WIDTH, WALL_X, BAND_HI, ACCEL_Y, RAMP, GAIN, DT = 1.0, 420.0, -4.0, -6.0, 2, 0.6, 0.067


def _same(got: np.ndarray, expected: np.ndarray, name: str) -> None:
    got, expected = np.asarray(got), np.asarray(expected)
    assert got.dtype == expected.dtype and got.tobytes() == expected.tobytes(), (name, got, expected)


def _random_case(rng: np.random.Generator, n: int):
    """Per-slot arrays of a random step: positions with exact ties and near-ties, cars on every lane, some
    moving sideways (lane change or abort), some requesting one, some past the dead end."""
    slots = n + int(rng.integers(0, 3))
    idx = rng.permutation(slots)[:n]
    x = rng.uniform(300.0, 440.0, n)
    if n > 2:
        x[1] = x[0]
        x[2] = np.nextafter(x[0], np.inf)
    if n > 4 and rng.random() < 0.3:
        x[3] = WALL_X
    length = np.full(n, 5.0) if rng.random() < 0.5 else rng.uniform(3.0, 12.0, n)
    y = rng.choice(LANES, n) + rng.choice([0.0, 0.0, 0.3, -0.3, 1.1, -1.9, 2.0], n)
    v = rng.choice([0.0, 0.05, 5.0, 25.0, 27.0, 33.0], n) + rng.choice([0.0, 0.0, 1e-9, 0.4], n)
    heading = rng.choice([0.0, 0.0, 0.05, -0.12, 0.3], n)
    lane = rng.choice([0, 1, 2], n).astype(np.int8)
    goal, target, origin = (np.full(slots, np.nan) for _ in range(3))
    moving = rng.random(n) < 0.4
    changing = (rng.random(n) < 0.4) | (moving & (rng.random(n) < 0.7))
    goal[idx[moving]] = rng.choice(LANES, int(moving.sum()))
    origin[idx[moving | changing]] = rng.choice(LANES, int((moving | changing).sum()))
    target[idx[changing]] = rng.choice(LANES, int(changing.sum()))
    target_speed = rng.choice([20.0, 25.0, 30.0], slots)
    return idx, x, y, length, v, heading, lane, goal, target, origin, target_speed


def _reference_step(params: ShieldParams | None, idx, x, y, length, v, heading, lane, goal_y, target_y,
                    origin_y, target_speed):  # fmt: skip
    """What MergeEnv._topology_of + _motion_and_shield + the headway update compute, from the numpy
    references (compute_topology, HybridSafetyShield.certify with all its checks)."""
    goal, target, origin = goal_y[idx], target_y[idx], origin_y[idx]
    moving, changing = goal == goal, target == target
    committed = moving & (np.abs(y - target) < np.abs(y - origin))
    sees_wall = (y < BAND_HI) | (goal == ACCEL_Y) | (changing & ~committed)
    topo = compute_topology(
        x, y, length, HALF_WIDTH, moving, origin, goal, changing, target, sees_wall, WALL_X
    )
    th = topo.physical_gap / np.maximum(v, 0.1)
    a_ll = np.clip(GAIN * (target_speed[idx] - v), -12.5, 6.0)
    v_ll = np.maximum(0.0, v + a_ll * DT)
    n = len(x)
    if params is None:
        return topo, th, v_ll, np.ones(n, bool), np.zeros(n, bool), np.zeros(n, bool)

    def speed_of(j):
        return np.where(j >= 0, v[j], 0.0)

    owner = list(range(n))
    gaps, lead_v = list(topo.leader_gap), list(speed_of(topo.leader))
    for extra, extra_gap in (
        (topo.origin_leader, topo.origin_leader_gap),
        (topo.goal_leader, topo.goal_leader_gap),
    ):
        for i in range(n):
            if extra[i] >= 0 and extra[i] != topo.leader[i]:
                owner.append(i), gaps.append(extra_gap[i]), lead_v.append(v[extra[i]])
    for i in range(n):
        if topo.wall_gap[i] < np.inf:
            owner.append(i), gaps.append(topo.wall_gap[i]), lead_v.append(0.0)
    cos_heading = np.where(lane == RAMP, np.cos(heading), 1.0)
    rows = np.array(owner)
    lane_change = np.zeros(len(rows), bool)
    lane_change[:n] = changing
    state = NeighbourState(
        v=v[rows], cos_heading=cos_heading[rows], lead_gap=np.array(gaps), lead_v=np.array(lead_v),
        tl_gap=topo.target_lead_gap[rows], tl_v=speed_of(topo.target_lead)[rows],
        tr_gap=topo.target_rear_gap[rows], tr_v=speed_of(topo.target_rear)[rows], lane_change=lane_change,
    )  # fmt: skip
    shield = HybridSafetyShield(params)
    result = shield.certify(state, v_ll[rows], DT)
    v_safe, intervened, infeasible = result.v_safe.copy(), result.intervened.copy(), result.infeasible.copy()
    for r in range(n, len(rows)):
        i = owner[r]
        v_safe[i] = min(v_safe[i], v_safe[r])
        intervened[i] |= intervened[r]
        infeasible[i] |= infeasible[r]
    primary = NeighbourState(
        v=v, cos_heading=cos_heading, lead_gap=topo.leader_gap, lead_v=speed_of(topo.leader),
        tl_gap=topo.target_lead_gap, tl_v=speed_of(topo.target_lead), tr_gap=topo.target_rear_gap,
        tr_v=speed_of(topo.target_rear), lane_change=changing,
    )  # fmt: skip
    allowed = shield.lane_change_allowed(primary, v_safe[:n], DT)  # at the row-wise minimum
    return topo, th, v_safe[:n], allowed, intervened[:n], infeasible[:n]


@pytest.mark.parametrize("seed", range(200))
def test_topology_kernel_is_the_numpy_reference(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 11))
    x = rng.uniform(300.0, 440.0, n)
    if n > 2:
        x[1] = x[0]
        x[2] = np.nextafter(x[0], np.inf)
    length = np.full(n, 5.0) if rng.random() < 0.5 else rng.uniform(3.0, 12.0, n)
    y = rng.choice(LANES, n) + rng.choice([0.0, 0.0, 0.3, -0.3, 1.1, -1.9, 2.0], n)
    moving = rng.random(n) < 0.4 if seed % 7 else np.zeros(n, bool)
    lane_a = np.where(moving, rng.choice(LANES, n), np.nan)
    lane_b = np.where(moving, rng.choice(LANES, n), np.nan)
    changing = ((rng.random(n) < 0.4) | moving) if seed % 7 else np.zeros(n, bool)
    target_y = np.where(changing, rng.choice(LANES, n), np.nan)
    sees_wall = rng.random(n) < 0.5
    args = (x, y, length, 1.0, moving, lane_a, lane_b, changing, target_y, sees_wall, WALL_X)
    reference, compiled = compute_topology(*args), fast.topology(*args)
    for name in FIELDS:
        _same(getattr(compiled, name), getattr(reference, name), name)
    assert compiled.any_moving == reference.any_moving
    assert fast.topology(*args, followers=False).follower is None


@pytest.mark.parametrize("barrier", ["paper", "braking", None])
@pytest.mark.parametrize("seed", range(150))
def test_step_kernel_is_topology_plus_certify(seed, barrier):
    rng = np.random.default_rng(1000 + seed)
    case = _random_case(rng, int(rng.integers(1, 10)))
    params = None if barrier is None else ShieldParams(barrier=barrier)
    topo, th, v_safe, allowed, intervened, infeasible = _reference_step(params, *case)
    idx, x, y, length, v, heading, lane, goal, target, origin, target_speed = case
    p = fast.parameters(
        half_width=HALF_WIDTH, wall_x=WALL_X, band_hi=BAND_HI, accel_y=ACCEL_Y, ramp=RAMP, speed_gain=GAIN,
        ll_a_min=-12.5, ll_a_max=6.0, dt=DT, shield=params, min_speed=0.1, main=0, main_y=-2.0, settle=0.05,
        reach=150.0,
    )  # fmt: skip
    slots = len(goal)
    headway_gap, min_th = np.full(slots, -7.0), np.full(slots, np.inf)
    min_th[idx[:1]] = -1.0  # an earlier step's smaller headway stays
    got = fast.step_kernel(
        p,
        idx,
        x,
        y,
        length,
        v,
        np.cos(heading),
        lane,
        goal,
        target,
        origin,
        target_speed,
        headway_gap,
        min_th,
    )
    for name, value, expected in zip(
        ("v_cmd", "lc_allowed", "intervened", "infeasible"), got, (v_safe, allowed, intervened, infeasible),
        strict=True,
    ):  # fmt: skip
        _same(value, expected, name)
    _same(headway_gap[idx], topo.physical_gap, "headway_gap")
    expected_th = th.copy()
    expected_th[:1] = np.minimum(expected_th[:1], -1.0)
    _same(min_th[idx], expected_th, "step_min_th")


def test_step_kernel_exercises_lane_changes_walls_and_interventions():
    """The random cases above reach every branch that matters (not vacuous)."""
    seen = {"changing": 0, "refused": 0, "wall": 0, "intervened": 0, "infeasible": 0, "extra_rows": 0}
    for seed in range(150):
        for barrier in ("paper", "braking"):
            rng = np.random.default_rng(1000 + seed)
            case = _random_case(rng, int(rng.integers(1, 10)))
            topo, _, _, allowed, intervened, infeasible = _reference_step(
                ShieldParams(barrier=barrier), *case
            )
            changing = case[8][case[0]] == case[8][case[0]]
            seen["changing"] += int(changing.sum())
            seen["refused"] += int((changing & ~allowed).sum())
            seen["wall"] += int((topo.wall_gap < np.inf).sum())
            seen["intervened"] += int(intervened.sum())
            seen["infeasible"] += int(infeasible.sum())
            seen["extra_rows"] += int(((topo.origin_leader >= 0) & (topo.origin_leader != topo.leader)).sum())
    assert all(count > 10 for count in seen.values()), seen


def _digest(env, policy, seeds) -> tuple[str, list[dict]]:
    from marl_hss_sumo.env.audit import make_policy

    digest, metrics = hashlib.sha256(), []

    def feed(obj):
        if isinstance(obj, np.ndarray):
            digest.update(f"{obj.dtype}{obj.shape}".encode() + np.ascontiguousarray(obj).tobytes())
        elif isinstance(obj, dict):
            for key in sorted(obj, key=str):
                digest.update(repr(key).encode())
                feed(obj[key])
        elif isinstance(obj, list | tuple):
            for item in obj:
                feed(item)
        else:
            digest.update(obj.hex().encode() if isinstance(obj, float) else repr(obj).encode())

    for seed in seeds:
        rng, act = np.random.default_rng(seed), make_policy(policy)
        feed(env.reset(seed=seed))
        feed(env.state())
        while env.agents:
            feed(env.step(act(env, rng)))
            feed(env.state())
        metrics.append(env.episode_metrics())
        feed(metrics[-1])
    return digest.hexdigest(), metrics


@pytest.mark.sumo
@pytest.mark.parametrize("scenario", ["light", "moderate"])
@pytest.mark.parametrize("barrier", ["paper", "braking", "none"])
@pytest.mark.parametrize("policy", ["random", "aggressive", "adversarial"])
def test_fast_and_python_paths_give_identical_trajectories(monkeypatch, scenario, barrier, policy):
    from marl_hss_sumo.env.merge_env import make_env

    def build(numba: bool):
        monkeypatch.setenv("MARL_HSS_SUMO_NO_NUMBA", "0" if numba else "1")
        shield, overrides = ("none", ()) if barrier == "none" else ("hss", (f"shield.barrier={barrier}",))
        env = make_env(scenario, shield, overrides)
        assert env._fast is numba
        return env

    seeds = range(3)
    results = []
    for numba in (True, False):
        env = build(numba)
        try:
            results.append(_digest(env, policy, seeds))
        finally:
            env.close()
    assert results[0] == results[1]


@pytest.mark.parametrize("seed", range(200))
def test_observations_kernel_is_build_observations(seed):
    from marl_hss_sumo.env.observation import build_observations, kinematics
    from marl_hss_sumo.scenario import ObservationConfig

    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 10))
    config = ObservationConfig(neighbours=int(rng.integers(0, 6)))
    x = rng.uniform(0.0, 400.0, n)
    if n > 3:  # exact |Δx| ties, and a car exactly at the perception range
        x[1], x[2] = x[0] - 7.0, x[0] + 7.0
        x[3] = x[0] + config.perception_range
    y = rng.choice(LANES, n) + rng.choice([0.0, 0.0, 0.7], n)
    if n > 3:
        y[3] = y[0]
    kin = kinematics(x, y, rng.uniform(0.0, 33.0, n), rng.choice([0.0, 0.1, -0.2], n), config)
    got = fast.observations_kernel(kin, x, y, config.neighbours, config.perception_range)
    _same(got, build_observations(kin, x, y, config), "observations")


@pytest.mark.parametrize("seed", range(200))
def test_reward_kernels_are_local_rewards_and_regional_average(seed):
    from marl_hss_sumo.env import reward
    from marl_hss_sumo.scenario import RewardConfig

    rng = np.random.default_rng(seed)
    n_possible = int(rng.integers(1, 9))
    n = int(rng.integers(1, n_possible + 1))
    slots = np.sort(rng.choice(n_possible, n, replace=False))
    config = RewardConfig(collision=float(rng.choice([0.0, 200.0])), headway=float(rng.uniform(0.0, 5.0)))
    speed = rng.choice([0.0, 5.0, 10.0, 22.0, 30.0, 35.0], n_possible) + rng.choice([0.0, 0.3], n_possible)
    centre = rng.uniform(0.0, 700.0, n_possible)
    lane = rng.integers(0, 3, n_possible)
    accel = 1
    gap = rng.choice([np.inf, 0.0, 0.05, 12.0, 80.0], n_possible) + rng.choice([0.0, 1.3], n_possible)
    crashed = rng.random(n) < 0.3
    neighbours = rng.integers(-1, n_possible, (n_possible, 4))  # -1: none; a slot not in ``slots``: none too

    terms = reward.local_rewards(
        config, speed[slots], centre[slots], lane[slots] == accel, gap[slots], crashed, 420.0
    )
    assert tuple(terms) == reward.TERMS  # the order of the sum
    local = sum(terms.values())
    position = np.full(n_possible + 1, -1)
    position[slots] = np.arange(n)
    regional = reward.regional_average(local, position[neighbours[slots]])

    r = fast.reward_parameters(config, 420.0, reward.MIN_GAP_FOR_LOG)
    arguments = fast.reward_arguments_kernel(r, slots, speed, centre, gap)
    got_terms, got_local, got_regional = fast.rewards_kernel(
        r,
        slots,
        speed,
        lane,
        accel,
        crashed,
        np.exp(arguments[0]),
        np.log(arguments[1]),
        neighbours,
        n_possible,
    )
    for k, name in enumerate(reward.TERMS):
        _same(got_terms[k], terms[name], name)
    _same(got_local, local, "local")
    _same(got_regional, regional, "regional")
