"""The on-ramp env in Stable-Baselines3 through SuperSuit: one PPO policy shared by every CAV.

    pip install -e ".[sumo,sb3]"
    python examples/sb3_supersuit_ppo.py [--timesteps 4096]

SuperSuit turns the parallel env into a vector env with one entry per agent (``pettingzoo_env_to_vec_env_v1``),
which needs the same agents from reset to the end: ``merge_v0.parallel_env`` presents all 8 possible agents
(``agents="all"``). A car absent from the episode, or gone from it, is a zero observation with reward 0 whose
action the env ignores (its info: ``active`` False), so the shared policy learns from the cars that drive.
``concat_vec_envs_v1`` copies the env with cloudpickle; each copy runs its own SUMO (the first on libsumo,
the others on traci in this process, or one per worker with ``num_cpus``).
"""

from __future__ import annotations

import argparse

import numpy as np
import supersuit as ss
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.utils import set_random_seed

from marl_hss_sumo.env import merge_v0


def make_vec_env(scenario: str = "moderate", copies: int = 1, seed: int = 0):
    env = merge_v0.parallel_env(scenario, seed=seed)
    vec = ss.pettingzoo_env_to_vec_env_v1(env)  # one vector entry per agent: parameter sharing
    return ss.concat_vec_envs_v1(vec, copies, num_cpus=0, base_class="stable_baselines3")


def main(timesteps: int = 4096, scenario: str = "moderate", seed: int = 0) -> dict[str, float]:
    """PPO for ``timesteps`` agent-steps; returns how far it got and what changed."""
    env = make_vec_env(scenario, seed=seed)
    try:
        # PPO(seed=...) would call env.seed(), which SuperSuit's vector env lacks: seed torch and numpy here, the
        # env's episodes by its own seed (parallel_env(seed=...))
        set_random_seed(seed)
        model = PPO("MlpPolicy", env, n_steps=256, batch_size=256, n_epochs=2, device="cpu", verbose=0)
        before = torch.nn.utils.parameters_to_vector(model.policy.parameters()).detach().clone()
        model.learn(total_timesteps=timesteps)
        after = torch.nn.utils.parameters_to_vector(model.policy.parameters()).detach()
        logged = model.logger.name_to_value
        obs = env.reset()
        actions, _ = model.predict(obs, deterministic=True)
    finally:
        env.close()
    return {
        "timesteps": float(model.num_timesteps),
        "agents_per_env": float(env.num_envs),
        "parameter_change": float((after - before).norm()),
        "value_loss": float(logged.get("train/value_loss", np.nan)),
        "actions_in_range": float(((actions >= 0) & (actions < 5)).all()),
    }


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=4096)
    parser.add_argument("--scenario", default="moderate")
    args = parser.parse_args()
    print(main(args.timesteps, args.scenario))
