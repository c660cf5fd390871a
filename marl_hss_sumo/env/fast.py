"""Optional numba fast path of the env's Python side: per SUMO step and after each policy step.

- :func:`substep_kernel` (one call per SUMO step) = :meth:`MergeEnv._remember` (:func:`remember_kernel`) +
  :func:`step_kernel` + the decisions of :meth:`MergeEnv._lateral`. :func:`step_kernel` is
  :meth:`MergeEnv._topology_of` (with :func:`~marl_hss_sumo.env.topology.compute_topology_small`),
  :meth:`MergeEnv._motion_and_shield` (with :meth:`HybridSafetyShield.certify_speeds`, closed form, both barriers)
  and the time-headway bookkeeping of ``MergeEnv.step``.
- :func:`neighbours_kernel` (after each policy step) = :meth:`MergeEnv._topology_of` with followers +
  :meth:`MergeEnv._remember_neighbours`; :func:`observations_kernel` =
  :func:`~marl_hss_sumo.env.observation.build_observations`; :func:`reward_arguments_kernel` and
  :func:`rewards_kernel`, around numpy's exp and log, = :func:`~marl_hss_sumo.env.reward.local_rewards`, their
  sum and :func:`~marl_hss_sumo.env.reward.regional_average`.

They do the same float operations in the same order, so the trajectories are bit-identical
(``tests/test_fast_path.py``). No ``fastmath``, and no transcendental function inside a kernel: cosines, sines,
exponentials and logarithms stay in numpy (whose SIMD versions may round differently from libm's, and differently
on another CPU). The SUMO calls (``changeSublane``, ``setSpeed``) stay in Python.

Why here and not in ``shield/``: the kernel fuses the env's topology and motion layer with the shield, and the
shield library stays pure numpy (docs/architecture.md §2), importable and the reference without numba. numba is optional:
:func:`load` returns None when it is missing or ``MARL_HSS_SUMO_NO_NUMBA=1``, and the env then runs the
Python/numpy path. Kernels are compiled on first use and cached on disk (``cache=True``), so a new process or
worker only loads them.
"""

from __future__ import annotations

import math
import os

import numpy as np

from marl_hss_sumo.env.counters import ABORTED, COMMITTED_DESPITE_CHECK, INFEASIBLE, INTERVENED, REFUSED
from marl_hss_sumo.env.topology import LATERAL_MARGIN, NONE, Topology

try:  # the compiled kernels need numba; without it this module only offers load() -> None
    if os.environ.get("MARL_HSS_SUMO_NO_NUMBA", "") not in ("", "0"):
        raise ImportError("disabled by MARL_HSS_SUMO_NO_NUMBA")
    from numba import njit

    AVAILABLE = True
except ImportError:  # pragma: no cover - exercised without numba
    AVAILABLE = False

    def njit(*args, **kwargs):  # the plain Python functions (slow, but importable and testable)
        return (lambda f: f) if not args or not callable(args[0]) else args[0]


# layout of the scalar parameter vector (one float64 array instead of many arguments: cheaper dispatch)
(
    P_HALF_WIDTH, P_WALL_X, P_BAND_HI, P_ACCEL_Y, P_RAMP, P_GAIN, P_LL_A_MIN, P_LL_A_MAX, P_DT, P_SHIELD,
    P_BRAKING, P_ETA, P_TAU, P_X_BUFF, P_A_MIN, P_A_MAX, P_BRAKE, P_TOL, P_MIN_SPEED, P_MAIN, P_MAIN_Y,
    P_SETTLE, P_REACH, N_PARAMS,
) = range(24)  # fmt: skip
# layout of the reward's scalar vector (reward_parameters)
R_LO, R_SPAN, R_COLLISION, R_HIGH_SPEED, R_HEADWAY, R_MERGING, R_TAU_H, R_SCALE, R_CAP, R_MIN_GAP, R_END_X, N_R = (
    range(12)
)  # fmt: skip


def load() -> bool:
    """Whether the compiled fast path is available: numba importable and ``MARL_HSS_SUMO_NO_NUMBA`` not set
    (read at import and at every call, so an env built after setting it runs the Python path)."""
    return AVAILABLE and os.environ.get("MARL_HSS_SUMO_NO_NUMBA", "") in ("", "0")


