"""The shield's barriers and the math over them (see :mod:`.certify` for the form (*) they share).

- :mod:`.paper`, :mod:`.braking`: one module per barrier, each the same small interface (:mod:`.registry`);
- :mod:`.registry`: the barriers by name, and the integer code each is known by in the kernels;
- :mod:`.dispatch`: the kernels' one switch on that code, per row kind;
- :mod:`.certify`: the shield for any number of cars and rows (``certify_rows``), over the selected barrier.

Adding a barrier is one module here and its name in ``registry.NAMES``.
"""

from .certify import (
    CLOSED_FORM,
    CONSTANTS,
    RESULT,
    SpeedConstraint,
    certify_rows,
    constants,
    lane_change,
    leader_constraint,
    limits,
    next_barrier,
    program_rows,
    stopping_excess,
)
from .common import BIG
from .dispatch import barrier_speed, leader_row, lhs, rear_row
from .registry import BARRIERS, NAMES, barrier, code

__all__ = [
    "BARRIERS",
    "BIG",
    "CLOSED_FORM",
    "CONSTANTS",
    "NAMES",
    "RESULT",
    "SpeedConstraint",
    "barrier",
    "barrier_speed",
    "certify_rows",
    "code",
    "constants",
    "lane_change",
    "leader_constraint",
    "leader_row",
    "lhs",
    "limits",
    "next_barrier",
    "program_rows",
    "rear_row",
    "stopping_excess",
]
