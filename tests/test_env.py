"""The co-simulation env on a real SUMO: PettingZoo conformance, safety with the shield, the unsafe baseline,
merging and aborting, determinism."""

from __future__ import annotations

import functools
import hashlib

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from marl_hss_sumo.audit import run_audit
from marl_hss_sumo.env import motion, topology
from marl_hss_sumo.env.merge_env import FASTER, IDLE, LANE_LEFT, SLOWER, MergeEnv
from marl_hss_sumo.scenario import Spawn, load_scenario
from marl_hss_sumo.sumo import network as road
from marl_hss_sumo.sumo.simulation import ACCEL, MAIN

pytestmark = pytest.mark.sumo

TAU = 0.5


@pytest.mark.parametrize("scenario", ["light", "moderate"])
@pytest.mark.parametrize("shield", ["hss", "none"])
def test_pettingzoo_parallel_api(make, scenario, shield):
    parallel_api_test(make(scenario, shield), num_cycles=120)


def _traci_env(scenario: str, shield: str) -> MergeEnv:
    return MergeEnv(load_scenario(scenario, ["simulation.backend=traci"]), shield=shield)


@pytest.mark.parametrize("scenario", ["moderate"])  # the denser road; light's cars are a subset of its draws
@pytest.mark.parametrize("shield", ["hss", "none"])
def test_pettingzoo_seed_test(scenario, shield):
    # parallel_seed_test steps two envs side by side: libsumo allows one simulation per process, traci many
    parallel_seed_test(functools.partial(_traci_env, scenario, shield), num_cycles=30)


def test_agents_are_a_pool_never_revived(make):
    env = make("moderate", "none")
    assert len(env.possible_agents) == 8
    seen_done, actions_taken, left_early = set(), set(), 0
    for seed in range(5):
        _, _ = env.reset(seed=seed)
        assert 4 <= len(env.agents) <= 8 and set(env.agents) <= set(env.possible_agents)
        seen_done.clear()
        rng = np.random.default_rng(seed)  # once per episode: every agent draws its own actions
        while env.agents:
            actions = {a: int(rng.integers(5)) for a in env.agents}
            actions_taken |= set(actions.values())
            _, _, terms, truncs, _ = env.step(actions)
            seen_done |= {a for a in terms if terms[a] or truncs[a]}
            assert not (set(env.agents) & seen_done)
            left_early += bool(seen_done and env.agents)
    assert actions_taken == set(range(5))
    # a car that reaches the road's end leaves while the other drives on, and is never back
    env.reset(seed=0, options={"spawns": [Spawn(False, 1300.0, 30.0), Spawn(False, 200.0, 20.0)]})
    gone = set()
    while env.agents:
        _, _, terms, truncs, _ = env.step(dict.fromkeys(env.agents, IDLE))
        gone |= {a for a in terms if terms[a] or truncs[a]}
        assert not (set(env.agents) & gone)
        left_early += bool(gone and env.agents)
    assert left_early  # the check above met an agent that was done while another drove on


def test_episode_is_100_policy_steps_of_3_sumo_steps_and_ends_in_truncation(make):
    env = make("light", "hss")
    env.reset(seed=3)
    steps, t0 = 0, env.sim.time
    while env.agents:
        _, _, terms, truncs, infos = env.step(dict.fromkeys(env.agents, IDLE))
        steps += 1
    assert steps == 100 and not any(terms.values()) and all(truncs.values())
    assert env.sim.time - t0 == pytest.approx(300 * env.dt)
    assert env.state().shape == env.state_space.shape


@pytest.mark.parametrize("barrier", ["paper", "braking"])
@pytest.mark.parametrize("scenario", ["light", "moderate"])
@pytest.mark.parametrize("policy", ["random", "aggressive"])
def test_shield_keeps_every_episode_collision_free(make, scenario, policy, barrier, record_property):
    env = make(scenario, "hss", (f"shield.barrier={barrier}",))
    # 10 episodes per case prove the behaviour; the claim at scale is the slow tier's (500) and the audit's
    result = run_audit(env, policy, episodes=10, seed=100)
    assert result.collisions == 0, result
    record_property("min_time_headway", result.min_time_headway)
    record_property(
        "infeasible_qps", result.infeasible_qps
    )  # rare with braking: an abort next to a neighbour
    if barrier == "braking":
        assert result.min_time_headway >= TAU - 0.01, result
    else:  # not forward invariant under the acceleration limits (docs/shield.md §3.3): measured, not asserted
        assert result.min_time_headway > 0.0, result


