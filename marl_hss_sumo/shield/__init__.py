"""Hybrid Safety Shield (paper Section IV-A/B) as a standalone library: numpy in, safe commands out.

It imports neither SUMO nor torch; cvxpy is imported only for ``solver="cvxpy"``. Typical use, once per
simulation step, for all N vehicles at once::

    from marl_hss_sumo.shield import HybridSafetyShield, NeighbourState, Obstacles, ShieldParams

    shield = HybridSafetyShield(ShieldParams(barrier="paper"))
    state = NeighbourState(v=speeds, lead_gap=gaps, lead_v=leader_speeds,
                           ahead=Obstacles(vehicle=[2], gap=[35.0], v=[0.0]))  # e.g. vehicle 2 sees a lane end
    result = shield.certify(state, v_ll=speeds + accel_requests * dt, dt=dt)
    # apply result.v_safe (or result.a_safe); keep lanes where ~result.lc_allowed

This is the shield the training environment runs: its compiled step calls the same
:func:`~marl_hss_sumo.shield.barriers.certify_rows`. See docs/shield.md for the formulation and guarantees.
"""

from .barriers import SpeedConstraint, leader_constraint, stopping_excess
from .params import ShieldParams
from .shield import HybridSafetyShield
from .state import NeighbourState, Obstacles, ShieldResult

__all__ = [
    "HybridSafetyShield",
    "NeighbourState",
    "Obstacles",
    "ShieldParams",
    "ShieldResult",
    "SpeedConstraint",
    "leader_constraint",
    "stopping_excess",
]


def __getattr__(name: str):
    # the paper's general affine CBF algebra is a derivation, not part of the shield's interface: kept in
    # marl_hss_sumo.shield.affine, importable from here (deprecated) until 0.4
    if name in ("AffineBarrier", "invariance_row", "stack"):
        import warnings

        from . import affine

        warnings.warn(
            f"marl_hss_sumo.shield.{name} is deprecated; import it from marl_hss_sumo.shield.affine",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(affine, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
