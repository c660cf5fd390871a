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


class CvxpyRows(NamedTuple):
    """A barrier's rows of the cvxpy program beyond the linear part k·v <= K of (*), which every barrier has and
    ``LongitudinalProgram`` builds itself. ``values(constraint, v_min, span, dt)`` gives each of ``parameters``
    its value for one solve (``constraint``: a ``SpeedConstraint``, in the program's variable y = v - v_min)."""

    constraints: tuple[Any, ...] = ()
    parameters: tuple[Any, ...] = ()
    values: Callable[..., dict[Any, Any]] | None = None
