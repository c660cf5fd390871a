"""The batch API: what an env offers to have several episodes played side by side by ``marl.rollout.run_batch``
(``MergeEnv`` has it), and the one type both sides share. Floor 1, numpy only, so that ``env/`` and ``marl/`` can
each import it without importing each other (docs/architecture.md §2).

An env with the batch API has ``reset_batch(seeds) -> observations (B, pool, obs_dim)``, ``step_batch(actions
(B, pool)) -> BatchStep``, ``acting() -> bool (B, pool)``, ``state_batch() -> (B, state_dim)`` and
``episode_metrics(b)``; rows are in ``possible_agents`` order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BatchStep:
    """The result of ``step_batch``: (episodes, pool) arrays indexed like ``possible_agents``; rows of agents that
    did not act are zero (``acted`` False)."""

    observations: np.ndarray  # float32 (B, pool, obs_dim)
    rewards: np.ndarray  # (B, pool)
    acted: np.ndarray  # bool (B, pool): the agents of the step
    terminated: np.ndarray  # bool (B, pool)
    truncated: np.ndarray  # bool (B, pool)


def has_batch_api(env: object) -> bool:
    """Whether ``env``'s own class offers the batch API. Looked up on the class, not the object: a PettingZoo
    wrapper forwards unknown attributes to the env inside, and playing that env's batch API would bypass the
    wrapper's own ``reset`` and ``step``."""
    return callable(getattr(type(env), "step_batch", None))
