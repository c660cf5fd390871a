"""MAPPO learns the toy cooperative task (variable agents, early exits, crashes) within a test-sized budget."""

from __future__ import annotations

import numpy as np

from marl_hss_sumo.marl.evaluation import evaluate_checkpoint
from marl_hss_sumo.marl.mappo import MAPPOConfig
from marl_hss_sumo.marl.rollout import EnvSpec, NumpyActor, run_episode
from marl_hss_sumo.marl.schedule import TrainConfig, heldout_seeds
from marl_hss_sumo.marl.toy_env import CueMatchEnv, make_cue_match_env
from marl_hss_sumo.marl.trainer import train


def _random_policy_return(seeds: list[int]) -> float:
    env = CueMatchEnv()
    spec = EnvSpec.from_env(env)
    # all-zero weights = uniform logits = the random policy
    zeros = [
        np.zeros((128, spec.obs_dim)),
        np.zeros(128),
        np.zeros((128, 128)),
        np.zeros(128),
        np.zeros((spec.n_actions, 128)),
        np.zeros(spec.n_actions),
    ]
    policy = NumpyActor(zeros)
    return float(np.mean([run_episode(env, policy, s, episode_rng_seed=(0, s))[1]["reward"] for s in seeds]))


def test_learns_cue_matching(tmp_path):
    result = train(
        make_cue_match_env,
        MAPPOConfig(),
        TrainConfig(
            episodes=160,  # 10 updates: it reaches the optimum (match rate 1.0) by then
            episodes_per_update=16,
            eval_every=80,
            eval_episodes=10,
            workers=1,
            seed=1,
            run_dir=str(tmp_path / "run"),
        ),
    )
    assert result.status == "completed"
    seeds = heldout_seeds(30)
    df, summary = evaluate_checkpoint(
        tmp_path / "run" / "checkpoints" / "last.pt", make_cue_match_env, seeds, deterministic=True
    )
    random_return = _random_policy_return(seeds)
    # optimum ≈ 9 (one per step while agents are present); random ≈ 0
    assert summary["reward_mean"] > random_return + 5.0, (summary["reward_mean"], random_return)
    assert summary["match_rate_mean"] > 0.9
    assert summary["crash_count"] == 0
    assert len(df) == 30
