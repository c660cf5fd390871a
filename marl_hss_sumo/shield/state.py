"""What goes into the shield (one snapshot of every vehicle's neighbours) and what comes out (safe commands and
per-vehicle telemetry). Plain numpy arrays, one entry per vehicle, so one call covers a whole simulation step."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np

FloatArray = np.ndarray
BoolArray = np.ndarray

IntArray = np.ndarray

_GAP_SPEED_PAIRS = (("lead_gap", "lead_v"), ("tl_gap", "tl_v"), ("tr_gap", "tr_v"))


@dataclass(slots=True)
class Obstacles:
    """Obstacles ahead of some vehicles, one row each: ``vehicle[r]`` (an index into the state's vehicles) has
    something ``gap[r]`` ahead (bumper to bumper) moving at ``v[r]`` (0: a wall). A vehicle may have any number."""

    vehicle: IntArray
    gap: FloatArray
    v: FloatArray

    def __post_init__(self) -> None:
        self.vehicle = np.array(self.vehicle, dtype=np.int64, ndmin=1)
        self.gap, self.v = np.array(self.gap, dtype=float, ndmin=1), np.array(self.v, dtype=float, ndmin=1)
        if not self.vehicle.shape == self.gap.shape == self.v.shape or self.vehicle.ndim != 1:
            raise ValueError("Obstacles: vehicle, gap and v must be 1-D arrays of one length")
        if np.any(self.vehicle < 0) or np.any(np.isnan(self.gap)) or np.any(self.gap == -np.inf):
            raise ValueError("Obstacles: vehicle must be >= 0 and gap a number or +inf")
        if not np.all(np.isfinite(self.v)) or np.any(self.v < 0.0):
            raise ValueError("Obstacles: v must be finite and >= 0")


@dataclass(slots=True)
class NeighbourState:
    """The neighbours of N vehicles at one step, as found by the environment's topology.

    Only ``v`` is required; every other field defaults to "nothing there" (no leader, no target-lane vehicles,
    straight heading, no lane change). Gaps are bumper-to-bumper, measured along the road:

    - ``lead_gap``: rear of the leader in the ego's lane minus front of the ego. A lane end (wall) is a
      leader with ``lead_v = 0``.
    - ``tl_gap``: the same for the leader in the target lane.
    - ``tr_gap``: rear of the ego minus front of the rear vehicle in the target lane.

    ``np.inf`` means "no such vehicle"; its speed is then ignored (and set to 0). A negative gap is allowed
    (overlap: the barrier is violated and the shield says so).
    """

    v: FloatArray
    """Ego speed [m/s], >= 0."""
    cos_heading: FloatArray | None = None
    """cos(psi + beta), heading relative to the road; in (0, 1]. Default 1 (straight)."""
    lead_gap: FloatArray | None = None
    lead_v: FloatArray | None = None
    tl_gap: FloatArray | None = None
    tl_v: FloatArray | None = None
    tr_gap: FloatArray | None = None
    tr_v: FloatArray | None = None
    lane_change: BoolArray | None = None
    """The ego requests, or is executing, a lane change this step. False: the lateral rule is skipped."""
    lc_in_progress: BoolArray | None = None
    """Optional: the lane change has already started (only used to label a refusal as an abort)."""
    ahead: Obstacles | None = None
    """Optional: more obstacles ahead than ``lead_gap`` (a lane's dead end, the leaders of both lanes while a car
    moves between them): one barrier row each, and each car's speed is certified against all of its rows."""
    lead_brake: FloatArray | None = None
    """Optional: the leader's own worst-case deceleration [m/s², > 0], e.g. a human driver's emergencyDecel; the
    shield assumes the harsher of it and |a_min|. Default 0: |a_min|. (``ahead`` rows: |a_min|.)"""
    tl_brake: FloatArray | None = None
    """Optional: the same for the target-lane leader."""
    tr_tau: FloatArray | None = None
    """Optional: the target-rear vehicle's reaction time [s] where it is a human driver, who does not cooperate:
    the lane change must be safe for it keeping its speed for ``tr_tau`` and then braking at ``tr_brake``. nan
    (default): a CAV, the barrier's own rule."""
    tr_brake: FloatArray | None = None
    """Optional: the human target-rear vehicle's braking [m/s², > 0] (its decel); used where ``tr_tau`` is set."""

    def __post_init__(self) -> None:
        v = np.array(self.v, dtype=float, ndmin=1)
        if v.ndim != 1:
            raise ValueError(f"NeighbourState.v must be 1-D (one entry per vehicle), got shape {v.shape}")
        n = v.shape[0]
        if not np.all(np.isfinite(v)) or np.any(v < 0.0):
            raise ValueError("NeighbourState.v must be finite and >= 0")
        self.v = v
        self.cos_heading = _vector("cos_heading", self.cos_heading, n, 1.0)
        if np.any(~(self.cos_heading > 0.0)) or np.any(self.cos_heading > 1.0 + 1e-12):
            raise ValueError("NeighbourState.cos_heading must be in (0, 1]")
        np.minimum(self.cos_heading, 1.0, out=self.cos_heading)
        for gap_name, speed_name in _GAP_SPEED_PAIRS:
            gap = _vector(gap_name, getattr(self, gap_name), n, np.inf)
            if np.any(np.isnan(gap)) or np.any(gap == -np.inf):
                raise ValueError(f"NeighbourState.{gap_name} must be a number or +inf (no vehicle)")
            speed = _vector(speed_name, getattr(self, speed_name), n, 0.0)
            absent = np.isinf(gap)
            speed[absent] = 0.0  # an absent vehicle's speed is meaningless; keep the arithmetic NaN-free
            if not np.all(np.isfinite(speed)) or np.any(speed < 0.0):
                raise ValueError(
                    f"NeighbourState.{speed_name} must be finite and >= 0 where {gap_name} is finite"
                )
            setattr(self, gap_name, gap)
            setattr(self, speed_name, speed)
        for name, default in (("lead_brake", 0.0), ("tl_brake", 0.0), ("tr_tau", np.nan), ("tr_brake", 0.0)):
            value = _vector(name, getattr(self, name), n, default)
            if name != "tr_tau" and not (np.all(np.isfinite(value)) and np.all(value >= 0.0)):
                raise ValueError(f"NeighbourState.{name} must be finite and >= 0 [m/s^2]")
            setattr(self, name, value)
        human = ~np.isnan(self.tr_tau)
        if np.any(self.tr_tau[human] < 0.0) or np.any(~np.isfinite(self.tr_tau[human])):
            raise ValueError("NeighbourState.tr_tau must be a reaction time >= 0 [s], or nan (a CAV)")
        if np.any(human & ~(self.tr_brake > 0.0)):
            raise ValueError(
                "NeighbourState.tr_brake must be > 0 [m/s^2] where tr_tau is set (a human driver)"
            )
        self.lane_change = _flags("lane_change", self.lane_change, n)
        self.lc_in_progress = _flags("lc_in_progress", self.lc_in_progress, n)
        if self.ahead is not None and np.any(self.ahead.vehicle >= n):
            raise ValueError(
                f"NeighbourState.ahead.vehicle must index the {n} vehicles, got {self.ahead.vehicle}"
            )

    def rows(self) -> tuple[IntArray, FloatArray, FloatArray, FloatArray]:
        """(owner, gap, speed, worst-case braking) of every obstacle row: each vehicle's leader first, then
        ``ahead``."""
        owner = np.arange(len(self))
        if self.ahead is None:
            return owner, self.lead_gap, self.lead_v, self.lead_brake
        more = self.ahead
        return (np.concatenate([owner, more.vehicle]), np.concatenate([self.lead_gap, more.gap]),
                np.concatenate([self.lead_v, more.v]),
                np.concatenate([self.lead_brake, np.zeros(more.vehicle.shape[0])]))  # fmt: skip

    def __len__(self) -> int:
        return self.v.shape[0]

    @classmethod
    def empty(cls, n: int) -> NeighbourState:
        """N stopped vehicles, alone on a straight road: a template to fill in place."""
        return cls(v=np.zeros(int(n)))

    @classmethod
    def single(cls, **values: float | bool) -> NeighbourState:
        """One vehicle from scalars, e.g. ``NeighbourState.single(v=25.0, lead_gap=30.0, lead_v=24.0)``."""
        return cls(**{name: np.array([value]) for name, value in values.items()})


def _per_vehicle(name: str, value: Any, n: int, default: float | bool, dtype: type) -> np.ndarray:
    """``value`` as an (n,) array of ``dtype``: None gives ``default`` everywhere, one value is broadcast."""
    if value is None:
        return np.full(n, default, dtype=dtype)
    array = np.array(value, dtype=dtype, ndmin=1)
    if array.shape == (1,) and n != 1:
        array = np.full(n, array[0])
    if array.shape != (n,):
        raise ValueError(f"NeighbourState.{name} must have shape ({n},) like v, got {array.shape}")
    return array


def _vector(name: str, value: Any, n: int, default: float) -> FloatArray:
    return _per_vehicle(name, value, n, default, float)


def _flags(name: str, value: Any, n: int) -> BoolArray:
    return _per_vehicle(name, value, n, False, bool)


@dataclass(slots=True)
class ShieldResult:
    """Safe commands and telemetry, one entry per vehicle (the order of the input)."""

    v_safe: FloatArray
    """Certified speed for the next step [m/s]."""
    a_safe: FloatArray
    """(v_safe - v)/dt [m/s²], within [a_min, a_max]."""
    v_requested: FloatArray
    """The low-level request v_ll as given."""
    v_barrier: FloatArray
    """Largest next-step speed the longitudinal barrier allows (+inf: no leader; below v_min: infeasible)."""
    intervened: BoolArray
    """The barrier moved the command: |v_safe - clip(v_ll, v_min, v_max)| > tolerance."""
    limited: BoolArray
    """The request was outside the control limits [v_min, v_max] and was clipped to them."""
    infeasible: BoolArray
    """Even braking at a_min cannot satisfy the barrier: the output is braking at a_min (flagged, never silent)."""
    slack: FloatArray
    """Barrier shortfall (1 - eta)·h(t) - h(t+1) at v_safe [m], >= 0; > 0 only when infeasible."""
    h_lead: FloatArray
    """Leader barrier now [m] (+inf: no leader)."""
    h_lead_next: FloatArray
    """Leader barrier at the next step after v_safe, under the leader's worst case, as the invariance condition
    evaluates it [m]."""
    lc_allowed: BoolArray
    """The lane change may start / continue (True where no lane change is requested)."""
    lc_refused: BoolArray
    """A requested lane change that has not started is refused."""
    lc_aborted: BoolArray
    """A lane change in progress must return to the origin lane."""
    h_tl: FloatArray
    """Target-lead barrier now [m] (+inf: none or no lane change requested)."""
    h_tl_next: FloatArray
    h_tr: FloatArray
    """Target-rear barrier now [m] (+inf: none or no lane change requested)."""
    h_tr_next: FloatArray
    solver_fallback: bool = False
    """cvxpy/Clarabel did not return a solution and the exact closed form answered instead."""

    def __len__(self) -> int:
        return self.v_safe.shape[0]

    def summary(self) -> dict[str, float | int | bool]:
        """Counts for logging one step: interventions, infeasible steps, lane changes refused/aborted, ..."""
        finite_h = self.h_lead[np.isfinite(self.h_lead)]
        return {
            "vehicles": len(self),
            "interventions": int(np.count_nonzero(self.intervened)),
            "infeasible": int(np.count_nonzero(self.infeasible)),
            "limited": int(np.count_nonzero(self.limited)),
            "lc_refused": int(np.count_nonzero(self.lc_refused)),
            "lc_aborted": int(np.count_nonzero(self.lc_aborted)),
            "max_slack": float(self.slack.max(initial=0.0)),
            "min_h_lead": float(finite_h.min()) if finite_h.size else float("inf"),
            "solver_fallback": self.solver_fallback,
        }

    def as_dict(self) -> dict[str, Any]:
        """All per-vehicle arrays by name (e.g. to build a DataFrame or log to CSV)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}
