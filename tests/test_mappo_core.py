"""MAPPO without SUMO: masked GAE by hand, masks that exclude absent agents, rollouts, seeding."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from marl_hss_sumo.marl.buffer import EpisodeBatch, Trajectory
from marl_hss_sumo.marl.mappo import MAPPO, MAPPOConfig, compute_gae
from marl_hss_sumo.marl.rollout import EnvSpec, NumpyActor, run_episode
from marl_hss_sumo.marl.toy_env import CueMatchEnv

MARL_DIR = Path(__file__).resolve().parents[1] / "marl_hss_sumo" / "marl"


def _gae_example():
    """One episode, T = 3, two agents. Agent 0 acts at 0, 1, 2 and is truncated at 2 (bootstrap V = 2.0 from its
    final observation); agent 1 acts at 0, 1 and crashes at 1 (next value 0; the 99 of its final row is ignored)."""
    rewards = np.array([[[1.0, 1.0], [2.0, -10.0], [3.0, 0.0]]])
    values = np.array([[[0.5, 0.2], [1.0, 0.4], [1.5, 99.0], [2.0, 77.0]]])
    alive = np.array([[[True, True], [True, True], [True, False]]])
    terminated = np.array([[[False, False], [False, True], [False, False]]])
    truncated = np.array([[[False, False], [False, False], [True, False]]])
    return rewards, values, alive, terminated, truncated


def test_gae_hand_computed():
    rewards, values, alive, terminated, truncated = _gae_example()
    adv, ret = compute_gae(rewards, values, alive, terminated, truncated, gamma=0.9, lam=0.5)
    # Agent 0: δ2 = 3 + 0.9·2.0 − 1.5 = 3.3; δ1 = 2 + 0.9·1.5 − 1.0 = 2.35; δ0 = 1 + 0.9·1.0 − 0.5 = 1.4
    #          A2 = 3.3; A1 = 2.35 + 0.45·3.3 = 3.835; A0 = 1.4 + 0.45·3.835 = 3.12575
    # Agent 1: δ1 = −10 + 0 − 0.4 = −10.4 (terminated: no bootstrap); δ0 = 1 + 0.9·0.4 − 0.2 = 1.16
    #          A1 = −10.4; A0 = 1.16 + 0.45·(−10.4) = −3.52; A2 = 0 (absent)
    np.testing.assert_allclose(adv[0, :, 0], [3.12575, 3.835, 3.3], rtol=1e-6)
    np.testing.assert_allclose(adv[0, :, 1], [-3.52, -10.4, 0.0], rtol=1e-6)
    np.testing.assert_allclose(ret[0, :, 0], [3.62575, 4.835, 4.8], rtol=1e-6)
    np.testing.assert_allclose(ret[0, :, 1], [-3.32, -10.0, 0.0], rtol=1e-6)


def test_gae_lambda_one_is_monte_carlo_with_bootstrap():
    rewards, values, alive, terminated, truncated = _gae_example()
    _, ret = compute_gae(rewards, values, alive, terminated, truncated, gamma=1.0, lam=1.0)
    np.testing.assert_allclose(ret[0, :, 0], [1 + 2 + 3 + 2.0, 2 + 3 + 2.0, 3 + 2.0])  # truncated: + V(s_T)
    np.testing.assert_allclose(ret[0, :2, 1], [1 - 10.0, -10.0])  # terminated: nothing after the crash


def _toy_trajectories(n: int, seed0: int = 0) -> tuple[EnvSpec, list[Trajectory]]:
    env = CueMatchEnv()
    spec = EnvSpec.from_env(env)
    agent = MAPPO(spec, MAPPOConfig(), seed=0)
    policy = NumpyActor(agent.actor_params())
    return spec, [run_episode(env, policy, seed0 + k, episode_rng_seed=(0, k))[0] for k in range(n)]


def _scramble_absent(tr: Trajectory, rng: np.random.Generator) -> Trajectory:
    """Garbage everywhere an agent is absent: rows where it did not act (and that are not its final observation)."""
    tr = Trajectory(**{k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in tr.__dict__.items()})
    absent = ~tr.alive
    final_obs_row = np.zeros_like(tr.alive, shape=(tr.length + 1, tr.alive.shape[1]))
    final_obs_row[1:] = tr.alive  # rows t + 1 after an acting step hold the next / final observation
    absent_obs = ~(np.vstack([tr.alive, np.zeros((1, tr.alive.shape[1]), bool)]) | final_obs_row)
    tr.obs[absent_obs] = rng.normal(0, 1e3, (absent_obs.sum(), tr.obs.shape[2]))
    tr.actions[absent] = rng.integers(0, 4, absent.sum())
    tr.logp[absent] = rng.normal(0, 5, absent.sum())
    tr.rewards[absent] = rng.normal(0, 1e3, absent.sum())
    tr.terminated[absent] = rng.random(absent.sum()) < 0.5
    tr.truncated[absent] = rng.random(absent.sum()) < 0.5
    return tr


def test_masks_exclude_absent_agents():
    spec, trajs = _toy_trajectories(6)
    assert any((~tr.alive).any() for tr in trajs), "the toy episodes must contain absent agents"
    rng = np.random.default_rng(1)
    scrambled = [_scramble_absent(tr, rng) for tr in trajs]

    a, b = MAPPO(spec, MAPPOConfig(), seed=3), MAPPO(spec, MAPPOConfig(), seed=3)
    da, db = a.prepare(trajs), b.prepare(scrambled)
    for key in da:
        torch.testing.assert_close(da[key], db[key], rtol=1e-6, atol=1e-6, msg=key)

    # Gradients of the losses, and whole updates, are unchanged too.
    for agent, data in ((a, da), (b, db)):
        out = agent.losses(data, data["advantages"])
        (out["actor_loss"] + out["critic_loss"]).backward()
    for pa, pb in zip(
        list(a.actor.parameters()) + list(a.critic.parameters()),
        list(b.actor.parameters()) + list(b.critic.parameters()),
        strict=True,
    ):
        torch.testing.assert_close(pa.grad, pb.grad, rtol=1e-5, atol=1e-6)
    a2, b2 = MAPPO(spec, MAPPOConfig(), seed=3), MAPPO(spec, MAPPOConfig(), seed=3)
    sa, sb = a2.update(trajs), b2.update(scrambled)
    assert sa["samples"] == sb["samples"] == sum(tr.alive.sum() for tr in trajs)
    for pa, pb in zip(a2.actor.parameters(), b2.actor.parameters(), strict=True):
        torch.testing.assert_close(pa, pb, rtol=1e-5, atol=1e-6)


def test_truncation_bootstrap_uses_final_observation():
    """The batch's bootstrap row for a truncated agent is the observation the last step returned."""
    env = CueMatchEnv(horizon=6)
    spec = EnvSpec.from_env(env)
    policy = NumpyActor(MAPPO(spec, MAPPOConfig(), seed=0).actor_params())
    for seed in range(20):
        tr, _ = run_episode(env, policy, seed, deterministic=True, spec=spec)
        t_idx, a_idx = np.nonzero(tr.truncated)
        for t, i in zip(t_idx, a_idx, strict=True):
            assert tr.alive[t, i]
            assert tr.obs[t + 1, i, env.n_cues] == pytest.approx(
                (t + 1) / env.horizon
            )  # the final obs, not zeros
    batch = EpisodeBatch.stack([tr])
    assert batch.critic_inputs().shape == (1, tr.length + 1, 3, spec.state_dim + spec.obs_dim)