@pytest.mark.slow
@pytest.mark.parametrize("barrier", ["paper", "braking"])
@pytest.mark.parametrize("scenario", ["light", "moderate"])
def test_shield_many_episodes(make, scenario, barrier):
    env = make(scenario, "hss", (f"shield.barrier={barrier}",))
    for policy in ("random", "aggressive"):
        result = run_audit(env, policy, episodes=500, seed=10_000)
        assert result.collisions == 0, result
        if barrier == "braking":
            assert result.min_time_headway >= TAU - 0.01, result


def test_without_the_shield_the_aggressive_policy_crashes(make):
    env = make("moderate", "none")
    result = run_audit(env, "aggressive", episodes=10, seed=0)
    assert result.episodes_with_collision >= 5
    assert result.min_time_headway < 0.0  # bodies overlapped


def _run(env, spawns, actions_at, steps=40):
    env.reset(seed=0, options={"spawns": spawns})
    trace = []
    for k in range(steps):
        if not env.agents:
            break
        _, _, _, _, infos = env.step({a: actions_at(k, a) for a in env.agents})
        snap = env.sim.snapshot()
        trace.append({n: (snap.y[i], snap.lane[i]) for i, n in enumerate(snap.names)} | {"infos": infos})
    return trace


def test_ramp_car_merges_when_the_gap_is_safe(make):
    env = make("light", "hss")
    trace = _run(env, [Spawn(True, 330.0, 20.0), Spawn(False, 250.0, 20.0)], lambda k, a: LANE_LEFT)
    y, lane = trace[-1]["cav_0"]
    assert lane == MAIN and y == pytest.approx(-2.0, abs=0.05)
    assert env.episode_metrics()["crashes"] == 0 and env.episode_metrics()["merges"] == 1


def test_ramp_car_is_held_back_while_a_car_is_alongside(make):
    env = make("light", "hss")
    # a main-road car right beside it at the same speed: the lateral rule refuses every request
    trace = _run(env, [Spawn(True, 340.0, 20.0), Spawn(False, 341.0, 20.0)], lambda k, a: LANE_LEFT, steps=4)
    assert all(step["cav_0"][1] == ACCEL for step in trace)
    assert sum(step["infos"]["cav_0"]["lane_change_refused"] for step in trace) >= 4
    # without the shield the same request drives into the neighbour
    env_none = make("light", "none")
    env.close()
    _run(env_none, [Spawn(True, 340.0, 20.0), Spawn(False, 341.0, 20.0)], lambda k, a: LANE_LEFT, steps=20)
    assert env_none.episode_metrics()["crashes_side"] == 1


def test_unsafe_lane_change_is_aborted_midway_and_the_car_returns(make):
    env = make("light", "hss")
    # the merging car brakes once its lane change has started while the target-lane rear car speeds up: the
    # lateral rule's target-rear check fails midway
    trace = _run(
        env,
        [Spawn(True, 340.0, 20.0), Spawn(False, 316.0, 20.0)],
        lambda k, a: (LANE_LEFT if k == 0 else IDLE if k == 1 else SLOWER) if a == "cav_0" else FASTER,
        steps=25,
    )
    aborted_at = next(k for k, step in enumerate(trace) if step["infos"]["cav_0"]["lane_change_aborted"])
    # while it returns it still occupies the main lane: the rear car keeps braking for it
    assert trace[aborted_at + 1]["infos"]["cav_1"]["intervened"] > 0
    # lateral positions from SUMO's sublane model, whose dynamics move between versions: bounds, not values
    # (1.15 and 1.28 alike: the abort at -5.11 m, the peak at -4.91 m, back on -6.00 m)
    peak = max(step["cav_0"][0] for step in trace)
    assert peak > road.ACCEL_LANE_Y + 0.5  # it really had moved towards the main lane
    assert peak > trace[aborted_at]["cav_0"][0] + 0.1  # lateral momentum: further in after the abort (0.2 m)
    assert peak < road.ACCEL_LANE_Y + road.LANE_WIDTH / 2  # and never crossed the lane border (half a lane)
    y, lane = trace[-1]["cav_0"]
    assert aborted_at >= 1 and lane == ACCEL and y == pytest.approx(road.ACCEL_LANE_Y, abs=0.05)  # its centre
    assert env.episode_metrics()["crashes"] == 0


