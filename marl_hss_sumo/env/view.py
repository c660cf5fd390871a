"""The public, read-only view of the episode a :class:`~marl_hss_sumo.env.MergeEnv` plays.

The renderer, the telemetry recorder and the audit read the episode through :meth:`MergeEnv.view` and the
command listeners of :meth:`MergeEnv.add_command_listener`, never through the env's private state. The arrays of a
view are read-only windows on the env's own records: valid until the next ``reset`` or ``step`` (copy what you
keep), and free to take.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np


@dataclass(frozen=True)
class EpisodeView:
    """The first episode of the batch after the last ``reset`` or ``step``; one row per possible agent (its slot).

    ``cars`` are the kernels' per-car records (``state.CAR``: position ``x`` of the front bumper along the road,
    lateral ``y``, ``lane``, ``speed``, ``heading``, ``length``, ``alive``, the neighbours' slots ...) and
    ``lane_changes`` the lane-change state machine's (``state.LANE_CHANGE``: ``goal`` and ``target`` are nan
    when none is under way). ``counts`` are the shield's counters of the last policy step (``state.COUNTS``:
    ``intervened``, ``infeasible``, ``aborted``, ``refused``, ``committed_despite_check``, ``min_th``)."""

    agents: tuple[str, ...]
    """The possible agents; row i of every array is agent i's."""
    active: tuple[str, ...]
    """The agents still in the episode (they act in the next step)."""
    cars: np.ndarray
    lane_changes: np.ndarray
    counts: np.ndarray
    crashed: tuple[str, ...]
    """The agents that crashed in the last step."""
    crash_kinds: tuple[str | None, ...]
    """Per agent: the kind of its crash (``rear-end``, ``side``, ``lane-end``) if it crashed in this episode."""
    policy_steps: int
    time: float
    """Seconds of SUMO time since the episode began."""
    min_time_headway: float
    """The smallest time headway of any agent so far (inf before the first step)."""
    totals: Mapping[str, int]
    """The shield's counters summed over the episode so far."""
    background: tuple[str, ...] = ()
    """The background cars (human-driven, HDVs) on the road; row i of :attr:`background_cars` is background[i]'s."""
    background_cars: np.ndarray | None = None
    """Their per-car records (``state.CAR``), as :attr:`cars` (None: pure-CAV traffic)."""

    def slot(self, agent: str) -> int:
        """The row of ``agent`` in the arrays."""
        return self.agents.index(agent)

    def on_road_or_crashed(self) -> np.ndarray:
        """The rows of the cars still on the road or crashed in the last step: what a frame shows."""
        crashed = set(self.crashed)
        return np.array(
            [i for i, a in enumerate(self.agents) if self.cars["alive"][i] or a in crashed], dtype=np.int64
        )

    def changing_lane(self) -> np.ndarray:
        """bool per agent: a lane change is under way."""
        goal = self.lane_changes["goal"]
        return goal == goal  # not nan


def read_only(array: np.ndarray) -> np.ndarray:
    """A view of ``array`` that cannot be written through (the array itself stays writable)."""
    view = array.view()
    view.flags.writeable = False
    return view


def episode_view(
    agents: list[str], cars: np.ndarray, lane_changes: np.ndarray, counts: np.ndarray, crashed: list[str],
    crash_kinds: list[str | None], active: list[str], policy_steps: int, policy_period: int, dt: float, min_th: float,
    totals: Mapping[str, int], background: list[str] | None = None, background_cars: np.ndarray | None = None,
) -> EpisodeView:  # fmt: skip
    """The view of one episode's rows (``cars``, ``lane_changes``, ``counts``: its slots' records), and of its
    background cars on the road (``background``, their records ``background_cars``)."""
    return EpisodeView(
        agents=tuple(agents), active=tuple(active), cars=read_only(cars), lane_changes=read_only(lane_changes),
        counts=read_only(counts), crashed=tuple(crashed), crash_kinds=tuple(crash_kinds),
        policy_steps=policy_steps, time=policy_steps * policy_period * dt, min_time_headway=min_th,
        totals=MappingProxyType(dict(totals)), background=tuple(background or ()),
        background_cars=None if background_cars is None else read_only(background_cars),
    )  # fmt: skip


__all__ = ["EpisodeView", "episode_view", "read_only"]
