"""Several episodes side by side in one SUMO (``MergeEnv(copies=K)``): each is the episode played alone, to the
bit, whatever K and whatever episodes run beside it; and the rollout, the workers and the trainer built on it."""

from __future__ import annotations

import functools

import numpy as np
import pandas as pd
import pytest
import torch

from marl_hss_sumo.env.merge_env import NO_ACTION, MergeEnv, env_from_config
from marl_hss_sumo.marl.rollout import EnvSpec, NumpyActor, _BatchOfOne, run_batch
from marl_hss_sumo.marl.schedule import TrainConfig
from marl_hss_sumo.marl.trainer import train
from marl_hss_sumo.marl.workers import EpisodeTask, RolloutWorkers, chunks
from marl_hss_sumo.scenario import load_scenario
from marl_hss_sumo.sumo import network as road


def _policy(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Random, with many lane-change requests from the acceleration lane: the shield's paths all run."""
    actions = rng.integers(0, 5, size=obs.shape[0])
    actions[(obs[:, 2] < -0.05) & (rng.random(obs.shape[0]) < 0.5)] = 0
    return actions


def _alone(env: MergeEnv, seed: int):
    rng, (obs, _) = np.random.default_rng(seed), env.reset(seed=seed)
    steps = []
    while env.agents:
        agents = list(env.agents)
        actions = _policy(np.array([obs[a] for a in agents]), rng)
        obs, rewards, term, trunc, _ = env.step(dict(zip(agents, actions.tolist(), strict=True)))
        steps.append((agents, [obs[a].tobytes() for a in agents], [rewards[a] for a in agents],
                      [term[a] for a in agents], [trunc[a] for a in agents], env.state().tobytes()))  # fmt: skip
    return steps, env.episode_metrics()


def _side_by_side(env: MergeEnv, seeds: list[int]):
    rngs, obs = [np.random.default_rng(s) for s in seeds], env.reset_batch(seeds)
    steps: list[list] = [[] for _ in seeds]
    acting = env.acting()
    while acting.any():
        actions = np.full(acting.shape, NO_ACTION)
        for b in np.flatnonzero(acting.any(axis=1)).tolist():
            actions[b, acting[b]] = _policy(obs[b, acting[b]], rngs[b])
        out = env.step_batch(actions)
        obs, states = out.observations, env.state_batch()
        for b in np.flatnonzero(acting.any(axis=1)).tolist():
            ids = np.flatnonzero(acting[b])
            steps[b].append(([env.possible_agents[i] for i in ids], [obs[b, i].tobytes() for i in ids],
                             out.rewards[b, ids].tolist(), out.terminated[b, ids].tolist(),
                             out.truncated[b, ids].tolist(), states[b].tobytes()))  # fmt: skip
        acting = env.acting()
    return [(s, env.episode_metrics(b)) for b, s in enumerate(steps)]


@pytest.mark.sumo
@pytest.mark.parametrize(
    ("shield", "overrides", "copies"),
    [
        ("hss", (), 6),
        ("none", (), 6),  # every episode ends in a crash, at a different step
        ("none", ("simulation.end_on_crash=false",), 4),  # crashed cars leave, the episode goes on
        ("hss", ("shield.solver=cvxpy",), 3),
    ],
)
def test_an_episode_beside_others_is_the_episode_alone(shield, overrides, copies):
    scenario = load_scenario("moderate", list(overrides))
    seeds = [300 + k for k in range(copies)]
    lone = MergeEnv(scenario, shield=shield)
    try:
        alone = [_alone(lone, s) for s in seeds]
    finally:
        lone.close()
    env = MergeEnv(scenario, shield=shield, copies=copies)
    try:
        assert _side_by_side(env, seeds) == alone
        # fewer episodes than copies, other neighbours, in another order: still the same episodes
        assert _side_by_side(env, seeds[::-1][:-1]) == alone[::-1][:-1]
        # the PettingZoo API on the same env plays one episode, on the first copy
        assert _alone(env, seeds[1]) == alone[1]
    finally:
        env.close()
    if shield == "none" and not overrides:
        assert len({len(steps) for steps, _ in alone}) > 1, "crashes should end episodes at different steps"


@pytest.mark.sumo
def test_run_batch_records_the_trajectories_the_pettingzoo_api_plays_alone():
    """Side by side through the batch API, and one at a time through reset/step as any ParallelEnv is played
    (``_BatchOfOne``, what ``run_episode`` uses for envs without the batch API): the same trajectories."""
    env = MergeEnv("moderate", shield="hss", copies=4)
    try:
        spec = EnvSpec.from_env(env)
        rng = np.random.default_rng(0)
        sizes = [spec.obs_dim, 64, 64, spec.n_actions]
        params = []
        for n_in, n_out in zip(sizes, sizes[1:], strict=False):
            params += [rng.normal(0, 0.3, (n_out, n_in)).astype(np.float32), np.zeros(n_out, np.float32)]
        policy, seeds, rng_seeds = NumpyActor(params), [11, 12, 13, 14], [(7, 0, k) for k in range(4)]
        batch = run_batch(env, policy, seeds, episode_rng_seeds=rng_seeds, spec=spec)
        pettingzoo = _BatchOfOne(env, spec, options=None)
        for (traj, metrics), seed, rng_seed in zip(batch, seeds, rng_seeds, strict=True):
            ((alone, alone_metrics),) = run_batch(
                pettingzoo, policy, [seed], episode_rng_seeds=[rng_seed], spec=spec
            )
            assert metrics == alone_metrics
            for key in ("obs", "state", "actions", "logp", "rewards", "alive", "terminated", "truncated"):
                assert np.array_equal(getattr(traj, key), getattr(alone, key)), key
        greedy = run_batch(env, policy, seeds[:3], deterministic=True, record=False, spec=spec)
        for (traj, metrics), seed in zip(greedy, seeds, strict=False):
            assert traj is None
            assert (
                metrics
                == run_batch(pettingzoo, policy, [seed], deterministic=True, record=False, spec=spec)[0][1]
            )
    finally:
        env.close()


@pytest.mark.sumo
def test_training_does_not_depend_on_copies(tmp_path):
    factory = functools.partial(env_from_config, load_scenario("light").to_dict(), "hss")
    weights, logs = [], []
    for copies in (1, 3):
        run = tmp_path / f"copies{copies}"
        cfg = TrainConfig(
            episodes=8, episodes_per_update=4, eval_every=8, eval_episodes=1, copies=copies, run_dir=str(run)
        )
        result = train(factory, None, cfg, run_config={"scenario": "light", "shield": "hss"})
        assert result.status == "completed"

        logs.append(pd.read_csv(run / "metrics" / "episodes.csv").drop(columns=["time_s"], errors="ignore"))
        weights.append(torch.load(run / "checkpoints" / "last.pt", weights_only=False)["agent"]["actor"])
    assert logs[0].equals(logs[1])
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])


