"""Car-following rollouts with the shield's own model (semi-implicit Euler, as SUMO integrates).

Many independent ego-leader pairs run at once: pair i is "vehicle" i of one ``certify`` call per step. Used by
the tests (closed-loop guarantees, equilibria) and the docs; handy to try a parameter set before a SUMO run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .barriers import registry
from .shield import HybridSafetyShield
from .state import NeighbourState


@dataclass(slots=True)
class Rollout:
    """Per pair, over all steps. Time headway is gap / v_ego, counted where the ego moves."""

    gap: np.ndarray
    """Final bumper gap [m]."""
    v_ego: np.ndarray
    v_leader: np.ndarray
    min_gap: np.ndarray
    min_headway: np.ndarray
    """Smallest gap / v_ego over the steps with v_ego > 0 (+inf if it never moved) [s]."""
    min_h: np.ndarray
    """Smallest leader barrier h(t) seen by the shield [m]."""
    infeasible_steps: np.ndarray
    steps: int

    @property
    def collided(self) -> np.ndarray:
        return self.min_gap <= 0.0

    @property
    def ever_infeasible(self) -> np.ndarray:
        return self.infeasible_steps > 0


def follow(
    shield: HybridSafetyShield,
    gap: np.ndarray,
    v_ego: np.ndarray,
    v_leader: np.ndarray,
    leader_accel: np.ndarray,
    dt: float,
    *,
    ego_accel: float | None = None,
    cos_heading: float | np.ndarray = 1.0,
    v_leader_max: float = np.inf,
) -> Rollout:
    """Run pairs of (ego, leader) for ``leader_accel.shape[1]`` steps.

    ``leader_accel[i, t]``: the leader's acceleration at step t (clipped so that 0 <= v <= v_leader_max).
    The ego requests ``ego_accel`` every step (default a_max: "full acceleration") and applies ``v_safe``.
    """
    leader_accel = np.atleast_2d(np.asarray(leader_accel, dtype=float))
    gap = np.array(gap, dtype=float, ndmin=1)
    v_ego = np.array(v_ego, dtype=float, ndmin=1)
    v_leader = np.array(v_leader, dtype=float, ndmin=1)
    n, steps = leader_accel.shape
    gap, v_ego, v_leader = (np.broadcast_to(x, (n,)).copy() for x in (gap, v_ego, v_leader))
    cos = np.broadcast_to(np.asarray(cos_heading, dtype=float), (n,)).copy()
    request = shield.params.a_max if ego_accel is None else ego_accel
    min_gap = gap.copy()
    min_headway = np.full(n, np.inf)
    min_h = np.full(n, np.inf)
    infeasible_steps = np.zeros(n, dtype=int)
    for t in range(steps):
        state = NeighbourState(v=v_ego, cos_heading=cos, lead_gap=gap, lead_v=v_leader)
        result = shield.certify(state, v_ego + request * dt, dt)
        min_h = np.minimum(min_h, result.h_lead)
        infeasible_steps += result.infeasible
        v_ego = result.v_safe
        v_leader = np.clip(v_leader + leader_accel[:, t] * dt, 0.0, v_leader_max)
        gap = gap + dt * (v_leader - cos * v_ego)
        min_gap = np.minimum(min_gap, gap)
        moving = v_ego > 0.0
        headway = np.divide(gap, v_ego, out=np.full(n, np.inf), where=moving)
        min_headway = np.minimum(min_headway, headway)
    return Rollout(gap, v_ego, v_leader, min_gap, min_headway, min_h, infeasible_steps, steps)


def equilibrium_gap(shield: HybridSafetyShield, v: float, dt: float) -> float:
    """Bumper gap at which an ego that wants to go faster settles behind a leader cruising at v (c = 1).

    At the fixed point v_safe = v and the invariance condition is active, h(t+1) = (1 - eta)·h(t), with the
    leader's worst case w = max(0, v + a_min·dt):
      paper:   eta·h_eq = dt·(v - w)
      braking: eta·h_eq = dt·(v - w) + (v² - w²)/(2|a_min|)
    and gap_eq = tau·v + x_buff + h_eq: each barrier's ``equilibrium_gap``. See docs/shield.md for the derivation.
    """
    params = shield.params
    return registry.barrier(params.barrier).equilibrium_gap(params, v, dt)
