"""The env's state: numpy record arrays with named fields, one entry per car *slot*, that every kernel reads.

A car's kind is its record's ``background`` field, the env's one place for it: False for an agent (a CAV: the
policy acts, the shield certifies; a record's zero, so every record is an agent unless marked), True for a
background car (an HDV: SUMO's own models drive it, and the kernels only see it). Every kernel
that relates two cars sees both kinds; only agents request, are certified, commanded and rewarded.

:data:`CAR` (kinematics, targets, regional neighbours), :data:`LANE_CHANGE` (the lane-change state machine) and
:data:`COUNTS` (one policy step's counters); :data:`ROAD`, the constants of the road and the motion layer. Kernels
take the slots ``idx`` of the cars in a SUMO snapshot's order.

Several episodes run side by side as *groups* (one per copy of the road in one SUMO): the cars of group g are
``idx[starts[g]:starts[g + 1]]``, and every kernel that looks from one car to another has a ``*_groups`` form
that runs it on each group's slice alone, so a car never sees another episode and an episode's numbers do not
depend on its neighbours.

Positions are in the road's frame (docs/shield.md §5a): x is the front bumper's world x, y the road-frame lateral
coordinate ``Simulation`` reports (the ramp lane mapped onto the acceleration lane's band). Gaps are bumper to
bumper. Cosines stay in numpy, outside the kernels (numpy's and libm's may round differently).
"""

from __future__ import annotations

import numpy as np

from marl_hss_sumo.jit import jit, record_dtype

NONE = -1  # slot or index of "no vehicle"

CAR = record_dtype([
    ("x", "f8"), ("y", "f8"), ("speed", "f8"), ("heading", "f8"), ("length", "f8"), ("lane", "i8"),
    ("alive", "?"), ("background", "?"), ("from_ramp", "?"), ("merged", "?"), ("target_speed", "f8"),
    ("headway_gap", "f8"),  # bumper gap to the physical leader (reward, time headway)
    ("leader", "i8"), ("follower", "i8"), ("ahead", "i8"), ("behind", "i8"),  # the regional reward's neighbours
    # a background car's driver, as the shield models it (0 for an agent): its worst-case braking as a leader
    # (emergencyDecel), and as a follower its reaction time (tau) and its braking (decel)
    ("emergency_decel", "f8"), ("tau", "f8"), ("decel", "f8"),
])  # fmt: skip
LANE_CHANGE = record_dtype([("target", "f8"), ("goal", "f8"), ("origin", "f8")])
"""Lateral centres, nan when unset: ``target``, the lane a change is requested into (the lateral rule checks it);
``goal``, where SUMO steers once it started (the target, or the origin after an abort: then ``origin`` holds the
lane it left, so both stay occupied until it settles)."""
COUNTS = record_dtype([
    ("intervened", "i8"), ("infeasible", "i8"), ("aborted", "i8"), ("refused", "i8"),
    ("committed_despite_check", "i8"), ("min_th", "f8"),
])  # fmt: skip
"""Per slot, over one policy step: SUMO steps with each event, and the smallest time headway.
``committed_despite_check``: a lane change went on although its check failed, because the car's centre had
crossed the lane border (the paper's rule: past the border there is no going back)."""
ROAD = np.dtype([
    ("half_width", "f8"), ("wall_x", "f8"), ("band_hi", "f8"), ("accel_y", "f8"), ("main_y", "f8"),
    ("ramp", "i8"), ("main", "i8"), ("accel", "i8"), ("gain", "f8"), ("a_min", "f8"), ("a_max", "f8"),
    ("dt", "f8"), ("min_speed", "f8"), ("settle", "f8"), ("reach", "f8"),
])  # fmt: skip
"""The road and the motion layer: the dead end's x, the acceleration lane band's top, the lane centres and codes,
the low-level controller (gain, limits), the step, TH's speed floor, the settling distance of a lane change and
the perception range."""


@jit
def committed(change, y):
    """The lane change can no longer be aborted: the centre has crossed the lane border (SUMO has moved the
    car to the target lane), as the reference's lane index flip."""
    return abs(y - change.target) < abs(y - change.origin)
