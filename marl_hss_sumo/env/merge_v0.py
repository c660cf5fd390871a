"""The on-ramp env as a PettingZoo environment module (the convention of ``pettingzoo.butterfly.pistonball_v6``):
``parallel_env()``, ``env()`` (AEC, through ``parallel_to_aec``) and ``raw_env``, each with ``max_cycles``.

This is the face for other RL libraries, which need one agent set for every episode: its default is
``agents="all"`` (every possible agent from reset to the end, the absent and departed ones masked; see
:class:`~marl_hss_sumo.env.merge_env.MergeEnv`). :class:`MergeEnv` itself keeps the paper's varying set.

    from marl_hss_sumo.env import merge_v0
    env = merge_v0.parallel_env("moderate", max_cycles=100)
"""

from __future__ import annotations

from typing import Any

from pettingzoo import AECEnv
from pettingzoo.utils.conversions import parallel_to_aec

from marl_hss_sumo.env.merge_env import AgentSet, MergeEnv, make_env
from marl_hss_sumo.scenario import ShieldMode


def parallel_env(
    scenario: str = "moderate",
    shield: ShieldMode = "hss",
    overrides: tuple[str, ...] = (),
    *,
    max_cycles: int | None = None,
    agents: AgentSet = "all",
    **kwargs: Any,
) -> MergeEnv:
    """A :class:`MergeEnv` of the named scenario with its ``--set`` ``overrides``; ``max_cycles``: the episode's
    policy steps (``simulation.episode_policy_steps``; default the scenario's, 100). Other keyword arguments go
    to :class:`MergeEnv`."""
    if max_cycles is not None:
        if isinstance(max_cycles, bool) or not isinstance(max_cycles, int) or max_cycles < 1:
            raise ValueError(f"max_cycles must be an integer >= 1, got {max_cycles!r}")
        overrides = (*overrides, f"simulation.episode_policy_steps={max_cycles}")
    return make_env(scenario, shield, tuple(overrides), agents=agents, **kwargs)


def env(*args: Any, **kwargs: Any) -> AECEnv:
    """:func:`parallel_env` as an AEC env (PettingZoo's ``parallel_to_aec``, order enforced)."""
    return parallel_to_aec(parallel_env(*args, **kwargs))


raw_env = env

__all__ = ["env", "parallel_env", "raw_env"]
