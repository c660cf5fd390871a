"""The motion layer and the lane-change state machine, around the shield.

Per policy step, :func:`apply_actions` turns the agents' actions into behavioural targets (a target speed, a lane
change requested). Per SUMO step, :func:`prepare` remembers the snapshot, turns each car's target speed into a
request (the low-level controller) and builds the shield's :data:`Rows`; after the shield, :func:`decide` starts,
continues, refuses or aborts each requested lane change (the lateral rule's verdict) and returns the
:data:`Commands` for SUMO. :func:`substep_groups` is the three in one compiled call.
"""

from __future__ import annotations

import math
from collections import namedtuple
from typing import TYPE_CHECKING

import numpy as np

from marl_hss_sumo.env.state import COUNTS, NONE, ROAD, committed
from marl_hss_sumo.env.topology import TOPOLOGY, neighbours
from marl_hss_sumo.jit import jit, record
from marl_hss_sumo.shield.barriers import CLOSED_FORM, RESULT, certify_rows
from marl_hss_sumo.sumo import network
from marl_hss_sumo.sumo.simulation import ACCEL, MAIN, RAMP

if TYPE_CHECKING:
    from marl_hss_sumo.scenario import Scenario

LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(5)
ACTION_NAMES = ("lane_left", "idle", "lane_right", "faster", "slower")
NO_ACTION = -1  # an agent that does not act (absent, or keeping its targets)
LANE_CHANGE_DONE = 0.05  # [m] within this of the target lane centre a lane change is complete
MIN_SPEED_FOR_HEADWAY = 0.1  # [m/s] time headway = gap / max(v, this)

Readings = namedtuple("Readings", ["columns", "lane", "length", "cos_heading"])
"""One SUMO step's readings of the cars, in its order: ``columns`` (x, y, speed, heading × n), the lane codes, the
lengths and the cosines of the headings (numpy's, outside the kernels)."""
Rows = namedtuple(
    "Rows",
    [
        "v", "c", "v_ll", "owner", "gap", "lead_v", "lead_brake", "tl_gap", "tl_v", "tl_brake", "tr_gap", "tr_v",
        "tr_tau", "tr_brake", "tr2_gap", "tr2_v", "tr2_tau", "tr2_brake", "changing",
    ],
)  # fmt: skip
"""What the shield certifies (:func:`~marl_hss_sumo.shield.barriers.certify_rows`' arguments, in its order): per car
its speed, direction cosine, requested speed, the target lane's leader (gap, speed, worst-case braking) and rear
(gap, speed, and a human driver's reaction time and braking; nan: a CAV), the same for a second rear (the target
lane's own car behind an HDV that is half in it; gap inf: none) and whether a lane change is requested;
per obstacle row its owner, the gap, the obstacle's speed and its own worst-case braking (0: |a_min|)."""
Commands = namedtuple("Commands", ["speed", "lateral", "sideways"])
"""What reaches SUMO: per car the speed to command and the sideways distance (nan: none), and how many sideways
commands there are."""


@jit
def remember(road, cars, lane_changes, idx, columns, lane, length):
    """A snapshot (``columns``: x, y, speed, heading × n) into the cars' slots; lane changes that reached their
    goal settle, and past the dead end only the main lane is left to steer to."""
    for i in range(idx.shape[0]):
        car, change = cars[idx[i]], lane_changes[idx[i]]
        car.x, car.y, car.speed, car.heading = columns[0, i], columns[1, i], columns[2, i], columns[3, i]
        car.lane, car.length = lane[i], length[i]
        if lane[i] == road.main:
            car.merged = True
        if change.goal == change.goal:  # moving sideways
            settled = abs(car.y - change.goal) < road.settle
            if car.x > road.wall_x and change.goal == road.accel_y:
                change.goal = road.main_y
            if settled:
                change.goal = change.target = math.nan


