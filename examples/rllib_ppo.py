"""The on-ramp env in RLlib: ``ParallelPettingZooEnv``, one PPO policy shared by every CAV.

    pip install -e ".[sumo,rllib]"
    python examples/rllib_ppo.py [--iterations 1]

RLlib builds the multi-agent spaces from the agents of the first reset, so every episode must present the same
agents: ``merge_v0.parallel_env`` presents all 8 possible agents (``agents="all"``); a car absent from the
episode, or gone from it, has a zero observation and reward 0, and its action is ignored (info ``active`` False).
Each env runner builds its own env (one SUMO each, in its own process).
"""

from __future__ import annotations

import argparse
from typing import Any


def env_creator(config: dict[str, Any]):
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    from marl_hss_sumo.env import merge_v0

    return ParallelPettingZooEnv(
        merge_v0.parallel_env(config.get("scenario", "moderate"), seed=config.get("seed"))
    )


def main(iterations: int = 1, scenario: str = "moderate", batch: int = 200) -> dict[str, float]:
    """``iterations`` PPO iterations of ``batch`` env steps each (every env step is 8 agent-steps of the shared
    policy); returns what the last one reports."""
    import os

    # one machine: Ray's servers listen on the loopback address only (Ray's switch for multi-machine clusters,
    # off; docs/reliability.md, Security), set before the cluster starts
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    import ray
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.tune.registry import register_env

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
    try:
        register_env("marl_hss_sumo_merge", env_creator)
        config = (
            PPOConfig()
            .environment("marl_hss_sumo_merge", env_config={"scenario": scenario, "seed": 0})
            .multi_agent(policies={"shared"}, policy_mapping_fn=lambda agent_id, *args, **kwargs: "shared")
            .env_runners(num_env_runners=0, rollout_fragment_length="auto")  # the env in the driver: one SUMO
            .training(train_batch_size_per_learner=batch, minibatch_size=batch // 4, num_epochs=1)
            .debugging(seed=0)
        )
        algo = config.build_algo()
        try:
            for _ in range(iterations):
                result = algo.train()
        finally:
            algo.stop()
    finally:
        ray.shutdown()
    runners, learners = result["env_runners"], result["learners"]["shared"]
    return {
        "iterations": float(result["training_iteration"]),
        "env_steps": float(runners["num_env_steps_sampled_lifetime"]),
        "shared_policy_steps": float(runners["num_module_steps_sampled_lifetime"]["shared"]),
        "episodes": float(runners["num_episodes_lifetime"]),
        "episode_len_mean": float(runners["episode_len_mean"]),
        "policy_loss": float(learners["policy_loss"]),
        "vf_loss": float(learners["vf_loss"]),
        "trained_steps": float(learners["num_module_steps_trained_lifetime"]),
    }


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=1)
    parser.add_argument("--scenario", default="moderate")
    args = parser.parse_args()
    print(main(args.iterations, args.scenario))
