"""The env's compiled physics, written once: per-car records, the neighbour search, the motion layer, the
shield's rows, the lane-change decisions, the observations and the rewards.

State lives in numpy record arrays with named fields, one entry per agent *slot*: :data:`CAR` (kinematics,
targets, regional neighbours), :data:`LANE_CHANGE` (the lane-change state machine) and :data:`COUNTS` (one
policy step's counters). Kernels take the slots ``idx`` of the cars in a SUMO snapshot's order.

Several episodes run side by side as *groups* (one per copy of the road in one SUMO): the cars of group g are
``idx[starts[g]:starts[g + 1]]``, and every kernel that looks from one car to another has a ``*_groups`` form
that runs it on each group's slice alone, so a car never sees another episode and an episode's numbers do not
depend on its neighbours.

Lanes are found from lateral positions, not from SUMO's lane ids, because SUMO's neighbour queries do not look
from the ramp onto the main road (docs/architecture.md §4) and a car in the middle of a lane change is in two
lanes at once. A car *occupies* the lateral band its body covers, plus both lanes while it moves between them;
car j is in car i's path when j's occupancy overlaps i's body. Positions are in the road's frame
(docs/shield.md §5a): x is the front bumper's world x, y the road-frame lateral coordinate ``Simulation``
reports (the ramp lane mapped onto the acceleration lane's band). Gaps are bumper to bumper.

Cosines stay in numpy, outside the kernels (numpy's and libm's may round differently).
"""

from __future__ import annotations

import math

import numpy as np

from marl_hss_sumo.jit import jit, record_dtype
from marl_hss_sumo.shield.barriers import CLOSED_FORM, RESULT, certify_rows

NONE = -1  # slot or index of "no vehicle"
LATERAL_MARGIN = 0.25  # [m] bands closer than this count as overlapping: a margin for the sublane steps

