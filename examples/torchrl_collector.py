"""The on-ramp env in TorchRL: ``PettingZooWrapper(use_mask=True)``, ``check_env_specs`` and a ``Collector``.

    pip install -e ".[sumo,torchrl]"
    python examples/torchrl_collector.py [--frames 600]

``merge_v0.parallel_env`` presents all 8 possible agents in every episode (``agents="all"``): TorchRL builds its
specs from the first reset, so the agent set must not vary. The cars absent from an episode, or gone from it,
carry an ``action_mask`` that allows only IDLE (TorchRL moves it into ``("cav", "action_mask")``, and its random
and masked policies respect it) and ``("cav", "info", "active") == 0``: leave those rows out of a loss.

``done_on_any``: every agent of this env is done in the same step (a crash that ends the episode terminates all,
the time limit truncates all), so ``done_on_any=False`` and ``True`` end an episode at the same step; False (all
done) is the one that matches the paper's semantics should the agent set ever vary.
"""

from __future__ import annotations

import argparse

import torch
from torchrl.collectors import Collector
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.envs.utils import check_env_specs

from marl_hss_sumo.env import merge_v0


def make_env(scenario: str = "moderate", seed: int = 0) -> PettingZooWrapper:
    env = PettingZooWrapper(
        merge_v0.parallel_env(scenario, seed=seed),
        use_mask=True,  # the agent mask TorchRL asks of parallel envs
        done_on_any=False,
        categorical_actions=True,
        return_state=True,  # the global state of MergeEnv.state(), for a centralised critic (MAPPO)
    )
    env.set_seed(seed)
    return env


def main(frames: int = 600, frames_per_batch: int = 200, scenario: str = "moderate") -> dict[str, float]:
    """Check the specs, then collect ``frames`` env steps with a random policy that respects the action mask.
    Returns what was gathered: frames, agent-steps of active cars, episodes ended, their cars' mean reward."""
    env = make_env(scenario)
    check_env_specs(env)
    collector = Collector(env, policy=None, frames_per_batch=frames_per_batch, total_frames=frames)
    gathered, active_steps, episodes, reward = 0, 0, 0, 0.0
    try:
        for batch in collector:
            acted = batch["cav", "info", "active"].bool()  # a car that acted in this step, not a masked slot
            gathered += batch.numel()
            active_steps += int(acted.sum())
            episodes += int(batch["next", "done"].sum())
            reward += float(batch["next", "cav", "reward"].squeeze(-1)[acted].sum())
            assert not batch["next", "cav", "reward"].squeeze(-1)[~acted].any(), "a masked agent was rewarded"
            assert torch.isfinite(batch["next", "cav", "observation"]).all()
    finally:
        collector.shutdown()
        env.close()
    return {"frames": gathered, "active_agent_steps": active_steps, "episodes": episodes,
            "mean_reward": reward / max(1, active_steps)}  # fmt: skip


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=600)
    parser.add_argument("--scenario", default="moderate")
    args = parser.parse_args()
    print(main(args.frames, scenario=args.scenario))