@pytest.mark.sumo
def test_copies_of_the_road_are_one_network_with_every_id_renamed():
    built = road.build_network(copies=3)
    from marl_hss_sumo.sumo.locate import import_sumolib

    net = import_sumolib().net.readNet(str(built.net_file), withInternal=True)
    edges = {e.getID() for e in net.getEdges(withInternal=False)}
    base = {road.MAIN_IN, road.MERGE, road.MAIN_OUT, road.RAMP_IN, road.RAMP_MERGE}
    assert edges == {road.copy_id(e, c) for e in base for c in range(3)}
    accel_shape = net.getLane(road.ACCEL_LANE).getShape()
    for c in (1, 2):  # on the same coordinates as the first copy
        assert net.getLane(road.copy_id(road.ACCEL_LANE, c)).getShape() == accel_shape
    assert road.copy_of_id(":c2_merge_start_0_0") == (2, ":merge_start_0_0")
    assert road.copy_of_id(road.copy_id("ramp_merge_0", 5)) == (5, "ramp_merge_0")
    assert road.build_network(copies=1).net_file == road.build_network().net_file


@pytest.mark.sumo
def test_bad_batches_are_clear_errors():
    env = MergeEnv("light", copies=2)
    try:
        with pytest.raises(ValueError, match="1 to 2 seeds"):
            env.reset_batch([1, 2, 3])
        env.reset_batch([1, 2])
        with pytest.raises(ValueError, match="shape"):
            env.step_batch(np.zeros((3, len(env.possible_agents)), int))
        with pytest.raises(ValueError, match=r"action 9 of cav_0 in episode 1"):
            env.step_batch(np.array([[1] * len(env.possible_agents), [9] * len(env.possible_agents)]))
        env.reset_batch([1, 2])
        with pytest.raises(RuntimeError, match="use step_batch"):
            env.step({})
        with pytest.raises(IndexError, match="episode 2 is not in the batch of 2"):
            env.episode_metrics(2)
    finally:
        env.close()
    env = MergeEnv("light", copies=2)
    try:
        with pytest.raises(RuntimeError, match="call reset"):
            env.step_batch(np.zeros((1, len(env.possible_agents)), int))
    finally:
        env.close()
    with pytest.raises(ValueError, match="copies must be an integer"):
        MergeEnv("light", copies=0)
    with pytest.raises(ValueError, match="copies must be an integer"):
        MergeEnv("light", copies=True)
    with pytest.raises(ValueError, match="a view shows one episode"):
        MergeEnv("light", copies=2, render_mode="rgb_array")


