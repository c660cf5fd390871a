"""PettingZoo's own test kit with the env's defaults, the fixed agent set for other libraries (``agents="all"``)
and clear errors for a step that cannot be played."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, parallel_seed_test
from pettingzoo.utils.conversions import parallel_to_aec

from marl_hss_sumo.env import merge_v0
from marl_hss_sumo.env.merge_env import ACTION_NAMES, CRASH_KINDS, FASTER, IDLE, LANE_LEFT, SLOWER, MergeEnv
from marl_hss_sumo.scenario import load_scenario

pytestmark = pytest.mark.sumo

FALLBACK = "runs on traci instead"


# -- PettingZoo's tests, with the defaults ------------------------------------------------------------------
@pytest.mark.parametrize("agents", ["episode", "all"])
def test_parallel_api_test_passes_with_the_defaults(make, agents):
    parallel_api_test(make(agents=agents), num_cycles=1000)


@pytest.mark.parametrize("agents", ["episode", "all"])
def test_api_test_passes_on_the_aec_env(make, agents):
    api_test(parallel_to_aec(make(agents=agents)), num_cycles=1000)


@pytest.mark.parametrize("agents", ["episode", "all"])
def test_parallel_seed_test_passes_with_the_defaults_two_envs_in_one_process(agents):
    made: list[MergeEnv] = []

    def build():
        made.append(MergeEnv(agents=agents))
        return made[-1]

    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            parallel_seed_test(build)
        # the second env, opened beside the first, runs on traci: said once, though it resets several times
        assert [w for w in caught if FALLBACK in str(w.message)] and len(made) == 2
        assert len([w for w in caught if FALLBACK in str(w.message)]) == 1
        assert [env.sim.backend_name for env in made] == ["libsumo", "traci"]
    finally:
        for env in made:
            env.close()


def test_max_cycles_test_passes_on_the_module():
    made = []

    class Module:  # merge_v0, closing the envs the test leaves open (libsumo's one simulation goes with them)
        @staticmethod
        def parallel_env(**kwargs):
            made.append(merge_v0.parallel_env(**kwargs))
            return made[-1]

        @staticmethod
        def env(**kwargs):
            made.append(merge_v0.env(**kwargs))
            return made[-1]

    try:
        max_cycles_test(Module)
    finally:
        for env in made:
            env.close()
    assert len(made) == 2 and made[0].scenario.simulation.episode_policy_steps == 4


def test_the_module_builds_its_envs_as_asked():
    env = merge_v0.parallel_env("light", "none", max_cycles=7)
    try:
        assert env.agent_set == "all" and env.shield_mode == "none"
        assert env.scenario == load_scenario("light", ["simulation.episode_policy_steps=7"])
    finally:
        env.close()
    with pytest.raises(ValueError, match="max_cycles must be an integer >= 1, got 0"):
        merge_v0.parallel_env(max_cycles=0)


def test_a_second_env_with_libsumo_named_is_still_a_clear_error(make):
    make("light").reset(seed=0)
    with pytest.raises(Exception, match="one simulation per process"):
        make("light", backend="libsumo").reset(seed=0)


def test_libsumo_and_the_traci_fallback_play_the_same_episode(make):
    first, second = make("moderate", "hss"), make("moderate", "hss")
    obs = [first.reset(seed=4)[0]]
    with pytest.warns(UserWarning, match=FALLBACK):
        obs.append(second.reset(seed=4)[0])
    assert (first.sim.backend_name, second.sim.backend_name) == ("libsumo", "traci")
    for step in range(40):
        actions = {
            a: LANE_LEFT if first.merge_possible(a) else (FASTER, SLOWER)[step % 2] for a in first.agents
        }
        a, b = first.step(actions), second.step(actions)
        assert a[0].keys() == b[0].keys()
        assert all(np.array_equal(a[0][k], b[0][k]) for k in a[0]) and a[1] == b[1]
    assert first.episode_metrics() == second.episode_metrics()


# -- a step that cannot be played ---------------------------------------------------------------------------
@pytest.mark.parametrize("agents", ["episode", "all"])
def test_a_step_after_the_episode_ends_is_an_error_and_moves_nothing(make, agents):
    env = make(load_scenario("light", ["simulation.episode_policy_steps=2"]), agents=agents)
    env.reset(seed=1)
    while env.agents:
        env.step(dict.fromkeys(env.agents, IDLE))
    now = env.sim.time
    with pytest.raises(RuntimeError, match=r"the episode is over .*call reset\(\)"):
        env.step({})
    assert env.sim.time == now
    env.reset(seed=1)  # and the env goes on
    assert env.agents


def test_an_action_for_an_agent_not_in_the_episode_is_an_error_naming_it(make):
    env = make("light")
    env.reset(seed=1)  # 4 of the 8 possible agents
    assert env.agents == ["cav_0", "cav_1", "cav_2", "cav_3"]
    now = env.sim.time
    for stranger in ("cav_7", "bob"):
        with pytest.raises(
            ValueError, match=rf"{stranger}, not in the episode; its agents are cav_0, cav_1, cav_2, cav_3"
        ):
            env.step({"cav_0": IDLE, stranger: IDLE})
    with pytest.raises(TypeError, match="actions must be a dict"):
        env.step([IDLE] * 4)
    with pytest.raises(ValueError, match="is not in Discrete"):
        env.step({"cav_0": 7})
    assert env.sim.time == now  # nothing was played
    env.step({"cav_0": IDLE})  # an agent left out keeps its targets
    assert env.sim.time > now


# -- agents="all" -------------------------------------------------------------------------------------------
def test_agents_must_be_episode_or_all():
    with pytest.raises(ValueError, match="agents must be one of episode, all, got 'some'"):
        MergeEnv("light", agents="some")


def _actions(env, step, rng):
    """The aggressive policy for the cars (they crash: audit.aggressive_policy); junk for every other agent the env presents (it must ignore it)."""
    cars = env._episodes[0].agents
    return {
        a: (LANE_LEFT if env.merge_possible(a) else FASTER)
        if a in cars
        else int(rng.integers(len(ACTION_NAMES)))
        for a in env.agents
    }


def test_all_agents_play_the_default_episode_with_the_absent_and_the_departed_masked(make):
    # moderate seed 3, unshielded with end_on_crash off: 6 of 8 cars, two of which crash at step 58 and leave
    scenario = load_scenario("moderate", ["simulation.end_on_crash=false"])
    default, fixed = make(scenario, "none"), make(scenario, "none", agents="all")
    obs_d, _ = default.reset(seed=3)
    obs_f, info_f = fixed.reset(seed=3)
    cars, absent = list(default.agents), ["cav_6", "cav_7"]
    assert cars == [f"cav_{i}" for i in range(6)] and fixed.agents == fixed.possible_agents
    assert [info_f[a]["active"] for a in fixed.possible_agents] == [True] * 6 + [False] * 2
    assert all(np.array_equal(obs_f[a], obs_d[a]) for a in cars)
    assert all(not obs_f[a].any() and obs_f[a].shape == obs_d["cav_0"].shape for a in absent)
    np.testing.assert_array_equal(info_f["cav_0"]["action_mask"], [1, 1, 1, 1, 1])
    np.testing.assert_array_equal(info_f["cav_7"]["action_mask"], np.eye(5, dtype=np.int8)[IDLE])
    rng, step, departed, crashes = np.random.default_rng(0), 0, set(), set()
    while default.agents:
        actions = _actions(fixed, step, rng)
        assert fixed.agents == fixed.possible_agents  # every agent, every step, until the end
        out_d = default.step({a: actions[a] for a in default.agents})
        out_f = fixed.step(actions)
        step += 1
        for a in out_d[
            0
        ]:  # the cars that acted: the same observation, reward and info as with the default set
            assert np.array_equal(out_f[0][a], out_d[0][a]) and out_f[1][a] == out_d[1][a]
            info = {k: v for k, v in out_f[4][a].items() if k not in ("active", "action_mask")}
            assert info == {**out_d[4][a], "crash": CRASH_KINDS.index(out_d[4][a]["crash"])}
            assert out_f[4][a]["active"] == (a in default.agents)
        for a in set(fixed.possible_agents) - set(out_d[0]):  # absent, or departed before this step
            assert not out_f[0][a].any() and out_f[1][a] == 0.0 and out_f[4][a]["active"] is False
            assert out_f[4][a]["action_mask"].tolist() == [0, 1, 0, 0, 0]
            assert out_f[4][a]["intervened"] == 0 and out_f[4][a]["speed"] == 0.0
        # one set of keys, numbers only, at reset and in every step (libraries build their specs from them)
        assert all(info.keys() == info_f["cav_0"].keys() for info in out_f[4].values())
        assert all(np.asarray(v).dtype.kind in "biuf" for info in out_f[4].values() for v in info.values())
        crashes |= {a for a, info in out_f[4].items() if info["crash"]}
        if default.agents:
            departed |= {a for a in out_d[0] if a not in default.agents}
            assert not any(out_f[2].values()) and not any(out_f[3].values())
    assert step == 100 and departed == crashes == {"cav_0", "cav_3"}
    # the end: all done together; the time limit truncates every agent, the absent and departed are terminated
    assert fixed.agents == []
    driving = {a for a, t in out_d[3].items() if t}
    assert driving == set(cars) - departed and all(out_f[3].values())
    assert {a for a, t in out_f[2].items() if t} == set(fixed.possible_agents) - driving
    assert fixed.episode_metrics() == default.episode_metrics()  # no metric counts the absent agents


def test_all_agents_with_the_batch_api_are_the_default_episodes(make):
    default, fixed = make("light"), make("light", agents="all")
    np.testing.assert_array_equal(fixed.reset_batch([5]), default.reset_batch([5]))
    np.testing.assert_array_equal(fixed.acting(), default.acting())
    actions = np.full((1, len(default.possible_agents)), FASTER)
    a, b = fixed.step_batch(actions), default.step_batch(actions)
    np.testing.assert_array_equal(a.observations, b.observations)
    np.testing.assert_array_equal(a.rewards, b.rewards)


def test_all_agents_a_crash_that_ends_the_episode_terminates_every_agent(make):
    env = make("moderate", "none", agents="all")  # unshielded, the aggressive policy: moderate seed 2 crashes
    env.reset(seed=2)
    rng, step = np.random.default_rng(1), 0
    while env.agents:
        _, _, terminated, truncated, infos = env.step(_actions(env, step, rng))
        step += 1
    assert step < 100 and any(info["crash"] for info in infos.values())
    assert all(terminated.values()) and not any(truncated.values())
    assert env.episode_metrics()["crashed"] == 1.0


def test_reset_infos_have_the_step_infos_keys(make):
    env = make("light")
    _, infos = env.reset(seed=1)
    assert list(infos) == env.agents
    _, _, _, _, step_infos = env.step(dict.fromkeys(env.agents, IDLE))
    assert all(infos[a].keys() == step_infos[a].keys() for a in env.agents)
    assert all(
        info["intervened"] == 0 and info["crash"] is None and info["speed"] > 0 for info in infos.values()
    )


def test_all_agents_a_recording_ends_with_the_episode_and_holds_only_its_cars(make, tmp_path):
    env = make(load_scenario("light", ["simulation.episode_policy_steps=3"]), agents="all")
    telemetry = tmp_path / "episode.csv"
    env.reset(seed=1, options={"telemetry_file": str(telemetry)})  # 4 cars of 6 possible agents
    steps = 0
    while env.agents:
        env.step(dict.fromkeys(env.agents, FASTER))
        steps += 1
    assert telemetry.exists()  # written when the episode ended, not at the next reset
    rows = telemetry.read_text().splitlines()[1:]
    assert {row.split(",")[1] for row in rows} == {"cav_0", "cav_1", "cav_2", "cav_3"}
    assert len(rows) == 4 * (steps + 1)