def test_run_episode_metrics_and_shapes():
    env = CueMatchEnv()
    spec = EnvSpec.from_env(env)
    policy = NumpyActor(MAPPO(spec, MAPPOConfig(), seed=0).actor_params())
    tr, m = run_episode(env, policy, 5, episode_rng_seed=(0, 5))
    assert tr.obs.shape == (tr.length + 1, 3, spec.obs_dim) and tr.state.shape == (
        tr.length + 1,
        spec.state_dim,
    )
    assert m["length"] == tr.length and {"reward", "n_agents", "crashed", "match_rate"} <= set(m)
    expected = sum(tr.rewards[t][tr.alive[t]].mean() for t in range(tr.length))
    assert m["reward"] == pytest.approx(expected, rel=1e-5)
    # every agent's life ends with exactly one flag
    assert ((tr.terminated | tr.truncated) & tr.alive).sum() == m["n_agents"]


@pytest.mark.parametrize("deterministic", [True, False])
def test_an_unrecorded_episode_plays_the_same_episode(deterministic):
    """Evaluations skip the trajectory (``record=False``): the same actions, so the same metrics, to the bit."""
    env = CueMatchEnv()
    spec = EnvSpec.from_env(env)
    policy = NumpyActor(MAPPO(spec, MAPPOConfig(), seed=0).actor_params())
    for seed in range(6):
        kwargs = {"deterministic": deterministic, "episode_rng_seed": (0, 1, seed), "spec": spec}
        recorded, m_recorded = run_episode(env, policy, seed, **kwargs)
        unrecorded, m_unrecorded = run_episode(env, policy, seed, record=False, **kwargs)
        assert recorded is not None and unrecorded is None
        assert m_unrecorded == m_recorded