def parameters(
    *, half_width, wall_x, band_hi, accel_y, ramp, speed_gain, ll_a_min, ll_a_max, dt, shield, min_speed,
    main, main_y, settle, reach,
) -> np.ndarray:  # fmt: skip
    """The kernel's scalars; ``shield`` is a ShieldParams or None (unshielded). ``main`` / ``main_y``: the main
    lane's code and centre, ``settle``: how close to its goal a lane change is done, ``reach``: perception range
    (the regional reward's neighbours)."""
    p = np.zeros(N_PARAMS)
    p[P_HALF_WIDTH], p[P_WALL_X], p[P_BAND_HI], p[P_ACCEL_Y] = half_width, wall_x, band_hi, accel_y
    p[P_RAMP], p[P_GAIN], p[P_LL_A_MIN], p[P_LL_A_MAX], p[P_DT] = ramp, speed_gain, ll_a_min, ll_a_max, dt
    p[P_MIN_SPEED], p[P_MAIN], p[P_MAIN_Y], p[P_SETTLE], p[P_REACH] = min_speed, main, main_y, settle, reach
    if shield is not None:
        if shield.solver != "closed_form":
            raise ValueError("the fast path implements the closed form only")
        p[P_SHIELD], p[P_BRAKING] = 1.0, 1.0 if shield.barrier == "braking" else 0.0
        p[P_ETA], p[P_TAU], p[P_X_BUFF] = shield.decay, shield.tau, shield.x_buff(dt)
        p[P_A_MIN], p[P_A_MAX], p[P_BRAKE], p[P_TOL] = (
            shield.a_min,
            shield.a_max,
            shield.brake,
            shield.tolerance,
        )
    return p


def reward_parameters(config, merge_end_x: float, min_gap: float) -> np.ndarray:
    """The reward kernels' scalars from a ``RewardConfig`` (as :func:`~marl_hss_sumo.env.reward.local_rewards`
    reads them)."""
    r = np.zeros(N_R)
    lo, hi = config.reward_speed_range
    r[R_LO], r[R_SPAN], r[R_COLLISION], r[R_HIGH_SPEED] = lo, hi - lo, config.collision, config.high_speed
    r[R_HEADWAY], r[R_MERGING], r[R_TAU_H], r[R_SCALE] = (
        config.headway, config.merging_lane, config.headway_time, config.merging_lane_scale
    )  # fmt: skip
    r[R_CAP], r[R_MIN_GAP], r[R_END_X] = config.headway_cap, min_gap, merge_end_x
    return r


@njit(cache=True)
def _pymin(a, b):  # Python's min(a, b)
    return b if b < a else a


@njit(cache=True)
def _pymax(a, b):  # Python's max(a, b)
    return b if b > a else a


@njit(cache=True)
def _npmax(a, b):  # np.maximum(a, b) (no NaN here)
    return a if a >= b else b


@njit(cache=True)
def _npmin(a, b):  # np.minimum(a, b) (no NaN here)
    return a if a <= b else b


@njit(cache=True)
def _nearest_ahead(i, lo, hi_m, xs, rear, neg, ohm, olo):
    xi, best, arg = xs[i], math.inf, NONE
    for j in range(xs.shape[0]):
        if j != i:
            g = rear[j] - xi
            if g > neg[j] and g < best and lo < ohm[j] and olo[j] < hi_m:
                best, arg = g, j
    return arg, best


