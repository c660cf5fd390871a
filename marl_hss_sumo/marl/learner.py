"""What a learner is to the trainer, and the registry that maps a learner's name to its class.

A learner is one module (``mappo.py`` is the model): a config dataclass, the networks, the update, and the policy
the rollouts play. The trainer, the settings, the sweep and the CLI only ever ask this registry; adding a learner
is one module plus one line in :data:`LEARNERS`.

The name is also the learner's section everywhere: ``--set mappo.epochs=1``, ``config.json["mappo"]``, the
checkpoint's ``mappo_config``. ``--set learner=NAME`` picks another learner; the default is :data:`DEFAULT`.

This module imports neither torch nor a learner: ``learner_names()`` is free, and a learner's module is imported
the first time its class is asked for.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np

if TYPE_CHECKING:
    from .buffer import Trajectory
    from .rollout import EnvSpec

DEFAULT = "mappo"
LEGACY = "mappo"  # the learner of every run directory and checkpoint written before there was a choice

# name -> "module:class" of the learner; the class names its config dataclass as ``config_class``
LEARNERS: dict[str, str] = {
    "mappo": "marl_hss_sumo.marl.mappo:MAPPO",
}


class RolloutPolicy(Protocol):
    """What the rollouts play: picklable and without torch (worker processes receive it as it is)."""

    def act_rows(
        self, obs: np.ndarray, counts: Sequence[int], rngs: Sequence[np.random.Generator], deterministic: bool
    ) -> tuple[np.ndarray, np.ndarray]:
        """Actions and their log-probabilities for the rows of several episodes: episode e's ``counts[e]`` rows
        follow each other in ``obs`` and sample with ``rngs[e]``. A row's result must not depend on the others."""
        ...


class LearnerConfig(Protocol):
    """A learner's hyper-parameters: a frozen dataclass that checks its ranges (ValueError
    ``"<Class>.<key> is out of range: <value>"``) and round-trips through JSON."""

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LearnerConfig: ...

    def to_dict(self) -> dict[str, Any]: ...


class Learner(Protocol):
    """A learner as the trainer uses it; ``__init__(spec, config, seed)`` builds it from the run seed alone."""

    config_class: ClassVar[type]
    spec: EnvSpec
    config: Any

    def rollout_policy(self) -> RolloutPolicy:
        """The current policy, for the rollouts (the trainer asks once per batch)."""
        ...

    def act(
        self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool
    ) -> tuple[np.ndarray, np.ndarray]:
        """Actions and their log-probabilities for a batch of observations ``[n, obs_dim]``."""
        ...

    def update(self, trajectories: list[Trajectory]) -> dict[str, float]:
        """One update on a batch of episodes played with ``rollout_policy()``; returns statistics to log."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """Everything a resume needs (weights, optimisers, generators), loadable with ``torch.load(weights_only)``."""
        ...

    def load_state_dict(self, state: Mapping[str, Any]) -> None: ...

    @classmethod
    def policy_from_state(cls, spec: EnvSpec, config: Any, state: Mapping[str, Any]) -> RolloutPolicy:
        """The rollout policy of a checkpoint's ``state_dict()``, without building the rest of the learner.
        RuntimeError when the weights do not fit ``spec`` and ``config``."""
        ...


class UnknownLearner(ValueError):
    """A learner name that is not in :data:`LEARNERS`."""

    @staticmethod
    def message(name: str) -> str:
        return f"unknown learner {name!r}; registered learners: {', '.join(LEARNERS)}"


def learner_names() -> tuple[str, ...]:
    return tuple(LEARNERS)


def learner_class(name: str) -> type[Learner]:
    """The learner registered as ``name``; :class:`UnknownLearner` naming the registered ones otherwise."""
    if name not in LEARNERS:
        raise UnknownLearner(UnknownLearner.message(name))
    module, _, cls = LEARNERS[name].partition(":")
    return getattr(importlib.import_module(module), cls)


def config_class(name: str) -> type:
    """The config dataclass of the learner ``name``."""
    return learner_class(name).config_class


def learner_of(config: Any) -> str:
    """The registered name of the learner whose config ``config`` is."""
    for name in LEARNERS:
        if type(config) is config_class(name):
            return name
    raise UnknownLearner(
        f"{type(config).__name__} is the config of no registered learner ({', '.join(LEARNERS)})"
    )