def _trajectory_hash(env, seed):
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    digest = hashlib.sha256()
    while env.agents:
        obs, rewards, *_ = env.step({a: int(rng.integers(5)) for a in env.agents})
        for agent in sorted(obs):
            digest.update(obs[agent].tobytes())
            digest.update(np.float64(rewards[agent]).tobytes())
    return digest.hexdigest()


def test_same_seed_same_policy_same_trajectory(make):
    env = make("moderate", "hss")
    first = _trajectory_hash(env, 5)
    _trajectory_hash(env, 6)
    assert _trajectory_hash(env, 5) == first
    assert _trajectory_hash(env, 6) != first


@pytest.mark.parametrize("shield", ["hss", "none"])
def test_an_evaluation_episode_is_the_recorded_episode_without_its_trajectory(make, shield):
    """``run_episode(record=False)`` (evaluations) plays the same SUMO episode as a recorded one: same metrics."""
    from marl_hss_sumo.marl.mappo import MAPPO, MAPPOConfig
    from marl_hss_sumo.marl.rollout import EnvSpec, NumpyActor, run_episode

    env = make("moderate", shield)
    spec = EnvSpec.from_env(env)
    policy = NumpyActor(MAPPO(spec, MAPPOConfig(), seed=3).actor_params())
    for seed in (2, 7):
        for deterministic in (True, False):
            kwargs = {"deterministic": deterministic, "episode_rng_seed": (0, 1, seed), "spec": spec}
            _, recorded = run_episode(env, policy, seed, **kwargs)
            traj, unrecorded = run_episode(env, policy, seed, record=False, **kwargs)
            assert traj is None and unrecorded == recorded


def test_rewards_and_metrics_are_reported(make):
    env = make("light", "hss")
    env.reset(seed=1)
    _, rewards, _, _, infos = env.step(dict.fromkeys(env.agents, IDLE))
    info = next(iter(infos.values()))
    assert {"speed", "time_headway", "intervened", "reward_collision", "reward_high_speed"} <= set(info)
    assert all(np.isfinite(r) for r in rewards.values())
    metrics = env.episode_metrics()
    assert {"avg_speed", "crashed", "min_time_headway", "shield_interventions", "merge_rate"} <= set(metrics)


def test_second_libsumo_simulation_in_one_process_is_a_clear_error(make):
    make("light", "hss").reset(seed=0)
    with pytest.raises(Exception, match="one simulation per process"):
        make("light", "hss", backend="libsumo").reset(seed=0)


def test_a_solver_fallback_in_the_env_is_counted_not_silent(make, monkeypatch):
    env = make("light", "hss", ["shield.solver=cvxpy"])
    monkeypatch.setattr(
        "marl_hss_sumo.shield.cvxpy_qp.LongitudinalProgram.solve_compiled", lambda *args, **kwargs: None
    )  # Clarabel "fails" every step
    env.reset(seed=0)
    while env.agents:
        env.step({a: IDLE for a in env.agents})
    assert env.episode_metrics()["solver_fallbacks"] == env.episode_metrics()["policy_steps"] * 3


def test_a_crash_terminates_every_agent_and_its_penalty_reaches_the_neighbours(make):
    """The paper's semantics: a crash that ends the episode terminates all agents (no bootstrap), and the crashed
    cars' -w_c enters their neighbours' regional reward in the step they crash."""
    env = make("light", "none")
    # main road: A (30 m/s) runs into B (10 m/s) 10 m ahead; C follows A far enough behind not to crash
    env.reset(
        seed=0,
        options={"spawns": [Spawn(False, 40.0, 25.0), Spawn(False, 100.0, 30.0), Spawn(False, 115.0, 10.0)]},
    )
    c, a, b = env.agents
    for _ in range(10):
        actions = {c: IDLE, a: FASTER, b: SLOWER}
        _, rewards, terminations, truncations, infos = env.step(
            {k: v for k, v in actions.items() if k in env.agents}
        )
        if any(info["crash"] for info in infos.values()):
            break
    assert infos[a]["crash"] and infos[b]["crash"] and infos[c]["crash"] is None
    assert all(terminations.values()) and not any(truncations.values()) and env.agents == []
    assert infos[a]["local_reward"] < -190  # -w_c = -200 plus its other terms
    # C's regional reward: the mean over C and its leader A (the crashed car, at its last position)
    assert rewards[c] == pytest.approx((infos[c]["local_reward"] + infos[a]["local_reward"]) / 2)
    assert rewards[c] < -90