@njit(cache=True)
def topology_kernel(xs, ys, length, hw, mv, la, lb, ch, ty, walls, wall_x, followers):
    """:func:`compute_topology_small` compiled: (index (7, N), gap (7, N)) with the rows
    index = [leader, target_lead, target_rear, physical, origin, goal, follower],
    gap = [leader, wall, target_lead, target_rear, physical, origin, goal]."""
    n = xs.shape[0]
    m, inf = LATERAL_MARGIN, math.inf
    index = np.full((7, n), NONE, dtype=np.int64)
    gap = np.full((7, n), inf)
    rear = xs - length
    neg = -length
    blo, bhi = ys - hw, ys + hw
    any_moving, any_changing = False, False
    for i in range(n):
        any_moving |= mv[i]
        any_changing |= ch[i]
    olo, ohi = blo.copy(), bhi.copy()
    if any_moving:
        for i in range(n):
            if mv[i]:
                olo[i] = _pymin(blo[i], _pymin(la[i], lb[i]) - hw)
                ohi[i] = _pymax(bhi[i], _pymax(la[i], lb[i]) + hw)
    ohm = ohi + m
    bhm = bhi + m
    for i in range(n):
        xi, ri, bloi, bhmi, ohmi, oloi = xs[i], rear[i], blo[i], bhm[i], ohm[i], olo[i]
        lg = fg = pg = inf
        li = fi = pi = NONE
        for j in range(n):
            if j == i:
                continue
            g = rear[j] - xi
            if g > neg[j]:  # j ahead of i
                if g < lg and bloi < ohm[j] and olo[j] < bhmi:
                    lg, li = g, j
                if any_moving and g < pg and bloi < bhm[j] and blo[j] < bhmi:
                    pg, pi = g, j
            elif followers:
                b = ri - xs[j]
                if b < fg and blo[j] < ohmi and oloi < bhm[j]:
                    fg, fi = b, j
        index[0, i], gap[0, i] = li, lg
        index[6, i] = fi
        if any_moving:
            index[3, i], gap[4, i] = pi, pg
        else:
            index[3, i], gap[4, i] = li, lg
        if any_moving and mv[i]:
            index[4, i], gap[5, i] = _nearest_ahead(i, la[i] - hw, (la[i] + hw) + m, xs, rear, neg, ohm, olo)
            index[5, i], gap[6, i] = _nearest_ahead(i, lb[i] - hw, (lb[i] + hw) + m, xs, rear, neg, ohm, olo)
        if any_changing and ch[i]:
            lo, hi_m = ty[i] - hw, (ty[i] + hw) + m
            index[1, i], gap[2, i] = _nearest_ahead(i, lo, hi_m, xs, rear, neg, ohm, olo)
            best, arg = inf, NONE
            for j in range(n):
                if j != i and not rear[j] - xi > neg[j]:  # j behind i
                    b = ri - xs[j]
                    if b < best and lo < ohm[j] and olo[j] < hi_m:
                        best, arg = b, j
            index[2, i], gap[3, i] = arg, best
        if walls[i] and xs[i] <= wall_x:
            gap[1, i] = wall_x - xs[i]
    return index, gap


def topology(x, y, length, half_width, moving, lane_a_y, lane_b_y, changing, target_y, sees_wall, wall_x,
             followers=True) -> Topology:  # fmt: skip
    """:func:`compute_topology_small` through the compiled kernel (the same :class:`Topology`)."""
    index, gap = topology_kernel(
        x, y, length, float(half_width), moving, lane_a_y, lane_b_y, changing, target_y, sees_wall,
        float(wall_x), followers,
    )  # fmt: skip
    return Topology(
        index[0], gap[0], gap[1], index[1], gap[2], index[2], gap[3], index[6] if followers else None,
        index[3], gap[4], index[4], gap[5], index[5], gap[6], bool(moving.any()),
    )  # fmt: skip


@njit(cache=True)
def _leader_row(p, v, c, gap, lead_v, v_ll):
    """One row of certify_speeds (closed form): (v_safe, intervened, infeasible); leader_constraint +
    max_speed + _clip_to_barrier with numpy's operation order."""
    dt, eta, tau, x_buff, a_min, a_max = p[P_DT], p[P_ETA], p[P_TAU], p[P_X_BUFF], p[P_A_MIN], p[P_A_MAX]
    v_min = _npmax(v + a_min * dt, 0.0)
    v_max = v + a_max * dt
    v_ref = _npmin(_npmax(v_ll, v_min), v_max)
    w = _npmax(lead_v + a_min * dt, 0.0)
    if p[P_BRAKING] == 0.0:
        h_now = gap - tau * v - x_buff
        v_barrier = (eta * h_now + dt * w) / (c * dt)
    else:
        brake = p[P_BRAKE]
        excess_now = _npmax(v * v - lead_v * lead_v, 0.0) / (2.0 * brake)
        reserve = tau * v + excess_now
        bound = eta * (gap - x_buff) + dt * w + (1.0 - eta) * reserve
        k = c * dt + tau
        beta = 1.0 / (2.0 * brake)
        if math.isinf(bound):
            v_barrier = math.inf
        else:
            v_linear = bound / k
            constant = 2.0 * (beta * w * w + _npmin(bound, 1e30))
            discriminant = _npmax(k * k + 2.0 * beta * constant, 0.0)
            v_barrier = _npmin(v_linear, constant / (k + math.sqrt(discriminant)))
    v_safe = _npmin(_npmax(_npmin(v_ref, v_barrier), v_min), v_max)
    tol = p[P_TOL]
    return v_safe, (v_ref - v_safe) > tol, v_barrier < v_min - tol


