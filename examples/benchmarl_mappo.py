"""The on-ramp env as a BenchMARL task, trained with BenchMARL's MAPPO (its own learner, not ours).

    pip install -e ".[sumo,benchmarl]"
    python examples/benchmarl_mappo.py [--frames 400]

BenchMARL runs its tasks through TorchRL: :class:`MergeTask` wraps ``merge_v0.parallel_env`` (all 8 possible
agents in every episode, ``agents="all"``; the absent and departed cars masked to IDLE with reward 0) in
``PettingZooWrapper``, with the global state for MAPPO's centralised critic. A frame is one policy step of the
whole env (8 agent-steps). The defaults are a smoke run; BenchMARL's MAPPO against this repository's at equal
environment steps: docs/results.md, "BenchMARL's MAPPO against ours" (scripts/compare_benchmarl.py).
"""

from __future__ import annotations

import argparse
import copy
import tempfile
from collections.abc import Callable
from typing import Any

from benchmarl.algorithms import MappoConfig
from benchmarl.environments.pettingzoo.common import PettingZooClass
from benchmarl.experiment import Experiment, ExperimentConfig
from benchmarl.models.mlp import MlpConfig
from torchrl.envs import EnvBase
from torchrl.envs.libs.pettingzoo import PettingZooWrapper

from marl_hss_sumo.env import merge_v0


class MergeTask(PettingZooClass):
    """BenchMARL's task for the on-ramp: ``config`` holds ``scenario``, ``shield`` and ``max_cycles``."""

    def get_env_fun(
        self, num_envs: int, continuous_actions: bool, seed: int | None, device
    ) -> Callable[[], EnvBase]:
        config = copy.deepcopy(self.config)

        def make() -> EnvBase:
            env = merge_v0.parallel_env(
                config["scenario"], config["shield"], max_cycles=config["max_cycles"], seed=seed
            )
            # every agent is in every step until the end, so TorchRL needs no agent mask here
            wrapped = PettingZooWrapper(
                env, categorical_actions=True, return_state=True, device=device, seed=seed
            )
            # the wrapper reset the env to read its specs: close that SUMO until the next reset, so that the env
            # BenchMARL collects with, built after its test env, gets this process's libsumo (not traci)
            env.close()
            return wrapped

        return make

    def supports_continuous_actions(self) -> bool:
        return False

    def supports_discrete_actions(self) -> bool:
        return True

    def has_state(self) -> bool:
        return True

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        return self.config["max_cycles"]

    @staticmethod
    def env_name() -> str:
        return "marl_hss_sumo"


def make_experiment(frames: int = 400, frames_per_batch: int | None = 200, scenario: str = "moderate",
                    seed: int = 0, folder: str | None = None, minibatch_iters: int | None = 2,
                    minibatch_size: int | None = 100) -> Experiment:  # fmt: skip
    """BenchMARL's MAPPO on the task. ``frames_per_batch``, ``minibatch_iters`` and ``minibatch_size``: None keeps
    BenchMARL's own default (6000, 45 and 400); the small defaults here are a smoke run's."""
    task = MergeTask(name="MERGE", config={"scenario": scenario, "shield": "hss", "max_cycles": 100})
    config = ExperimentConfig.get_from_yaml()
    config.max_n_frames = frames
    if frames_per_batch is not None:
        config.on_policy_collected_frames_per_batch = frames_per_batch
    if minibatch_iters is not None:
        config.on_policy_n_minibatch_iters = minibatch_iters
    if minibatch_size is not None:
        config.on_policy_minibatch_size = min(minibatch_size, config.on_policy_collected_frames_per_batch)
    config.on_policy_n_envs_per_worker = 1  # one SUMO (more would run on traci in this process)
    config.evaluation = False
    config.render = False
    config.loggers = ["csv"]
    config.create_json = True
    config.checkpoint_at_end = False
    config.save_folder = folder
    return Experiment(task=task, algorithm_config=MappoConfig.get_from_yaml(), model_config=MlpConfig.get_from_yaml(),
                      seed=seed, config=config)  # fmt: skip


def main(frames: int = 400, frames_per_batch: int = 200, scenario: str = "moderate") -> dict[str, Any]:
    """Train BenchMARL's MAPPO for ``frames`` env steps; returns how far it got and what it logged."""
    with tempfile.TemporaryDirectory() as folder:
        experiment = make_experiment(frames, frames_per_batch, scenario, folder=folder)
        experiment.run()
        return {
            "frames": float(experiment.total_frames),
            "iterations": float(experiment.n_iters_performed),
            "groups": dict(experiment.group_map),
            "mean_return": float(experiment.mean_return),
        }


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=400)
    parser.add_argument("--scenario", default="moderate")
    args = parser.parse_args()
    print(main(args.frames, scenario=args.scenario))
