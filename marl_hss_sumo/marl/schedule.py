"""What a training run plays: :class:`TrainConfig` (episodes, batches, evaluations, workers) and the seeds.

Seed schedule (fixed, so that results do not depend on the number of workers):
- training episode k (0-based, over the whole run) resets the env with seed ``seed·1,000,000 + k`` and samples
  actions from ``SeedSequence([seed, 0, k])``;
- intermediate evaluation i uses env seed ``2,000,000,000 + i`` (the same 20 scenarios at every evaluation and in
  every run) and ``SeedSequence([seed, 1, i])`` when it samples;
- ``evaluate_checkpoint`` defaults to env seeds ``2,100,000,000 + i``: unique and never seen in training or in
  intermediate evaluations (training seeds stay below 2·10⁹ because seed < 2000 and episodes ≤ 10⁶);
- initial weights and the minibatch order come from ``seed`` (torch), the order's generator is checkpointed.
What the number of workers does change: nothing in the numbers; only the wall time (and which process ran which
episode, which no result depends on). What it may change across machines: the learner's floating point (torch
threads are fixed by ``TrainConfig.torch_threads``, not by the machine, to keep this out of the picture).

No torch here: the settings and the sweep read the schedule without loading the learner.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

TRAIN_SEED_STRIDE = 1_000_000
EVAL_SEED_BASE = 2_000_000_000
HELDOUT_SEED_BASE = 2_100_000_000


@dataclass(frozen=True)
class TrainConfig:
    """The training schedule. Paper values by default (20,000 episodes, 20 evaluation episodes every 200)."""

    # training episodes in the run (paper: 20,000)
    episodes: int = 20_000
    # episodes per batch: one learner update per batch, all its episodes on the same weights (20 divides 200)
    episodes_per_update: int = 20
    # evaluate after every this many training episodes (paper: 200), and at the end
    eval_every: int = 200
    # episodes per evaluation, env seeds EVAL_SEED_BASE + i (paper: 20); 0 = no evaluation
    eval_episodes: int = 20
    # greedy (argmax) evaluation, the policy one would deploy; False samples like the paper's code
    eval_deterministic: bool = True
    # run seed: initial weights, policy sampling, minibatch order, training env seeds (0 ≤ seed < 2000)
    seed: int = 0
    # rollout worker processes, one env each; 1 = in this process. Results do not depend on it
    workers: int = 1
    # episodes each worker plays side by side in one SUMO (copies of the road; the env factory must take
    # copies=, as marl_hss_sumo.env.env_from_config does). Results do not depend on it
    copies: int = 1
    # threads of the learner's update (fixed, not from the machine, for reproducibility)
    torch_threads: int = 2
    # the run directory; everything this run writes goes here
    run_dir: str = "runs/run"

    def __post_init__(self) -> None:
        checks = {
            "episodes": 1 <= self.episodes <= TRAIN_SEED_STRIDE,
            "episodes_per_update": self.episodes_per_update >= 1,
            "eval_every": self.eval_every >= 1,
            "eval_episodes": 0 <= self.eval_episodes < HELDOUT_SEED_BASE - EVAL_SEED_BASE,
            "seed": 0 <= self.seed < EVAL_SEED_BASE // TRAIN_SEED_STRIDE,
            "workers": self.workers >= 1,
            "copies": self.copies >= 1,
            "torch_threads": self.torch_threads >= 1,
        }
        for key, ok in checks.items():
            if not ok:
                raise ValueError(f"TrainConfig.{key} is out of range: {getattr(self, key)!r}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainConfig:
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown TrainConfig key(s): {', '.join(sorted(unknown))}")
        return cls(**d)


def train_env_seed(seed: int, episode: int) -> int:
    """Env seed of training episode ``episode`` (0-based) of the run with seed ``seed``."""
    return seed * TRAIN_SEED_STRIDE + episode


def eval_seeds(n: int) -> list[int]:
    """Env seeds of the intermediate evaluations (identical for every evaluation and every run)."""
    return [EVAL_SEED_BASE + i for i in range(n)]


def heldout_seeds(n: int = 100) -> list[int]:
    """Default env seeds of ``evaluate_checkpoint``: unique, disjoint from training and intermediate evaluations."""
    return [HELDOUT_SEED_BASE + i for i in range(n)]


def seed_notes(cfg: TrainConfig) -> dict[str, Any]:
    """The seed schedule of a run as its manifest records it."""
    return {
        "seed": cfg.seed,
        "torch_seed": cfg.seed,
        "train_env_seeds": f"{train_env_seed(cfg.seed, 0)} + k for training episode k",
        "train_policy_sampling": f"numpy SeedSequence([{cfg.seed}, 0, k])",
        "eval_env_seeds": eval_seeds(cfg.eval_episodes),
        "eval_policy_sampling": f"numpy SeedSequence([{cfg.seed}, 1, i]) (unused when greedy)",
    }