@njit(cache=True)
def _lane_change_allowed(p, v, c, v_safe, tl_gap, tl_v, tr_gap, tr_v):
    """The lateral rule of one changing car (HybridSafetyShield._lateral), at its own row's v_safe."""
    dt, eta, tau, x_buff, a_min, a_max = p[P_DT], p[P_ETA], p[P_TAU], p[P_X_BUFF], p[P_A_MIN], p[P_A_MAX]
    w = _npmax(tl_v + a_min * dt, 0.0)
    v_rear_next = tr_v + a_max * dt
    closing = dt * (c * v_safe - v_rear_next)
    if p[P_BRAKING] == 0.0:
        h_tl = tl_gap - tau * v - x_buff
        tl_decay = (eta * h_tl + dt * w) - (c * dt) * v_safe
        h_tr = tr_gap - tau * v_rear_next - x_buff
        tr_decay = eta * h_tr + closing
    else:
        brake = p[P_BRAKE]
        beta = 1.0 / (2.0 * brake)
        excess = _npmax(v * v - tl_v * tl_v, 0.0) / (2.0 * brake)
        reserve = tau * v + excess
        h_tl = tl_gap - x_buff - reserve
        bound = eta * (tl_gap - x_buff) + dt * w + (1.0 - eta) * reserve
        k = c * dt + tau
        tl_decay = bound - (k * v_safe + beta * _npmax(0.0, v_safe * v_safe - w * w))
        excess_now = _npmax(tr_v * tr_v - v * v, 0.0) / (2.0 * brake)
        excess_next = _npmax(v_rear_next * v_rear_next - v_safe * v_safe, 0.0) / (2.0 * brake)
        h_tr = tr_gap - tau * tr_v - x_buff - excess_now
        tr_decay = (
            eta * (tr_gap - x_buff)
            + closing
            - tau * v_rear_next
            - excess_next
            + (1.0 - eta) * (tau * tr_v + excess_now)
        )
    worst = _npmin(_npmin(h_tl, tl_decay), _npmin(h_tr, tr_decay))
    return worst >= -p[P_TOL]


@njit(cache=True)
def _topology_inputs(p, idx, y, goal_y, target_y, origin_y):
    """What MergeEnv._topology_of hands the topology: (goal, target, origin, moving, changing, sees_wall) in
    snapshot order."""
    n = idx.shape[0]
    goal, target, origin = np.empty(n), np.empty(n), np.empty(n)
    moving, changing, sees_wall = np.empty(n, np.bool_), np.empty(n, np.bool_), np.empty(n, np.bool_)
    for i in range(n):
        s = idx[i]
        goal[i], target[i], origin[i] = goal_y[s], target_y[s], origin_y[s]
        moving[i] = goal[i] == goal[i]
        changing[i] = target[i] == target[i]
        sees_wall[i] = (y[i] < p[P_BAND_HI]) or (goal[i] == p[P_ACCEL_Y])
        if changing[i]:
            committed = moving[i] and abs(y[i] - target[i]) < abs(y[i] - origin[i])
            sees_wall[i] = sees_wall[i] or not committed
    return goal, target, origin, moving, changing, sees_wall


