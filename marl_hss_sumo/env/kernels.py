"""The env's compiled physics under its former single name, kept for one version: each name now lives in the module of
its concern (:mod:`.state`, :mod:`.topology`, :mod:`.motion`, :mod:`.observation`, :mod:`.reward`)."""

from __future__ import annotations

from marl_hss_sumo.env.motion import (
    COUNT_ROWS,
    count_rows,
    decide,
    prepare,
    remember,
    substep,
    substep_groups,
    unshielded,
)
from marl_hss_sumo.env.observation import observations, observations_groups
from marl_hss_sumo.env.reward import REWARD, rewards
from marl_hss_sumo.env.state import CAR, COUNTS, LANE_CHANGE, NONE, ROAD, committed
from marl_hss_sumo.env.topology import (
    LATERAL_MARGIN,
    TOPOLOGY,
    neighbours,
    regional_neighbours,
    regional_neighbours_groups,
    snapshot_neighbours,
)

__all__ = [
    "CAR", "COUNTS", "COUNT_ROWS", "LANE_CHANGE", "LATERAL_MARGIN", "NONE", "REWARD", "ROAD", "TOPOLOGY",
    "committed", "count_rows", "decide", "neighbours", "observations", "observations_groups", "prepare",
    "regional_neighbours", "regional_neighbours_groups", "remember", "rewards", "snapshot_neighbours", "substep",
    "substep_groups", "unshielded",
]  # fmt: skip