class _SilentLeaverEnv(CueMatchEnv):
    """Drops agent_0 from ``agents`` after its first step without a termination or truncation flag."""

    def step(self, actions):
        obs, rewards, terms, truncs, infos = super().step(actions)
        if "agent_0" in self.agents:
            self.agents.remove("agent_0")
        return obs, rewards, terms, truncs, infos


def test_an_agent_gone_without_a_flag_is_terminal():
    env = _SilentLeaverEnv()
    spec = EnvSpec.from_env(env)
    policy = NumpyActor(MAPPO(spec, MAPPOConfig(), seed=0).actor_params())
    seed = next(s for s in range(100) if "agent_0" in env.reset(seed=s)[0])
    tr, _ = run_episode(env, policy, seed, spec=spec)
    assert tr.alive[0, 0] and not tr.alive[1:, 0].any()  # acted once, then gone
    assert tr.terminated[0, 0] and not tr.truncated[0, 0]  # no bootstrap from an unknown future
    assert ((tr.terminated | tr.truncated) & tr.alive).sum() == tr.alive[0].sum()  # one flag per life


class _EmptyRoadEnv(CueMatchEnv):
    """An episode nobody plays: no agents at reset."""

    def reset(self, seed=None, options=None):
        super().reset(seed=seed, options=options)
        self.agents = []
        return {}, {}


def test_an_episode_without_agents_has_a_trajectory_without_steps():
    env = _EmptyRoadEnv()
    spec = EnvSpec.from_env(env)
    policy = NumpyActor(MAPPO(spec, MAPPOConfig(), seed=0).actor_params())
    tr, metrics = run_episode(env, policy, 3, spec=spec)
    assert tr.length == 0 and tr.obs.shape == (1, 3, spec.obs_dim) and tr.state.shape == (1, spec.state_dim)
    assert tr.actions.shape == (0, 3) and tr.actions.dtype == np.int64 and tr.alive.dtype == bool
    assert metrics["length"] == 0 and metrics["n_agents"] == 0 and metrics["reward"] == 0


def test_a_wrapped_env_is_played_through_the_wrappers_own_step():
    """A PettingZoo wrapper forwards unknown attributes, ``step_batch`` too: the wrapper's ``step`` must still run."""
    from pettingzoo.utils.wrappers import BaseParallelWrapper

    from marl_hss_sumo.batch_api import has_batch_api

    class Batched(CueMatchEnv):
        def step_batch(self, actions):
            raise AssertionError("the wrapper's step was bypassed")

    class Bonus(BaseParallelWrapper):
        def step(self, actions):
            obs, rewards, terms, truncs, infos = super().step(actions)
            return obs, {a: r + 1.0 for a, r in rewards.items()}, terms, truncs, infos

    plain, wrapped = CueMatchEnv(), Bonus(Batched())
    assert has_batch_api(Batched()) and not has_batch_api(wrapped)
    spec = EnvSpec.from_env(plain)
    policy = NumpyActor(MAPPO(spec, MAPPOConfig(), seed=0).actor_params())
    tr, m = run_episode(wrapped, policy, 4, spec=spec)
    tr_plain, m_plain = run_episode(plain, policy, 4, spec=spec)
    assert np.array_equal(tr.rewards[tr.alive], tr_plain.rewards[tr_plain.alive] + 1.0)
    assert m["reward"] == pytest.approx(m_plain["reward"] + m["length"])