@njit(cache=True)
def step_kernel(p, idx, x, y, length, v, cos_all, lane, goal_y, target_y, origin_y, target_speed,
                headway_gap, step_min_th):  # fmt: skip
    """One SUMO step of the env's Python side. Per-slot arrays (``goal_y`` ... ``step_min_th``) are indexed
    through ``idx``; ``headway_gap`` and ``step_min_th`` are updated in place. Returns
    (v_cmd, lc_allowed, intervened, infeasible) in snapshot order."""
    n = x.shape[0]
    hw = p[P_HALF_WIDTH]
    goal, target, origin, moving, changing, sees_wall = _topology_inputs(
        p, idx, y, goal_y, target_y, origin_y
    )
    index, gap = topology_kernel(
        x, y, length, hw, moving, origin, goal, changing, target, sees_wall, p[P_WALL_X], False
    )
    min_speed = p[P_MIN_SPEED]
    for i in range(n):
        s = idx[i]
        headway_gap[s] = gap[4, i]
        th = gap[4, i] / _npmax(v[i], min_speed)
        step_min_th[s] = _npmin(step_min_th[s], th)
    dt = p[P_DT]
    v_cmd = np.empty(n)
    allowed = np.ones(n, np.bool_)
    intervened = np.zeros(n, np.bool_)
    infeasible = np.zeros(n, np.bool_)
    for i in range(n):
        a_ll = _npmin(_npmax(p[P_GAIN] * (target_speed[idx[i]] - v[i]), p[P_LL_A_MIN]), p[P_LL_A_MAX])
        v_cmd[i] = _npmax(0.0, v[i] + a_ll * dt)
    if p[P_SHIELD] == 0.0:
        return v_cmd, allowed, intervened, infeasible
    ramp = p[P_RAMP]
    for i in range(n):
        c = cos_all[i] if lane[i] == ramp else 1.0
        v_ll = v_cmd[i]
        j = index[0, i]
        v_safe, hit, bad = _leader_row(p, v[i], c, gap[0, i], v[j] if j >= 0 else 0.0, v_ll)
        # extra obstacles (the leaders of the lanes a sideways-moving car is between, the dead end): the
        # row-wise minimum of their safe speeds, flags or-ed
        for row in (4, 5):
            k = index[row, i]
            if k >= 0 and k != j:
                vs, h2, b2 = _leader_row(p, v[i], c, gap[row + 1, i], v[k], v_ll)
                if vs < v_safe:
                    v_safe = vs
                hit, bad = hit or h2, bad or b2
        if gap[1, i] < math.inf:
            vs, h2, b2 = _leader_row(p, v[i], c, gap[1, i], 0.0, v_ll)
            if vs < v_safe:
                v_safe = vs
            hit, bad = hit or h2, bad or b2
        if changing[i]:  # at the speed the car will drive: the row-wise minimum
            tl, tr = index[1, i], index[2, i]
            allowed[i] = _lane_change_allowed(
                p, v[i], c, v_safe, gap[2, i], v[tl] if tl >= 0 else 0.0, gap[3, i], v[tr] if tr >= 0 else 0.0
            )
        v_cmd[i], intervened[i], infeasible[i] = v_safe, hit, bad
    return v_cmd, allowed, intervened, infeasible


@njit(cache=True)
def remember_kernel(p, idx, columns, lane, length, motion, lane_all, length_all, merged, goal_y, target_y):
    """MergeEnv._remember: the cars' x, y, speed, heading (``columns``, 4 × n), lane and length into their slots,
    the merged flags, and lane changes that have reached their goal (or lost their way back) settled."""
    n = idx.shape[0]
    for i in range(n):
        s = idx[i]
        for r in range(4):
            motion[r, s] = columns[r, i]
        lane_all[s], length_all[s] = lane[i], length[i]
        if lane[i] == p[P_MAIN]:
            merged[s] = True
        goal = goal_y[s]
        if goal == goal:  # moving sideways
            settled = abs(columns[1, i] - goal) < p[P_SETTLE]
            if columns[0, i] > p[P_WALL_X] and goal == p[P_ACCEL_Y]:  # past the dead end: no way back
                goal_y[s] = p[P_MAIN_Y]
            if settled:
                goal_y[s] = math.nan
                target_y[s] = math.nan