@jit
def prepare(road, cars, lane_changes, counts, idx, snap):
    """One SUMO step up to the shield: remember the :data:`Readings` ``snap``, search the neighbours, update the
    headways, run the motion layer and build the shield's :data:`Rows`. Every car is an obstacle to the agents;
    a background car's own row asks for its current speed with no obstacle, so the shield leaves it alone."""
    columns, lane, length, cos_heading = snap.columns, snap.lane, snap.length, snap.cos_heading
    remember(road, cars, lane_changes, idx, columns, lane, length)
    n = idx.shape[0]
    topo = np.empty(n, TOPOLOGY)
    neighbours(road, cars, lane_changes, idx, False, topo)
    v, c, v_ll = columns[2].copy(), np.ones(n), np.empty(n)
    tl_gap, tl_v, tr_gap, tr_v = np.empty(n), np.zeros(n), np.empty(n), np.zeros(n)
    tl_brake, tr_tau, tr_brake = np.zeros(n), np.full(n, math.nan), np.zeros(n)
    tr2_gap, tr2_v, tr2_tau, tr2_brake = np.full(n, math.inf), np.zeros(n), np.full(n, math.nan), np.zeros(n)
    changing = np.zeros(n, np.bool_)
    owner, gap, lead_v = np.empty(6 * n, np.int64), np.empty(6 * n), np.empty(6 * n)
    lead_brake = np.zeros(6 * n)
    for i in range(n):  # each car's own leader (or nobody: gap inf) is its first row
        t, car = topo[i], cars[idx[i]]
        car.headway_gap = t.physical_gap
        if car.background:  # background (SUMO drives it): it requests its own speed and has no obstacle
            v_ll[i], tl_gap[i], tr_gap[i] = v[i], math.inf, math.inf
            owner[i], gap[i], lead_v[i] = i, math.inf, 0.0
            continue
        counts[idx[i]].min_th = min(counts[idx[i]].min_th, t.physical_gap / max(v[i], road.min_speed))
        a_ll = min(max(road.gain * (car.target_speed - v[i]), road.a_min), road.a_max)
        v_ll[i] = max(0.0, v[i] + a_ll * road.dt)
        # SUMO advances a car along its lane by v·dt: only the ramp's own direction shortens progress along x
        if lane[i] == road.ramp:
            c[i] = cos_heading[i]
        owner[i], gap[i], lead_v[i] = i, t.leader_gap, v[t.leader] if t.leader >= 0 else 0.0
        if t.leader >= 0:
            lead_brake[i] = cars[idx[t.leader]].emergency_decel
        changing[i] = lane_changes[idx[i]].target == lane_changes[idx[i]].target
        tl_gap[i], tr_gap[i] = t.target_lead_gap, t.target_rear_gap
        if t.target_lead >= 0:
            tl_v[i], tl_brake[i] = v[t.target_lead], cars[idx[t.target_lead]].emergency_decel
        if t.target_rear >= 0:
            tr_v[i] = v[t.target_rear]
            rear = cars[idx[t.target_rear]]
            if rear.background:  # a human follower: the lateral rule takes its reaction time and braking
                tr_tau[i], tr_brake[i] = rear.tau, rear.decel
        if t.target_rear2 >= 0:
            tr2_gap[i], tr2_v[i] = t.target_rear2_gap, v[t.target_rear2]
            rear = cars[idx[t.target_rear2]]
            if rear.background:
                tr2_tau[i], tr2_brake[i] = rear.tau, rear.decel
    # more obstacles: the leaders of the lanes a sideways-moving car is between (when not its own leader), then
    # the dead end, then the nearest HDV between lanes in the path (when not the leader: a car of either lane may
    # pass it, so the nearest leader does not cover it) and where it stops if it ends at the dead end (SUMO
    # stops it at the lane's end at once, however fast: no emergencyDecel bounds that); in this order, all cars
    # per kind (cvxpy solves the rows as one batch, whose numerics it sets)
    rows = n
    for kind in range(5):
        for i in range(n):
            if cars[idx[i]].background:
                continue
            t = topo[i]
            j, g = (t.origin_leader, t.origin_gap) if kind == 0 else (t.goal_leader, t.goal_gap)
            if kind == 2:
                j, g = NONE, t.wall_gap
            if kind == 3:
                j, g = t.squeezer, t.squeezer_gap
            if kind == 4:
                j, g = NONE, math.inf
                if t.squeezer >= 0 and cars[idx[t.squeezer]].x <= road.wall_x:
                    g = road.wall_x - cars[idx[t.squeezer]].length - cars[idx[i]].x
            if (j >= 0 and j != t.leader) or (j == NONE and g < math.inf):
                owner[rows], gap[rows], lead_v[rows] = i, g, v[j] if j >= 0 else 0.0
                lead_brake[rows] = cars[idx[j]].emergency_decel if j >= 0 else 0.0
                rows += 1
    return Rows(
        v, c, v_ll, owner[:rows], gap[:rows], lead_v[:rows], lead_brake[:rows], tl_gap, tl_v, tl_brake, tr_gap,
        tr_v, tr_tau, tr_brake, tr2_gap, tr2_v, tr2_tau, tr2_brake, changing,
    )  # fmt: skip


