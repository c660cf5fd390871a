"""Every barrier, by name: a module of this package that defines :data:`INTERFACE`.

A barrier is one module here (``paper.py``, ``braking.py``) plus its line in :data:`NAMES`; its place there is
its *code*, the integer that the kernels' constants record carries (``s.barrier``) and that
:mod:`.dispatch` switches on. What a module defines:

- ``decay(params)``, ``beta(params)``: its CBF decay rate and the quadratic coefficient of (*) (0: linear);
- ``leader_row(s, gap, v, lead_v, c, lead_brake) -> (k, w, K, h)``: (*) w.r.t. an obstacle ahead that brakes at
  worst at max(lead_brake, |a_min|), with ``lhs(s, k, w, v)``,
  g(v), and ``barrier_speed(s, k, w, K)``, v_cbf (compiled, scalar);
- ``rear_row(s, gap, v_rear, v, c, v_next) -> (h, h_next, h_next + (eta - 1)·h)``: the target-rear vehicle
  of the lateral rule (compiled, scalar);
- ``equilibrium_gap(params, v, dt)``: the gap at which an ego settles behind a leader cruising at v;
- ``cvxpy_rows(program) -> CvxpyRows``: its rows of the cvxpy program beyond k·v <= K.
"""

from __future__ import annotations

import importlib
from types import ModuleType

NAMES = (
    "paper",
    "braking",
)
"""The registered barriers, in code order (``paper`` is 0)."""

INTERFACE = (
    "decay",
    "beta",
    "leader_row",
    "lhs",
    "barrier_speed",
    "rear_row",
    "equilibrium_gap",
    "cvxpy_rows",
)


def _load(name: str) -> ModuleType:
    module = importlib.import_module(f"{__package__}.{name}")
    missing = [attribute for attribute in INTERFACE if not hasattr(module, attribute)]
    if missing:
        raise ImportError(f"barrier {name!r} ({module.__file__}) does not define {', '.join(missing)}")
    return module


BARRIERS: dict[str, ModuleType] = {name: _load(name) for name in NAMES}


def barrier(name: str) -> ModuleType:
    """The module of the barrier ``name``."""
    try:
        return BARRIERS[name]
    except KeyError:
        raise ValueError(f"unknown barrier {name!r}: the barriers are {', '.join(NAMES)}") from None


def code(name: str) -> int:
    """The integer the kernels know the barrier ``name`` by."""
    barrier(name)
    return NAMES.index(name)