@njit(cache=True)
def substep_kernel(p, idx, columns, cos_all, lane, length, motion, lane_all, length_all, merged, goal_y,
                   target_y, origin_y, target_speed, headway_gap, step_min_th, counts):  # fmt: skip
    """One SUMO step of MergeEnv's fast path: :func:`remember_kernel`, :func:`step_kernel` and the lateral
    decisions of MergeEnv._lateral, with the per-slot ``counts`` (C_* rows) updated in place. Returns
    (v_cmd, lateral, commands): the speed commands, the sideways distance to command (nan: none) of each car, and
    how many cars have one."""
    remember_kernel(p, idx, columns, lane, length, motion, lane_all, length_all, merged, goal_y, target_y)
    v_cmd, allowed, intervened, infeasible = step_kernel(
        p, idx, columns[0], columns[1], length, columns[2], cos_all, lane, goal_y, target_y, origin_y,
        target_speed, headway_gap, step_min_th,
    )  # fmt: skip
    n = idx.shape[0]
    lateral = np.full(n, math.nan)
    commands = 0
    for i in range(n):
        s = idx[i]
        if intervened[i]:
            counts[INTERVENED, s] += 1
        if infeasible[i]:
            counts[INFEASIBLE, s] += 1
        target = target_y[s]
        if target != target:  # no lane change requested
            continue
        y, origin = motion[1, s], origin_y[s]
        started = goal_y[s] == goal_y[s]
        if allowed[i] or (started and abs(y - target) < abs(y - origin)):  # allowed, or past the border
            goal_y[s] = target
            lateral[i] = target - y
            commands += 1
            if not allowed[i]:
                counts[COMMITTED_DESPITE_CHECK, s] += 1
        elif (
            started
        ):  # the rule failed midway: back to the origin lane's centre, both lanes occupied meanwhile
            goal_y[s] = origin
            origin_y[s] = target
            target_y[s] = math.nan
            lateral[i] = origin - y
            commands += 1
            counts[ABORTED, s] += 1
        else:  # refused before it started: nothing moved
            target_y[s] = math.nan
            counts[REFUSED, s] += 1
    return v_cmd, lateral, commands


@njit(cache=True)
def neighbours_kernel(p, idx, x, y, length, goal_y, target_y, origin_y, headway_gap, neighbours):
    """After a policy step: MergeEnv._topology_of (with followers) and _remember_neighbours compiled; updates
    ``headway_gap`` and the ``neighbours`` rows (leader, follower, nearest ahead / behind in the other lane
    family within reach; slots, NONE when absent) of the cars in ``idx``."""
    n = idx.shape[0]
    goal, target, origin, moving, changing, sees_wall = _topology_inputs(
        p, idx, y, goal_y, target_y, origin_y
    )
    index, gap = topology_kernel(
        x, y, length, p[P_HALF_WIDTH], moving, origin, goal, changing, target, sees_wall, p[P_WALL_X], True
    )
    reach = p[P_REACH]
    for i in range(n):
        headway_gap[idx[i]] = gap[4, i]
    for i in range(n):
        family = y[i] > p[P_BAND_HI]
        ahead = behind = NONE
        ahead_dx = behind_dx = math.inf
        for j in range(n):
            if (y[j] > p[P_BAND_HI]) != family:
                dx = x[j] - x[i]
                if abs(dx) <= reach:
                    if dx > 0:
                        if dx < ahead_dx:
                            ahead_dx, ahead = dx, j
                    elif -dx < behind_dx:
                        behind_dx, behind = -dx, j
        s, leader, follower = idx[i], index[0, i], index[6, i]
        neighbours[s, 0] = idx[leader] if leader >= 0 else NONE
        neighbours[s, 1] = idx[follower] if follower >= 0 else NONE
        neighbours[s, 2] = idx[ahead] if ahead >= 0 else NONE
        neighbours[s, 3] = idx[behind] if behind >= 0 else NONE