@jit
def certify(shield, rows, solved, out):
    """:func:`~marl_hss_sumo.shield.barriers.certify_rows` of the :data:`Rows` ``rows`` into ``out``."""
    certify_rows(
        shield, rows.v, rows.c, rows.v_ll, rows.owner, rows.gap, rows.lead_v, rows.lead_brake, rows.tl_gap,
        rows.tl_v, rows.tl_brake, rows.tr_gap, rows.tr_v, rows.tr_tau, rows.tr_brake, rows.tr2_gap, rows.tr2_v,
        rows.tr2_tau, rows.tr2_brake, rows.changing, solved, out,
    )  # fmt: skip


@jit
def unshielded(v_ll, out):
    """What :func:`certify_rows` would say if it let every request through (the unsafe-MARL baseline)."""
    for i in range(v_ll.shape[0]):
        out[i].v_safe, out[i].lc_allowed, out[i].intervened, out[i].infeasible = v_ll[i], True, False, False


@jit
def decide(cars, lane_changes, counts, idx, result):
    """After the shield: count its events, and start, continue, refuse or abort each requested lane change as
    the lateral rule says. Returns the :data:`Commands`."""
    n = idx.shape[0]
    v_cmd, lateral, commands = np.empty(n), np.full(n, math.nan), 0
    for i in range(n):
        s, r = idx[i], result[i]
        count, change, y = counts[s], lane_changes[s], cars[s].y
        v_cmd[i] = r.v_safe
        count.intervened += r.intervened
        count.infeasible += r.infeasible
        if change.target != change.target:  # no lane change requested
            continue
        started = change.goal == change.goal
        commands += 1  # below, unless refused
        if r.lc_allowed or (started and committed(change, y)):
            change.goal = change.target
            lateral[i] = change.target - y
            count.committed_despite_check += not r.lc_allowed
        elif started:  # the rule failed midway: back to the origin lane, both lanes occupied until it settles
            change.goal, change.origin, change.target = change.origin, change.target, math.nan
            lateral[i] = change.goal - y
            count.aborted += 1
        else:  # refused before it started: nothing moved
            change.target = math.nan
            count.refused += 1
            commands -= 1
    return Commands(v_cmd, lateral, commands)


@jit
def substep(road, shield, shielded, cars, lane_changes, counts, idx, snap):
    """:func:`prepare`, the closed-form shield (``shielded``) or none, and :func:`decide` in one compiled call
    (a solver such as cvxpy runs between the three from Python instead). Returns :func:`decide`'s commands."""
    rows = prepare(road, cars, lane_changes, counts, idx, snap)
    result = np.empty(idx.shape[0], RESULT)
    if shielded:
        certify(shield, rows, CLOSED_FORM, result)
    else:
        unshielded(rows.v_ll, result)
    return decide(cars, lane_changes, counts, idx, result)


