"""What the barrier modules share: NaN-free scalar min/max, and the shape of a barrier's extra cvxpy rows."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

from marl_hss_sumo.jit import jit

BIG = 1e30  # stands in for +inf where a formula would otherwise compute inf/inf


@jit
def _max(a, b):  # np.maximum(a, b) without NaN
    return a if a >= b else b


@jit
def _min(a, b):  # np.minimum(a, b) without NaN
    return a if a <= b else b


@jit
def worst_speed(s, lead_v, lead_brake):
    """w: the obstacle's worst-case next speed, braking at the harsher of ``lead_brake`` (its own worst case, e.g. a
    human driver's emergencyDecel; 0: none known) and |a_min| (the shield's worst case for any leader)."""
    if lead_brake > s.brake:
        return _max(lead_v - lead_brake * s.dt, 0.0)
    return _max(lead_v + s.a_min * s.dt, 0.0)


class CvxpyRows(NamedTuple):
    """A barrier's rows of the cvxpy program beyond the linear part k·v <= K of (*), which every barrier has and
    ``LongitudinalProgram`` builds itself. ``values(constraint, v_min, span, dt)`` gives each of ``parameters``
    its value for one solve (``constraint``: a ``SpeedConstraint``, in the program's variable y = v - v_min)."""

    constraints: tuple[Any, ...] = ()
    parameters: tuple[Any, ...] = ()
    values: Callable[..., dict[Any, Any]] | None = None
