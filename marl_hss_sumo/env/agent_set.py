"""``MergeEnv(agents="all")``: every possible agent presented from reset to the episode's end (for libraries that
need one agent set). The cars that are absent or gone are *inactive*: a zero observation, reward 0, a blank info
and an action mask that allows only IDLE (which is ignored)."""

from __future__ import annotations

from typing import Any

import numpy as np

from marl_hss_sumo.env.episode import blank_info
from marl_hss_sumo.env.motion import ACTION_NAMES, IDLE

CRASH_KINDS = (None, "rear-end", "side", "lane-end")  # an info's crash is an index into these
_ALL_ACTIONS = np.ones(len(ACTION_NAMES), np.int8)  # the action masks of an active agent
_IDLE_ONLY = np.eye(len(ACTION_NAMES), dtype=np.int8)[IDLE]  # and of an inactive one


def complete(names: list[str], still: set[str], zero: np.ndarray, obs, rewards, infos):
    """``obs``, ``rewards`` (or None, at reset) and ``infos`` of the agents that acted, completed for every agent
    of ``names`` (``zero``, 0.0, a blank info); every info says whether its agent acts in the next step
    (``active``: in ``still``) and has the PettingZoo ``action_mask`` that says so. Infos hold numbers only, the
    same keys for every agent: ``crash`` is an index into CRASH_KINDS."""
    full_obs = {a: obs[a] if a in obs else zero.copy() for a in names}
    full_infos: dict[str, dict[str, Any]] = {}
    for a in names:
        info = dict(infos[a]) if a in infos else blank_info(0.0)
        info["crash"] = CRASH_KINDS.index(info["crash"])
        info["active"] = a in still
        info["action_mask"] = _ALL_ACTIONS.copy() if a in still else _IDLE_ONLY.copy()
        full_infos[a] = info
    if rewards is None:
        return full_obs, full_infos
    return full_obs, {a: rewards.get(a, 0.0) for a in names}, full_infos


def done_together(names: list[str], acting: list[str], over: bool, at_limit: bool, terminations):
    """Every agent stays until the episode is ``over``; then all are done together: a car that acted keeps its
    termination, an inactive agent is terminated, and at the time limit every agent is truncated (so that "all
    truncated" or "all terminated" says that the episode is over, as RLlib reads). Returns (terminations,
    truncations) of every agent of ``names``."""
    terminated = {a: over and (terminations[a] if a in acting else True) for a in names}
    return terminated, dict.fromkeys(names, over and at_limit)