def test_run_episode_refuses_a_seed_of_none():
    env = CueMatchEnv()
    spec = EnvSpec.from_env(env)
    with pytest.raises(ValueError, match="seed"):
        run_episode(env, NumpyActor(MAPPO(spec, MAPPOConfig(), seed=0).actor_params()), None, spec=spec)


def test_episode_depends_only_on_weights_and_seeds():
    env1, env2 = CueMatchEnv(), CueMatchEnv()
    spec = EnvSpec.from_env(env1)
    policy = NumpyActor(MAPPO(spec, MAPPOConfig(), seed=0).actor_params())
    run_episode(env2, policy, 123, episode_rng_seed=(9, 9))  # history of env2 must not matter
    a, ma = run_episode(env1, policy, 7, episode_rng_seed=(0, 7))
    b, mb = run_episode(env2, policy, 7, episode_rng_seed=(0, 7))
    assert ma == mb
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.obs, b.obs)
    c, _ = run_episode(env1, policy, 7, episode_rng_seed=(0, 8))
    assert not np.array_equal(a.actions, c.actions) or a.length != c.length


def test_numpy_actor_matches_torch():
    spec = EnvSpec.from_env(CueMatchEnv())
    agent = MAPPO(spec, MAPPOConfig(), seed=0)
    x = np.random.default_rng(0).random((7, spec.obs_dim), dtype=np.float32)
    with torch.no_grad():
        ref = torch.log_softmax(agent.actor(torch.from_numpy(x)), -1).numpy()
    np.testing.assert_allclose(NumpyActor(agent.actor_params()).log_probs(x), ref, atol=1e-5)


def test_config_validation():
    with pytest.raises(ValueError, match="gamma"):
        MAPPOConfig(gamma=1.5)
    with pytest.raises(ValueError, match="unknown MAPPOConfig key"):
        MAPPOConfig.from_dict({"gama": 0.9})
    cfg = MAPPOConfig.from_dict({**MAPPOConfig().to_dict(), "actor_hidden": [64, 64]})
    assert cfg.actor_hidden == (64, 64)


@pytest.mark.filterwarnings("ignore:No agents present")  # pool agents not in this episode are never flagged
def test_toy_env_passes_pettingzoo_api_test():
    from pettingzoo.test import parallel_api_test

    parallel_api_test(CueMatchEnv(), num_cycles=50)


def test_marl_never_imports_sumo_or_env():
    banned = re.compile(
        r"^\s*(import|from)\s+(libsumo|traci|sumolib|marl_hss_sumo\.(env|sumo)|\.\.(env|sumo))\b", re.M
    )
    for path in MARL_DIR.glob("*.py"):
        match = banned.search(path.read_text())
        assert match is None, f"{path.name}: {match.group(0) if match else ''}"


def test_rollout_workers_do_not_load_torch():
    code = "import sys, marl_hss_sumo.marl.workers, marl_hss_sumo.marl.toy_env; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=MARL_DIR.parents[1])


def test_the_schedule_and_the_run_directory_do_not_load_torch():
    """The settings, the sweep and the CLI's options read them without loading the learner."""
    code = (
        "import sys, marl_hss_sumo.marl.schedule, marl_hss_sumo.marl.run_dir, marl_hss_sumo.settings; "
        "assert 'torch' not in sys.modules, 'torch'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=MARL_DIR.parents[1])