@pytest.mark.sumo
def test_every_copy_orders_its_cars_ids_as_the_first_copy():
    """SUMO reports a step's collisions ordered by vehicle id, and which pair of a chain collision is recorded
    depends on that order: every episode's SUMO ids (name.episode) must sort as the first's (cav_1 before cav_10)."""
    env = MergeEnv(load_scenario("moderate", ["traffic.cav_count_draws=[[12, 12]]"]), copies=3)
    try:
        names = env._group_names
        assert len(names[0]) == 12
        first = sorted(range(12), key=lambda i: f"{names[0][i]}.7")
        assert first[:3] == [0, 1, 10]
        for group in names[1:]:
            assert sorted(range(12), key=lambda i: f"{group[i]}.7") == first
    finally:
        env.close()


def _task(i: int, **kwargs) -> EpisodeTask:
    return EpisodeTask(env_seed=i, rng_seed=(0, 0, i), **kwargs)


def test_chunks_share_the_tasks_evenly_and_play_tasks_with_options_alone():
    tasks = [_task(i) for i in range(20)]
    assert [len(c) for c in chunks(tasks, 2, 10)] == [10, 10]
    assert [len(c) for c in chunks(tasks, 2, 8)] == [5, 5, 5, 5]  # not 8, 8, 4: one worker would wait
    assert [len(c) for c in chunks(tasks, 1, 16)] == [10, 10]
    assert chunks(tasks, 2, 1) == [[i] for i in range(20)]  # copies=1: one episode at a time, as before
    assert sum(chunks(tasks, 3, 4), []) == list(range(20))
    mixed = [_task(0, options={"fcd_file": "a.xml"}), *[_task(i) for i in range(1, 5)],
             *[_task(i, deterministic=True) for i in range(5, 9)]]  # fmt: skip
    assert chunks(mixed, 1, 8) == [[0], [1, 2, 3, 4], [5, 6, 7, 8]]


def test_copies_need_an_env_factory_that_takes_them():
    from marl_hss_sumo.marl.toy_env import CueMatchEnv

    with pytest.raises(TypeError, match="copies=2 needs an env factory that takes copies="):
        RolloutWorkers(CueMatchEnv, 1, copies=2)


def test_the_actor_computes_each_row_alone():
    rng = np.random.default_rng(1)
    dims = [30, 128, 128, 5]
    params = []
    for n_in, n_out in zip(dims, dims[1:], strict=False):
        params += [rng.normal(0, 1 / np.sqrt(n_in), (n_out, n_in)).astype(np.float32),
                   rng.normal(0, 0.1, n_out).astype(np.float32)]  # fmt: skip
    actor, obs = NumpyActor(params), rng.normal(size=(83, 30)).astype(np.float32)
    together = actor.log_probs(obs)
    for size in (1, 3, 8, 17):
        pieces = [actor.log_probs(obs[i : i + size]) for i in range(0, len(obs), size)]
        assert np.array_equal(np.concatenate(pieces), together)
    counts = [8, 5, 0, 7]
    rows = obs[: sum(counts)]
    for deterministic in (False, True):
        actions, logp = actor.act_rows(
            rows, counts, [np.random.default_rng(k) for k in range(4)], deterministic
        )
        starts = np.cumsum([0, *counts])
        for k, n in enumerate(counts):
            alone = actor.act(rows[starts[k] : starts[k] + n], np.random.default_rng(k), deterministic)
            assert np.array_equal(actions[starts[k] : starts[k] + n], alone[0])
            assert np.array_equal(logp[starts[k] : starts[k] + n], alone[1])
    # the same distribution as the log-probabilities say: sampled frequencies against exp(logp)
    draws = np.concatenate(
        [actor.act(np.repeat(obs[:1], 500, axis=0), np.random.default_rng(s), False)[0] for s in range(8)]
    )
    expected = np.exp(together[0].astype(np.float64))
    assert np.abs(np.bincount(draws, minlength=5) / len(draws) - expected).max() < 0.03


@pytest.mark.sumo
def test_an_fcd_episode_on_a_several_copy_env_is_the_lone_episode_on_the_road_of_the_xml(tmp_path):
    """FCD written by an env with copies replays on the one-copy network: the first copy keeps the XML's ids."""

    def timesteps(env: MergeEnv, path) -> list[str]:
        obs, _ = env.reset(seed=21, options={"fcd_file": str(path)})
        while env.agents:
            env.step(dict.fromkeys(env.agents, 3))  # FASTER
        env.reset_batch([22, 23][: env.copies])  # SUMO reloads without FCD: the file is complete
        text = path.read_text()
        return text[text.index("<timestep") : text.rindex("</timestep>")].splitlines()

    written = []
    for copies in (1, 3):  # one libsumo simulation per process: one after the other
        env = MergeEnv("light", copies=copies)
        try:
            written.append(timesteps(env, tmp_path / f"copies{copies}.xml"))
        finally:
            env.close()
    assert written[0] == written[1] and len(written[0]) > 100