@jit
def substep_groups(road, shield, shielded, cars, lane_changes, counts, idx, starts, snap):
    """:func:`substep` of each group (the cars ``idx[starts[g]:starts[g + 1]]``) in one compiled call. Returns
    :func:`decide`'s commands for all cars, in ``idx`` order, and the number of sideways commands."""
    n = idx.shape[0]
    v_cmd, lateral, commands = np.empty(n), np.empty(n), 0
    for g in range(starts.shape[0] - 1):
        a, b = starts[g], starts[g + 1]
        if a < b:
            group = Readings(snap.columns[:, a:b], snap.lane[a:b], snap.length[a:b], snap.cos_heading[a:b])
            out = substep(road, shield, shielded, cars, lane_changes, counts, idx[a:b], group)
            v_cmd[a:b], lateral[a:b] = out.speed, out.lateral
            commands += out.sideways
    return Commands(v_cmd, lateral, commands)


COUNT_ROWS = COUNTS.names  # count_rows' rows (tests/test_topology.py checks every field lands in its row)


@jit
def count_rows(counts, slots):
    """The ``COUNTS`` of the cars in ``slots`` as one float array, row k the field ``COUNT_ROWS[k]``."""
    out = np.empty((6, slots.shape[0]))
    for i in range(slots.shape[0]):
        c = counts[slots[i]]
        out[0, i], out[1, i], out[2, i] = c.intervened, c.infeasible, c.aborted
        out[3, i], out[4, i], out[5, i] = c.refused, c.committed_despite_check, c.min_th
    return out


def road_constants(scenario: Scenario, dt: float) -> np.void:
    """The kernels' record of the road and the motion layer of a scenario at step length ``dt``."""
    motion, shield, band_hi = scenario.motion, scenario.shield, network.ACCEL_LANE_Y + network.LANE_WIDTH / 2
    return record(
        ROAD, half_width=scenario.vehicle.width / 2, wall_x=network.MERGE_END_X, band_hi=band_hi,
        accel_y=network.ACCEL_LANE_Y, main_y=network.MAIN_LANE_Y, ramp=RAMP, main=MAIN, accel=ACCEL,
        gain=motion.speed_gain, a_min=shield.a_min, a_max=shield.a_max, dt=dt, min_speed=MIN_SPEED_FOR_HEADWAY,
        settle=LANE_CHANGE_DONE, reach=scenario.observation.perception_range,
    )  # fmt: skip


def merge_possible(cars: np.ndarray, lane_changes: np.ndarray, slot: int) -> bool:
    """Whether LANE_LEFT would request a lane change of the car in ``slot`` now: only from the acceleration lane
    into the main lane, and none requested yet."""
    return bool(
        cars["lane"][slot] == ACCEL
        and cars["x"][slot] < network.MERGE_END_X
        and math.isnan(lane_changes["target"][slot])
    )


def apply_actions(
    cars: np.ndarray, lane_changes: np.ndarray, slots: np.ndarray, chosen: np.ndarray, speeds: np.ndarray
) -> None:
    """Behavioural targets of the cars in ``slots`` from their actions ``chosen``: a target speed one step up or
    down the grid ``speeds``, or a lane change requested (it starts once the lateral rule allows it). LANE_RIGHT
    is a no-op: the main road may not change into the acceleration lane (reference). NO_ACTION keeps the
    targets (as IDLE)."""
    speed_now, target_speed = cars["speed"], cars["target_speed"]
    lowest, spacing, last = (
        float(speeds[0]),
        float((speeds[-1] - speeds[0]) / (len(speeds) - 1)),
        len(speeds) - 1,
    )
    for slot, action in zip(slots.tolist(), chosen.tolist(), strict=True):
        if action in (FASTER, SLOWER):
            # the nearest grid speed to the current speed (ties to even, as np.round), one up or down
            index = round((float(speed_now[slot]) - lowest) / spacing) + (1 if action == FASTER else -1)
            target_speed[slot] = speeds[min(max(index, 0), last)]
        elif action == LANE_LEFT and merge_possible(cars, lane_changes, slot):
            # steering back after an abort: resume towards the main lane, both lanes still occupied; the
            # lateral rule confirms or aborts it again in the very next SUMO step, before anything is actuated
            if not math.isnan(lane_changes["goal"][slot]):
                lane_changes["goal"][slot] = network.MAIN_LANE_Y
            lane_changes["target"][slot], lane_changes["origin"][slot] = (
                network.MAIN_LANE_Y,
                network.ACCEL_LANE_Y,
            )
