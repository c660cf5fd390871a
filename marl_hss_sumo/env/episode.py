"""One episode's bookkeeping: its agents and totals (:class:`Episode`), the agents' infos of a step, the totals
that each step adds, and the summary metrics."""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from marl_hss_sumo.env.motion import COUNT_ROWS
from marl_hss_sumo.env.reward import TERMS
from marl_hss_sumo.env.state import COUNTS


@dataclass
class Episode:
    """One group's episode so far: its agents and its totals."""

    no_counts: np.ndarray
    mixed: bool = (
        False  # the scenario may have background cars (HDVs): the metrics count them and crash causes
    )
    agents: list[str] = field(default_factory=list)
    crash_counter: Counter[str] = field(default_factory=Counter)
    crash_causes: Counter[str] = field(default_factory=Counter)  # "cav", "hdv" or "hdvs": Crash.cause
    hdvs: int = 0  # background cars at the start
    totals: dict[str, int] = field(default_factory=lambda: dict.fromkeys(COUNTS.names[:-1], 0))
    policy_steps: int = 0
    vehicle_steps: int = 0
    solver_fallbacks: int = 0
    n_cars: int = 0  # the most cars alive at once: cars only leave during an episode
    speed_sum: float = 0.0
    min_th: float = math.inf
    # (counts, crashed) of the last step, for the views
    last_step: tuple[np.ndarray, list[str]] = field(init=False)

    def __post_init__(self) -> None:
        self.last_step = (self.no_counts, [])

    def accumulate(self, speeds: np.ndarray, counts: np.ndarray) -> None:
        """The totals after a policy step: ``speeds`` of the cars that acted, ``counts`` their
        :func:`~marl_hss_sumo.env.motion.count_rows` (the only cars with counts)."""
        # np.mean's own sum and division, without its overhead: the same float
        self.speed_sum += float(np.add.reduce(speeds) / len(speeds))
        self.min_th = min(self.min_th, float(np.minimum.reduce(counts[COUNT_ROWS.index("min_th")])))
        for name, total in zip(COUNT_ROWS, np.add.reduce(counts, axis=1).tolist(), strict=True):
            if name in self.totals:
                self.totals[name] += int(total)

    def metrics(self, cars: np.ndarray) -> dict[str, float]:
        """Summary of the episode so far (the paper's evaluation metrics plus the shield's telemetry); ``cars``:
        its slots' records."""
        n, totals, crash_counter = max(1, self.n_cars), self.totals, self.crash_counter
        ramp = int(cars["from_ramp"].sum())
        merged = int((cars["from_ramp"] & cars["merged"]).sum())
        crashes = sum(crash_counter.values())
        return {
            "cavs": float(self.n_cars),
            "avg_speed": self.speed_sum / max(1, self.policy_steps),
            "crashed": float(crashes > 0),
            "crashes": float(crashes),
            "crashes_rear_end": float(crash_counter["rear-end"]),
            "crashes_side": float(crash_counter["side"]),
            "crashes_lane_end": float(crash_counter["lane-end"]),
            "min_time_headway": self.min_th,
            "shield_interventions": float(totals["intervened"]),
            "intervention_rate": totals["intervened"] / max(1, self.vehicle_steps),
            "infeasible_qps": float(totals["infeasible"]),
            "lane_change_aborts": float(totals["aborted"]),
            "lane_change_refusals": float(totals["refused"]),
            "lane_change_commits_despite_check": float(totals["committed_despite_check"]),
            "solver_fallbacks": float(self.solver_fallbacks),
            "merges": float(merged),
            "merge_rate": merged / ramp if ramp else 1.0,
            "policy_steps": float(self.policy_steps),
            "vehicle_steps_per_car": self.vehicle_steps / n,
        } | (self._mixed_metrics() if self.mixed else {})

    def _mixed_metrics(self) -> dict[str, float]:
        """Mixed traffic only (a pure-CAV episode's metrics, and the CSV columns they become, stay 0.3.0's): the
        HDVs at the start, and the crashes by who caused them (``Crash.cause``: a CAV outside its own constraints,
        e.g. it ran into the car ahead or cut in, or a lane end; or a human driver that hit a CAV within its own,
        e.g. from behind or by moving sideways into it; or two human drivers among themselves)."""
        return {
            "hdvs": float(self.hdvs),
            "crashes_cav_caused": float(self.crash_causes["cav"]),
            "crashes_hdv_caused": float(self.crash_causes["hdv"]),
            "crashes_among_hdvs": float(self.crash_causes["hdvs"]),
        }


def blank_info(speed: float) -> dict[str, Any]:
    """The info of an agent at reset (and, with agents="all", of one that did not act in a step): the step's
    keys, nothing counted, no headway measured (inf)."""
    return {
        "speed": speed, "time_headway": math.inf, "intervened": 0, "infeasible": 0, "lane_change_aborted": 0,
        "lane_change_refused": 0, "lane_change_committed_despite_check": 0, "crash": None, "local_reward": 0.0,
        **{f"reward_{term}": 0.0 for term in TERMS},
    }  # fmt: skip


def infos(
    acting: list[str], speeds: np.ndarray, counts: np.ndarray, crash_kinds: list[str | None], crashed: list[str],
    terms: dict[str, np.ndarray], local: np.ndarray,
) -> dict[str, dict[str, Any]]:  # fmt: skip
    """The infos of the agents that acted in a step: per agent (in ``acting`` order) its speed, the shield's
    counters (``counts``: :func:`~marl_hss_sumo.env.motion.count_rows`), its crash's kind if it crashed, its local
    reward and the reward's terms."""
    speed = speeds.tolist()
    row = dict(zip(COUNT_ROWS, counts.tolist(), strict=True))
    term_lists = {f"reward_{key}": values.tolist() for key, values in terms.items()}
    out = {}
    for i, agent in enumerate(acting):
        info = {
            "speed": speed[i],
            "time_headway": row["min_th"][i],
            "intervened": int(row["intervened"][i]),
            "infeasible": int(row["infeasible"][i]),
            "lane_change_aborted": int(row["aborted"][i]),
            "lane_change_refused": int(row["refused"][i]),
            "lane_change_committed_despite_check": int(row["committed_despite_check"][i]),
            "crash": crash_kinds[i] if agent in crashed else None,
            "local_reward": float(local[i]),
        }
        out[agent] = info | {key: values[i] for key, values in term_lists.items()}
    return out
