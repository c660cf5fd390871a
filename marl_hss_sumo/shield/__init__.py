"""Hybrid Safety Shield (paper Section IV-A/B) as a standalone library: numpy in, safe commands out.

It imports neither SUMO nor torch; cvxpy is imported only for ``solver="cvxpy"``. Typical use, once per
simulation step, for all N vehicles at once::

    from marl_hss_sumo.shield import HybridSafetyShield, NeighbourState, ShieldParams

    shield = HybridSafetyShield(ShieldParams(barrier="paper"))
    state = NeighbourState(v=speeds, lead_gap=gaps, lead_v=leader_speeds)
    result = shield.certify(state, v_ll=speeds + accel_requests * dt, dt=dt)
    # apply result.v_safe (or result.a_safe); keep lanes where ~result.lc_allowed

See docs/shield.md for the formulation, both barriers and their guarantees.
"""

from .affine import AffineBarrier, invariance_row, stack
from .barriers import SpeedConstraint, leader_constraint, rear_barrier
from .params import ShieldParams
from .shield import HybridSafetyShield
from .state import NeighbourState, ShieldResult

__all__ = [
    "AffineBarrier",
    "HybridSafetyShield",
    "NeighbourState",
    "ShieldParams",
    "ShieldResult",
    "SpeedConstraint",
    "invariance_row",
    "leader_constraint",
    "rear_barrier",
    "stack",
]