CAR = record_dtype([
    ("x", "f8"), ("y", "f8"), ("speed", "f8"), ("heading", "f8"), ("length", "f8"), ("lane", "i8"),
    ("alive", "?"), ("from_ramp", "?"), ("merged", "?"), ("target_speed", "f8"),
    ("headway_gap", "f8"),  # bumper gap to the physical leader (reward, time headway)
    ("leader", "i8"), ("follower", "i8"), ("ahead", "i8"), ("behind", "i8"),  # the regional reward's neighbours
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
REWARD = np.dtype([
    ("lo", "f8"), ("span", "f8"), ("collision", "f8"), ("high_speed", "f8"), ("headway", "f8"),
    ("merging_lane", "f8"), ("tau_h", "f8"), ("scale", "f8"), ("cap", "f8"), ("min_gap", "f8"), ("end_x", "f8"),
])  # fmt: skip
TOPOLOGY = record_dtype([
    ("leader", "i8"), ("leader_gap", "f8"),  # own path (both lanes while moving between them): the barrier
    ("wall_gap", "f8"),  # to the dead end, for cars that may still end there; else inf
    ("target_lead", "i8"), ("target_lead_gap", "f8"), ("target_rear", "i8"), ("target_rear_gap", "f8"),
    ("physical_leader", "i8"), ("physical_gap", "f8"),  # the nearest car whose *body* overlaps: the TH metric
    ("origin_leader", "i8"), ("origin_gap", "f8"), ("goal_leader", "i8"), ("goal_gap", "f8"),  # moving sideways
    ("follower", "i8"),  # own path, for the regional reward
])  # fmt: skip
"""Per car (indices into the search's cars, NONE when absent; gaps inf when absent)."""


@jit
def _nearest_ahead(i, lo, hi_m, x, rear, neg, occ_hi_m, occ_lo):
    """The nearest car ahead of i whose occupancy overlaps the band (lo, hi_m - margin)."""
    best, arg = math.inf, NONE
    for j in range(x.shape[0]):
        if j != i:
            g = rear[j] - x[i]
            if g > neg[j] and g < best and lo < occ_hi_m[j] and occ_lo[j] < hi_m:
                best, arg = g, j
    return arg, best


@jit
def committed(change, y):
    """The lane change can no longer be aborted: the centre has crossed the lane border (SUMO has moved the
    car to the target lane), as the reference's lane index flip."""
    return abs(y - change.target) < abs(y - change.origin)


@jit
def neighbours(road, cars, lane_changes, idx, followers, out):
    """The one neighbour search: fills ``out``, a ``TOPOLOGY`` array, for the cars in slots ``idx`` (indices into
    ``idx``). The caller allocates it (numba would rebuild the record dtype to return one, ≈ 40 µs)."""
    n, hw, m, inf = idx.shape[0], road.half_width, LATERAL_MARGIN, math.inf
    x, rear, neg = np.empty(n), np.empty(n), np.empty(n)
    blo, bhi, olo, ohi = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    moving, changing = np.zeros(n, np.bool_), np.zeros(n, np.bool_)
    for i in range(n):
        car, change = cars[idx[i]], lane_changes[idx[i]]
        x[i], rear[i], neg[i] = car.x, car.x - car.length, -car.length
        blo[i], bhi[i] = car.y - hw, car.y + hw
        olo[i], ohi[i] = blo[i], bhi[i]
        moving[i], changing[i] = change.goal == change.goal, change.target == change.target
        if moving[i]:  # it occupies both lanes until it settles
            a, b = change.origin, change.goal
            olo[i] = min(blo[i], min(a, b) - hw)
            ohi[i] = max(bhi[i], max(a, b) + hw)
    ohm, bhm = ohi + m, bhi + m
    for i in range(n):
        o = out[i]
        o.leader = o.follower = o.target_lead = o.target_rear = o.origin_leader = o.goal_leader = NONE
        o.physical_leader = NONE
        o.leader_gap = o.wall_gap = o.target_lead_gap = o.target_rear_gap = o.physical_gap = inf
        o.origin_gap = o.goal_gap = fg = inf
        for j in range(n):
            if j == i:
                continue
            g = rear[j] - x[i]
            if g > neg[j]:  # j ahead of i
                # j occupies a lane i's body is in
                if g < o.leader_gap and blo[i] < ohm[j] and olo[j] < bhm[i]:
                    o.leader, o.leader_gap = j, g
                if g < o.physical_gap and blo[i] < bhm[j] and blo[j] < bhm[i]:  # bodies overlap
                    o.physical_leader, o.physical_gap = j, g
            elif followers:
                g = rear[i] - x[j]
                if g < fg and blo[j] < ohm[i] and olo[i] < bhm[j]:  # i occupies a lane j's body is in
                    o.follower, fg = j, g
        change, y = lane_changes[idx[i]], cars[idx[i]].y
        if moving[i]:  # it may still end up in either lane: it must stay safe behind both leaders
            o.origin_leader, o.origin_gap = _nearest_ahead(
                i, change.origin - hw, (change.origin + hw) + m, x, rear, neg, ohm, olo
            )
            o.goal_leader, o.goal_gap = _nearest_ahead(
                i, change.goal - hw, (change.goal + hw) + m, x, rear, neg, ohm, olo
            )
        if changing[i]:
            lo, hi_m = change.target - hw, (change.target + hw) + m
            o.target_lead, o.target_lead_gap = _nearest_ahead(i, lo, hi_m, x, rear, neg, ohm, olo)
            for j in range(n):
                if j != i and not rear[j] - x[i] > neg[j]:  # j behind i
                    g = rear[i] - x[j]
                    if g < o.target_rear_gap and lo < ohm[j] and olo[j] < hi_m:
                        o.target_rear, o.target_rear_gap = j, g
        # the dead end matters to cars whose centre may still be on the acceleration lane when they reach it:
        # on it (or on the ramp), steering back to it, or changing lanes but still able to abort
        sees_wall = y < road.band_hi or change.goal == road.accel_y
        if changing[i] and not (moving[i] and committed(change, y)):
            sees_wall = True
        if sees_wall and x[i] <= road.wall_x:
            o.wall_gap = road.wall_x - x[i]


def snapshot_neighbours(road, kinematics) -> np.ndarray:
    """:func:`neighbours` of a bare snapshot (no lane changes under way), e.g. to inspect a moment."""
    n = len(kinematics)
    cars = np.zeros(n, CAR)
    cars["x"], cars["y"], cars["length"] = kinematics.x, kinematics.y, kinematics.length
    lane_changes = np.full(n, np.nan, LANE_CHANGE)
    out = np.empty(n, TOPOLOGY)
    neighbours(road, cars, lane_changes, np.arange(n), False, out)
    return out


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
def prepare(road, cars, lane_changes, counts, idx, columns, lane, length, cos_heading):
    """One SUMO step up to the shield: remember the snapshot, search the neighbours, update the headways, run the
    motion layer and build the shield's rows. Returns :func:`~marl_hss_sumo.shield.barriers.certify_rows`'
    arguments (v, c, v_ll, owner, gap, lead_v, tl_gap, tl_v, tr_gap, tr_v, changing)."""
    remember(road, cars, lane_changes, idx, columns, lane, length)
    n = idx.shape[0]
    topo = np.empty(n, TOPOLOGY)
    neighbours(road, cars, lane_changes, idx, False, topo)
    v, c, v_ll = columns[2].copy(), np.ones(n), np.empty(n)
    tl_gap, tl_v, tr_gap, tr_v = np.empty(n), np.zeros(n), np.empty(n), np.zeros(n)
    changing = np.zeros(n, np.bool_)
    owner, gap, lead_v = np.empty(4 * n, np.int64), np.empty(4 * n), np.empty(4 * n)
    for i in range(n):  # each car's own leader (or nobody: gap inf) is its first row
        t, car = topo[i], cars[idx[i]]
        car.headway_gap = t.physical_gap
        counts[idx[i]].min_th = min(counts[idx[i]].min_th, t.physical_gap / max(v[i], road.min_speed))
        a_ll = min(max(road.gain * (car.target_speed - v[i]), road.a_min), road.a_max)
        v_ll[i] = max(0.0, v[i] + a_ll * road.dt)
        # SUMO advances a car along its lane by v·dt: only the ramp's own direction shortens progress along x
        if lane[i] == road.ramp:
            c[i] = cos_heading[i]
        owner[i], gap[i], lead_v[i] = i, t.leader_gap, v[t.leader] if t.leader >= 0 else 0.0
        changing[i] = lane_changes[idx[i]].target == lane_changes[idx[i]].target
        tl_gap[i], tr_gap[i] = t.target_lead_gap, t.target_rear_gap
        if t.target_lead >= 0:
            tl_v[i] = v[t.target_lead]
        if t.target_rear >= 0:
            tr_v[i] = v[t.target_rear]
    # more obstacles: the leaders of the lanes a sideways-moving car is between (when not its own leader), then
    # the dead end; in this order, all cars per kind (cvxpy solves the rows as one batch, whose numerics it sets)
    rows = n
    for kind in range(3):
        for i in range(n):
            t = topo[i]
            j, g = (t.origin_leader, t.origin_gap) if kind == 0 else (t.goal_leader, t.goal_gap)
            if kind == 2:
                j, g = NONE, t.wall_gap
            if (j >= 0 and j != t.leader) or (j == NONE and g < math.inf):
                owner[rows], gap[rows], lead_v[rows] = i, g, v[j] if j >= 0 else 0.0
                rows += 1
    return v, c, v_ll, owner[:rows], gap[:rows], lead_v[:rows], tl_gap, tl_v, tr_gap, tr_v, changing


@jit
def unshielded(v_ll, out):
    """What :func:`certify_rows` would say if it let every request through (the unsafe-MARL baseline)."""
    for i in range(v_ll.shape[0]):
        out[i].v_safe, out[i].lc_allowed, out[i].intervened, out[i].infeasible = v_ll[i], True, False, False


@jit
def decide(cars, lane_changes, counts, idx, result):
    """After the shield: count its events, and start, continue, refuse or abort each requested lane change as
    the lateral rule says. Returns (the speed to command to each car, the sideways distance to command to each
    (nan: none), how many sideways commands there are)."""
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
    return v_cmd, lateral, commands


@jit
def substep(road, shield, shielded, cars, lane_changes, counts, idx, columns, lane, length, cos_heading):
    """:func:`prepare`, the closed-form shield (``shielded``) or none, and :func:`decide` in one compiled call
    (a solver such as cvxpy runs between the three from Python instead). Returns :func:`decide`'s commands."""
    rows = prepare(road, cars, lane_changes, counts, idx, columns, lane, length, cos_heading)
    result = np.empty(idx.shape[0], RESULT)
    if shielded:
        certify_rows(shield, *rows, CLOSED_FORM, result)
    else:
        unshielded(rows[2], result)
    return decide(cars, lane_changes, counts, idx, result)


@jit
def substep_groups(
    road, shield, shielded, cars, lane_changes, counts, idx, starts, columns, lane, length, cos_heading
):
    """:func:`substep` of each group (the cars ``idx[starts[g]:starts[g + 1]]``) in one compiled call. Returns
    :func:`decide`'s commands for all cars, in ``idx`` order, and the number of sideways commands."""
    n = idx.shape[0]
    v_cmd, lateral, commands = np.empty(n), np.empty(n), 0
    for g in range(starts.shape[0] - 1):
        a, b = starts[g], starts[g + 1]
        if a < b:
            v, lat, c = substep(
                road, shield, shielded, cars, lane_changes, counts, idx[a:b], columns[:, a:b], lane[a:b],
                length[a:b], cos_heading[a:b],
            )  # fmt: skip
            v_cmd[a:b], lateral[a:b] = v, lat
            commands += c
    return v_cmd, lateral, commands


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


@jit
def regional_neighbours(road, cars, lane_changes, idx):
    """After a policy step, for the cars in slots ``idx``: the headway gaps, and the regional reward's
    neighbours (own-path leader and follower; the nearest cars ahead and behind in the other lane family, main
    road against ramp and acceleration lane, within the perception range) into the cars' records."""
    n = idx.shape[0]
    topo = np.empty(n, TOPOLOGY)
    neighbours(road, cars, lane_changes, idx, True, topo)
    for i in range(n):
        car = cars[idx[i]]
        car.headway_gap = topo[i].physical_gap
        family, ahead, behind, ahead_dx, behind_dx = car.y > road.band_hi, NONE, NONE, math.inf, math.inf
        for j in range(n):
            other = cars[idx[j]]
            dx = other.x - car.x
            if (other.y > road.band_hi) != family and abs(dx) <= road.reach:
                if dx > 0:
                    if dx < ahead_dx:
                        ahead_dx, ahead = dx, j
                elif -dx < behind_dx:
                    behind_dx, behind = -dx, j
        leader, follower = topo[i].leader, topo[i].follower  # indices into idx, stored as slots
        car.leader = idx[leader] if leader >= 0 else NONE
        car.follower = idx[follower] if follower >= 0 else NONE
        car.ahead = idx[ahead] if ahead >= 0 else NONE
        car.behind = idx[behind] if behind >= 0 else NONE


@jit
def regional_neighbours_groups(road, cars, lane_changes, idx, starts):
    """:func:`regional_neighbours` of each group's cars ``idx[starts[g]:starts[g + 1]]``."""
    for g in range(starts.shape[0] - 1):
        if starts[g] < starts[g + 1]:
            regional_neighbours(road, cars, lane_changes, idx[starts[g] : starts[g + 1]])


@jit
def observations_groups(kin, x, y, k, reach, starts):
    """:func:`observations` of each group's rows ``starts[g]:starts[g + 1]`` of the arrays, stacked."""
    obs = np.zeros((kin.shape[0], (k + 1) * (kin.shape[1] + 1)), np.float32)
    for g in range(starts.shape[0] - 1):
        a, b = starts[g], starts[g + 1]
        if a < b:
            obs[a:b] = observations(kin[a:b], x[a:b], y[a:b], k, reach)
    return obs


@jit
def observations(kin, x, y, k, reach):
    """float32 (n, (k+1)·6): the ego row [1, kin], then the k visible cars (within ``reach``) nearest in |Δx|
    (ties: the lower index first), [1, kin relative to the ego, own heading]; absent rows zero."""
    n, features = kin.shape[0], kin.shape[1] + 1
    obs = np.zeros((n, (k + 1) * features), np.float32)
    keys, order = np.empty(n), np.empty(n, np.int64)
    for i in range(n):
        obs[i, 0] = 1.0
        for f in range(features - 1):
            obs[i, 1 + f] = kin[i, f]
        seen = 0  # visible cars, kept sorted by (|dx|, index): insertion sort of at most n - 1
        for j in range(n):
            dx = x[j] - x[i]
            if j != i and k > 0 and math.hypot(dx, y[j] - y[i]) <= reach:
                key, pos = abs(dx), seen
                while pos > 0 and keys[pos - 1] > key:
                    keys[pos], order[pos] = keys[pos - 1], order[pos - 1]
                    pos -= 1
                keys[pos], order[pos] = key, j
                seen += 1
        for c in range(min(seen, k)):
            j, base = order[c], (c + 1) * features
            obs[i, base] = 1.0
            for f in range(features - 2):
                obs[i, base + 1 + f] = kin[j, f] - kin[i, f]
            obs[i, base + features - 1] = kin[j, features - 2]  # heading stays each car's own
    return obs


@jit
def rewards(r, road, cars, slots, crashed, centre):
    """Paper Eq. 1-2 for the cars in ``slots``: (terms (4, n) in ``reward.TERMS`` order, local, regional).
    The regional reward averages the local ones over each car and its neighbours among ``slots``."""
    n = slots.shape[0]
    terms, local = np.empty((4, n)), np.empty(n)
    for i in range(n):
        car = cars[slots[i]]
        v, d = car.speed, centre[slots[i]] - r.end_x
        gap = max(min(car.headway_gap, r.cap), r.min_gap)  # > 0: the log stays finite
        log_headway = math.log(gap / (r.tau_h * max(v, 1e-9))) if v > 0 else 0.0
        terms[0, i] = -r.collision * (1.0 if crashed[i] else 0.0)
        terms[1, i] = r.high_speed * min(max((v - r.lo) / r.span, 0.0), 1.0)
        terms[2, i] = r.headway * min(0.0, log_headway)
        terms[3, i] = r.merging_lane * (-math.exp(-(d * d) / r.scale) if car.lane == road.accel else 0.0)
        local[i] = terms[0, i] + terms[1, i] + terms[2, i] + terms[3, i]
    position = np.full(cars.shape[0] + 1, NONE, np.int64)  # slot -> index in ``slots``; the extra entry: none
    for i in range(n):
        position[slots[i]] = i
    regional = np.empty(n)
    for i in range(n):
        car, total, count = cars[slots[i]], local[i], 1
        for slot in (car.leader, car.follower, car.ahead, car.behind):
            j = position[slot]
            if j >= 0:
                total, count = total + local[j], count + 1
        regional[i] = total / count
    return terms, local, regional