@njit(cache=True)
def observations_kernel(kin, x, y, k, reach):
    """:func:`marl_hss_sumo.env.observation.build_observations` compiled (float32 (n, (k+1)·6)): the ego row,
    then the visible cars nearest in |Δx| (ties: the lower index first, as a stable argsort)."""
    n, features = kin.shape[0], kin.shape[1] + 1
    obs = np.zeros((n, (k + 1) * features), np.float32)
    keys = np.empty(n)
    order = np.empty(n, np.int64)
    for i in range(n):
        obs[i, 0] = 1.0
        for f in range(features - 1):
            obs[i, 1 + f] = kin[i, f]
        if k == 0:
            continue
        m = 0  # visible cars, kept sorted by (|dx|, index): insertion sort of at most n - 1
        for j in range(n):
            if j == i:
                continue
            dx = x[j] - x[i]
            if math.hypot(dx, y[j] - y[i]) <= reach:
                key, pos = abs(dx), m
                while pos > 0 and keys[pos - 1] > key:
                    keys[pos], order[pos] = keys[pos - 1], order[pos - 1]
                    pos -= 1
                keys[pos], order[pos] = key, j
                m += 1
        for c in range(min(m, k)):
            j, base = order[c], (c + 1) * features
            obs[i, base] = 1.0
            for f in range(features - 2):
                obs[i, base + 1 + f] = kin[j, f] - kin[i, f]
            obs[i, base + features - 1] = kin[j, features - 2]  # heading stays road-relative
    return obs


@njit(cache=True)
def reward_arguments_kernel(r, slots, speed_all, centre_all, gap_all):
    """The arguments of :func:`~marl_hss_sumo.env.reward.local_rewards`' exponential (row 0) and logarithm
    (row 1) for the cars in ``slots``; numpy takes exp and log, then :func:`rewards_kernel` finishes."""
    n = slots.shape[0]
    out = np.empty((2, n))
    for i in range(n):
        s = slots[i]
        d = centre_all[s] - r[R_END_X]
        out[0, i] = -(d * d) / r[R_SCALE]
        gap = _npmax(_npmin(gap_all[s], r[R_CAP]), r[R_MIN_GAP])
        out[1, i] = gap / (r[R_TAU_H] * _npmax(speed_all[s], 1e-9))
    return out


@njit(cache=True)
def rewards_kernel(r, slots, speed_all, lane_all, accel, crashed, exps, logs, neighbours_all, n_possible):
    """:func:`~marl_hss_sumo.env.reward.local_rewards` (terms (4, n), rows in ``reward.TERMS`` order), their sum
    as ``sum(terms.values())`` and :func:`~marl_hss_sumo.env.reward.regional_average` over the neighbours of
    :meth:`MergeEnv._regional_neighbours`; ``exps`` / ``logs``: numpy's exp and log of
    :func:`reward_arguments_kernel`'s rows. Returns (terms, local, regional)."""
    n = slots.shape[0]
    terms = np.empty((4, n))
    local = np.empty(n)
    for i in range(n):
        s = slots[i]
        v = speed_all[s]
        speed_term = _npmin(_npmax((v - r[R_LO]) / r[R_SPAN], 0.0), 1.0)
        log_headway = logs[i] if v > 0 else 0.0
        terms[0, i] = -r[R_COLLISION] * (1.0 if crashed[i] else 0.0)
        terms[1, i] = r[R_HIGH_SPEED] * speed_term
        terms[2, i] = r[R_HEADWAY] * _npmin(0.0, log_headway)
        terms[3, i] = r[R_MERGING] * (-exps[i] if lane_all[s] == accel else 0.0)
        local[i] = (((0.0 + terms[0, i]) + terms[1, i]) + terms[2, i]) + terms[3, i]
    position = np.full(n_possible + 1, NONE, np.int64)  # slot -> index in ``slots``; the extra entry: none
    for i in range(n):
        position[slots[i]] = i
    regional = np.empty(n)
    for i in range(n):
        acc, count = 0.0, 0
        for k in range(neighbours_all.shape[1]):
            j = position[neighbours_all[slots[i], k]]
            value = local[j] if j >= 0 else 0.0
            acc = value if k == 0 else acc + value  # numpy's row sum: the first item, then the rest in order
            count += j >= 0
        regional[i] = (local[i] + acc) / (1 + count)
    return terms, local, regional