def test_after_an_abort_the_car_may_ask_again_at_once_and_the_rule_decides(make):
    """The reference re-targets at the next policy step: LANE_LEFT while returning from an abort is a request
    (not ignored until the car has settled), checked by the lateral rule like any other: here the target-rear
    car is still too close, so the rule turns it down again, midway (an abort, the car keeps returning)."""
    env = make("light", "hss")
    env.reset(seed=0, options={"spawns": [Spawn(True, 340.0, 20.0), Spawn(False, 316.0, 20.0)]})
    aborts = []
    for k in range(25):
        if not env.agents:
            break
        # LANE_LEFT, then hold and brake until the rule aborts; after the first abort, ask again every step
        action = LANE_LEFT if aborts or k == 0 else IDLE if k == 1 else SLOWER
        _, _, _, _, infos = env.step(
            {"cav_0": action, "cav_1": FASTER} if "cav_1" in env.agents else {"cav_0": action}
        )
        if "cav_0" in infos and infos["cav_0"]["lane_change_aborted"]:
            aborts.append(k)
            if len(aborts) == 2:
                returning_y = float(env.sim.snapshot().y[env.sim.names.index("cav_0")])
        if len(aborts) == 1 and k == aborts[0]:  # returning; a re-request keeps both lanes in its occupancy
            assert env.merge_possible("cav_0")  # it may ask while still returning
            motion.apply_actions(
                env._cars,
                env._lane_changes,
                np.array([env._slot["cav_0"]]),
                np.array([LANE_LEFT]),
                env._target_speeds,
            )
            change = env._lane_changes[0]
            assert {change["origin"], change["goal"]} == {-6.0, -2.0} and change["target"] == -2.0
            topo = np.empty(2, topology.TOPOLOGY)
            topology.neighbours(
                env.road_constants, env._cars, env._lane_changes, np.array([0, 1]), True, topo
            )
            assert topo["leader"][1] == 0  # the main-lane car behind still has it as its leader
    # Asked at once, turned down midway by the rule: the second abort comes within 2 policy steps of the first
    # (1 on SUMO 1.15 and 1.28; one step of slack for SUMO's lateral dynamics, which move between versions),
    # while the car is still between the lane centres. Had the request waited until the car was back on its lane
    # centre, it would have come 4 or more policy steps later (-4.99 m back to -6.00 m takes 4 in this episode).
    assert len(aborts) >= 2 and 1 <= aborts[1] - aborts[0] <= 2, aborts
    assert road.ACCEL_LANE_Y + 0.05 < returning_y < road.MAIN_LANE_Y, returning_y
    assert env.episode_metrics()["crashes"] == 0


@pytest.mark.sumo
def test_the_episode_view_is_read_only_and_agrees_with_the_step_infos(make):
    env = make("light", "hss")
    env.reset(seed=3)
    view = env.view()
    assert view.policy_steps == 0 and view.time == 0.0 and view.active == tuple(env.agents)
    for _ in range(5):
        _, _, _, _, infos = env.step(dict.fromkeys(env.agents, FASTER))
    view = env.view()
    assert view.policy_steps == 5 and view.time == pytest.approx(5 * 3 * env.dt)
    for agent, info in infos.items():
        slot = view.slot(agent)
        assert view.cars["speed"][slot] == info["speed"]
        assert view.counts["intervened"][slot] == info["intervened"]
    assert view.totals["intervened"] >= int(view.counts["intervened"].sum())  # the last step is a part of it
    with pytest.raises(ValueError, match="read-only"):
        view.cars["speed"][0] = 0.0
    env.step(dict.fromkeys(env.agents, FASTER))  # the env itself still writes its records
    assert env.view().policy_steps == 6


@pytest.mark.sumo
def test_command_listeners_see_every_speed_the_shield_commands_within_its_limits(make):
    env = make("light", "hss", ("shield.barrier=braking",))
    seen = []
    env.add_command_listener(
        lambda names, commanded, now: seen.append((list(names), commanded.copy(), now.copy()))
    )
    env.reset(seed=1)
    for _ in range(4):
        env.step(dict.fromkeys(env.agents, FASTER))
    assert len(seen) == 4 * env.scenario.simulation.policy_period
    a_min, a_max = env.scenario.shield.a_min, env.scenario.shield.a_max
    for names, commanded, current in seen:
        assert len(names) == len(commanded) == len(current) > 0
        accel = (commanded - current) / env.dt
        assert (accel >= a_min - 1e-6).all() and (accel <= a_max + 1e-6).all()
