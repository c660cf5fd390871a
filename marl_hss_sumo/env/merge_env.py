"""The co-simulation as a PettingZoo ParallelEnv: SUMO → snapshot → topology → motion → shield → SUMO.

One ``step()`` is one policy step (``policy_period`` SUMO steps). Each SUMO step the motion layer turns the
agents' behavioural targets into low-level commands, the Hybrid Safety Shield certifies them (``shield="hss"``)
or they go to SUMO unfiltered (``shield="none"``, the unsafe-MARL baseline), and SUMO moves the cars.
"""

from __future__ import annotations

import functools
import math
from collections import Counter
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from marl_hss_sumo.env import observation as obs_mod
from marl_hss_sumo.env import reward as reward_mod
from marl_hss_sumo.env.counters import (
    ABORTED,
    COMMITTED_DESPITE_CHECK,
    INFEASIBLE,
    INTERVENED,
    REFUSED,
    STEP_STATS,
)
from marl_hss_sumo.env.topology import NONE, compute_topology_small
from marl_hss_sumo.scenario import Scenario, draw_spawns, load_scenario
from marl_hss_sumo.shield.shield import HybridSafetyShield
from marl_hss_sumo.shield.state import NeighbourState
from marl_hss_sumo.sumo import network as road
from marl_hss_sumo.sumo.simulation import ACCEL, MAIN, RAMP, Simulation

LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(5)
ACTION_NAMES = ("lane_left", "idle", "lane_right", "faster", "slower")
LANE_CHANGE_DONE = 0.05  # [m] within this of the target lane centre a lane change is complete
ACCEL_BAND = (road.ACCEL_LANE_Y - road.LANE_WIDTH / 2, road.ACCEL_LANE_Y + road.LANE_WIDTH / 2)
MIN_SPEED_FOR_HEADWAY = 0.1  # [m/s] time headway = gap / max(v, this)


class MergeEnv(ParallelEnv):
    """MARL-HSS at the 1420 m on-ramp. ``possible_agents`` is a fixed pool as large as the scenario's largest
    CAV count; each episode's CAVs are its first ``agents``. Crashed or departed agents are removed for good."""

    metadata = {"name": "marl_hss_sumo_merge_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(
        self,
        scenario: Scenario | str = "moderate",
        shield: str = "hss",
        seed: int | None = None,
        *,
        backend: str | None = None,
        gui: bool = False,
    ) -> None:
        if shield not in ("hss", "none"):
            raise ValueError(f"shield must be 'hss' or 'none', got {shield!r}")
        self.scenario = load_scenario(scenario) if isinstance(scenario, str) else scenario
        self.shield_mode = shield
        cfg = self.scenario
        self.possible_agents = [f"cav_{i}" for i in range(cfg.traffic.max_cavs)]
        self.agents: list[str] = []
        self._slot = {name: i for i, name in enumerate(self.possible_agents)}
        self._obs_space = obs_mod.observation_space(cfg.observation)
        self._act_space = spaces.Discrete(len(ACTION_NAMES))
        self.state_space = obs_mod.state_space(cfg.observation, len(self.possible_agents))
        self.shield = HybridSafetyShield(cfg.shield.params()) if shield == "hss" else None
        self.sim = Simulation(cfg, backend=backend, gui=gui)
        self._target_speeds = np.asarray(cfg.motion.target_speeds, dtype=float)
        self._seed_rng = np.random.default_rng(seed)
        self._half_width = cfg.vehicle.width / 2
        # per-episode constants of the hot loop, as Python floats (the same values numpy would compute)
        speeds = self._target_speeds
        self._speed_grid = (float(speeds[0]), float((speeds[-1] - speeds[0]) / (len(speeds) - 1)))
        self._n_actions = int(self._act_space.n)
        self._idx_cache: tuple[list[str], np.ndarray] = ([], np.zeros(0, dtype=int))
        # the compiled fast path of one SUMO step (env/fast.py; numba optional, MARL_HSS_SUMO_NO_NUMBA=1: off)
        from marl_hss_sumo.env import fast

        self._fast = fast.load() and (self.shield is None or self.shield.params.solver == "closed_form")
        self._fast_params: np.ndarray | None = None
        self._fast_reward_params = (
            fast.reward_parameters(cfg.reward, road.MERGE_END_X, reward_mod.MIN_GAP_FOR_LOG)
            if self._fast
            else None
        )
        self._topology_fn = fast.topology if self._fast else compute_topology_small
        self._allocate()

    # -- PettingZoo API --------------------------------------------------------------------------------------
    @functools.cache  # noqa: B019 - spaces must be the same object on every call
    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Discrete:
        return self._act_space

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        options = options or {}
        if seed is None:
            seed = int(self._seed_rng.integers(0, 2**31 - 1))
        self._allocate()
        spawns = options.get("spawns") or draw_spawns(self.scenario.traffic, seed)
        if len(spawns) > len(self.possible_agents):
            raise ValueError(
                f"{len(spawns)} spawns but the scenario allows at most {len(self.possible_agents)} CAVs"
            )
        self.agents = self.possible_agents[: len(spawns)]
        fcd = options.get("fcd_file")
        snap = self.sim.reset(list(zip(self.agents, spawns, strict=True)), seed, Path(fcd) if fcd else None)
        self.dt = self.sim.dt
        if self._fast:
            self._fast_params = self._fast_parameters()
        slots = np.arange(len(spawns))
        self._alive[slots] = True
        self._from_ramp[slots] = [s.on_ramp for s in spawns]
        self._target_speed[slots] = self._target_speeds[self.scenario.motion.initial_target_speed_index]
        self._remember(slots, snap)
        self._n_cars = len(spawns)  # the most cars alive at once: cars only leave during an episode
        self._policy_steps = 0
        observations = self._observations(slots, *self._slot_kinematics())
        return {a: observations[i] for i, a in enumerate(self.agents)}, {a: {} for a in self.agents}

    def step(self, actions: dict[str, int]):
        cfg = self.scenario
        sim = self.sim
        self._kin_cache = None  # the cars move
        acting = list(self.agents)
        slot_of = self._slot
        slots = np.array([slot_of[a] for a in acting], dtype=int)
        self._apply_actions(acting, actions)
        n_possible = len(self.possible_agents)
        step_stats = np.zeros((len(STEP_STATS), n_possible), dtype=np.int64)  # counts per slot
        step_min_th = np.full(n_possible, np.inf)
        crashed_now: list[str] = []
        left_now: list[str] = []
        for _ in range(cfg.simulation.policy_period):
            snap = sim.kinematics()
            if not len(snap):
                break
            idx = self._index(snap.names)
            if self._fast:  # the same bookkeeping, topology, commands, shield and headways, compiled
                v_cmd = self._fast_substep(idx, snap, step_stats, step_min_th)
            else:
                self._remember(idx, snap)
                topo = self._topology_of(idx, snap, followers=False)  # followers: only for the reward, below
                v_cmd, allowed = self._motion_and_shield(idx, snap, topo, step_stats)
                self._lateral(snap.names, idx, allowed, step_stats)
                # +inf (no leader) / a positive speed stays +inf
                th = topo.physical_gap / np.maximum(snap.speed, MIN_SPEED_FOR_HEADWAY)
                step_min_th[idx] = np.minimum(step_min_th[idx], th)
            sim.set_speeds(snap.names, v_cmd)
            events = sim.step(snap)
            for crash in events.crashes:
                for name in crash.names:
                    self._crash_kind[slot_of[name]] = crash.kind
                    crashed_now.append(name)
                self._crash_counter[crash.kind] += 1
            left_now += events.left
            if crashed_now and cfg.simulation.end_on_crash:
                break
        self._policy_steps += 1
        self._after_step(sim.kinematics(), [slot_of[name] for name in crashed_now])
        for name in crashed_now + left_now:
            self._alive[slot_of[name]] = False
        crashed_mask = np.zeros(n_possible, dtype=bool)
        crashed_mask[[slot_of[n] for n in crashed_now]] = True

        centre, kin = self._slot_kinematics()
        if self._fast:
            terms, local, regional = self._fast_rewards(slots, crashed_mask[slots], centre)
        else:
            terms = self._local_terms(slots, crashed_mask[slots], centre)
            local = sum(terms.values())
            regional = reward_mod.regional_average(local, self._regional_neighbours(slots))
        observations = self._observations(slots, centre, kin)
        crash_ends_it = bool(crashed_now) and cfg.simulation.end_on_crash
        episode_over = self._policy_steps >= cfg.simulation.episode_policy_steps or crash_ends_it
        self._accumulate(slots, step_stats, step_min_th, crashed_now)

        obs, rewards, terminations, truncations, infos = {}, {}, {}, {}, {}
        done = set(crashed_now) | set(left_now)
        crashed_set = set(crashed_now)
        speed, min_th = self._speed.tolist(), step_min_th.tolist()
        intervened, infeasible, aborted, refused, committed = step_stats.tolist()
        regional_l, local_l = regional.tolist(), local.tolist()
        term_lists = [(f"reward_{k}", v.tolist()) for k, v in terms.items()]
        for i, (agent, slot) in enumerate(zip(acting, slots.tolist(), strict=True)):
            obs[agent] = observations[i]
            rewards[agent] = regional_l[i]
            # a crash that ends the episode ends it for everyone: terminated, no bootstrap (the paper's env)
            terminations[agent] = terminated = agent in done or crash_ends_it
            truncations[agent] = episode_over and not terminated
            info = {
                "speed": speed[slot],
                "time_headway": min_th[slot],
                "intervened": int(intervened[slot]),
                "infeasible": int(infeasible[slot]),
                "lane_change_aborted": int(aborted[slot]),
                "lane_change_refused": int(refused[slot]),
                "lane_change_committed_despite_check": int(committed[slot]),
                "crash": self._crash_kind[slot] if agent in crashed_set else None,
                "local_reward": local_l[i],
            }
            for key, values in term_lists:
                info[key] = values[i]
            infos[agent] = info
        self.agents = [a for a in acting if not (terminations[a] or truncations[a])]
        return obs, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """Per slot (present, its kinematics or zeros), then the episode's progress; float32."""
        _, kin = self._kin_cache or self._slot_kinematics()
        n = len(self.possible_agents)
        state = np.empty(n * (1 + kin.shape[1]) + 1, np.float32)
        rows = state[:-1].reshape(n, -1)
        rows[:, 0] = self._alive
        np.multiply(kin, self._alive[:, None], out=rows[:, 1:], casting="same_kind")  # in float64, then cast
        state[-1] = self._policy_steps / self.scenario.simulation.episode_policy_steps
        return state

    def close(self) -> None:
        self.sim.close()

    # -- metrics --------------------------------------------------------------------------------------------
    def episode_metrics(self) -> dict[str, float]:
        """Summary of the episode so far (the paper's evaluation metrics plus the shield's telemetry)."""
        n = max(1, self._n_cars)
        ramp = int(self._from_ramp.sum())
        merged = int((self._from_ramp & self._merged).sum())
        return {
            "cavs": float(self._n_cars),
            "avg_speed": self._speed_sum / max(1, self._policy_steps),
            "crashed": float(self._crashes > 0),
            "crashes": float(self._crashes),
            "crashes_rear_end": float(self._crash_counter["rear-end"]),
            "crashes_side": float(self._crash_counter["side"]),
            "crashes_lane_end": float(self._crash_counter["lane-end"]),
            "min_time_headway": self._min_th,
            "shield_interventions": float(self._interventions),
            "intervention_rate": self._interventions / max(1, self._vehicle_steps),
            "infeasible_qps": float(self._infeasible),
            "lane_change_aborts": float(self._aborts),
            "lane_change_refusals": float(self._refusals),
            "lane_change_commits_despite_check": float(self._committed_despite_check),
            "solver_fallbacks": float(self._solver_fallbacks),
            "merges": float(merged),
            "merge_rate": merged / ramp if ramp else 1.0,
            "policy_steps": float(self._policy_steps),
            "vehicle_steps_per_car": self._vehicle_steps / n,
        }

    # -- internals ------------------------------------------------------------------------------------------
    def _allocate(self) -> None:
        n = len(self.possible_agents)
        self._alive = np.zeros(n, dtype=bool)
        self._from_ramp = np.zeros(n, dtype=bool)
        self._merged = np.zeros(n, dtype=bool)
        self._target_speed = np.zeros(n)
        self._target_y = np.full(n, np.nan)  # lane change requested or under way (lateral rule applies)
        self._goal_y = np.full(
            n, np.nan
        )  # lane centre SUMO steers to once started (target, or origin on abort)
        self._origin_y = np.full(n, np.nan)
        self._motion = np.zeros((4, n))  # x, y, speed, heading of every slot, one row each
        self._x, self._y, self._speed, self._heading = self._motion
        self._lane, self._length = np.zeros(n, dtype=int), np.zeros(n)
        self._headway_gap = np.full(n, np.inf)
        self._neighbours = np.full((n, 4), NONE)
        self._crash_kind: list[str | None] = [None] * n
        self._kin_cache: tuple[np.ndarray, np.ndarray] | None = None
        self._crash_counter: Counter[str] = Counter()
        self._policy_steps = 0
        self._speed_sum = 0.0
        self._min_th = math.inf
        self._interventions = self._infeasible = self._aborts = self._refusals = self._crashes = 0
        self._committed_despite_check = 0
        self._solver_fallbacks = 0
        self._vehicle_steps = 0
        self._n_cars = 0

    def _index(self, names: list[str]) -> np.ndarray:
        """Slots of ``names`` (cached while the cars stay the same: do not modify the array)."""
        cached_names, cached = self._idx_cache
        if names != cached_names:
            cached = np.array([self._slot[n] for n in names], dtype=int)
            self._idx_cache = (list(names), cached)
        return cached

    def _remember(self, idx: np.ndarray, snap) -> None:
        self._motion[:, idx] = snap.columns  # x, y, speed, heading at once
        self._lane[idx], self._length[idx] = snap.lane, snap.length
        self._merged[idx] |= snap.lane == MAIN
        goal = self._goal_y[idx]
        if not (goal == goal).any():  # nobody moving sideways (all nan): nothing can settle
            return
        settled = np.abs(snap.y - goal) < LANE_CHANGE_DONE  # False where nan
        # past the end of the acceleration lane only the main lane is left to steer to
        no_way_back = (snap.x > road.MERGE_END_X) & (goal == road.ACCEL_LANE_Y)
        self._goal_y[idx[no_way_back]] = road.MAIN_LANE_Y
        self._goal_y[idx[settled]] = np.nan
        self._target_y[idx[settled]] = np.nan

    def _x_centre(self) -> np.ndarray:
        return self._x - 0.5 * self._length * np.cos(self._heading)

    def _topology_of(self, idx: np.ndarray, snap, followers: bool = True):
        goal, target, y = self._goal_y[idx], self._target_y[idx], snap.y
        # the dead end matters to cars whose centre may still be on the acceleration lane when they reach it:
        # on it (or on the ramp), steering back to it, or changing lanes but still able to abort
        moving = goal == goal  # started (x == x is False only where x is nan)
        changing = target == target
        sees_wall = (y < ACCEL_BAND[1]) | (goal == road.ACCEL_LANE_Y)
        if changing.any():
            committed = moving.copy()
            if committed.any():
                committed[committed] = self._committed(idx[committed])
            sees_wall |= changing & ~committed
        topo = self._topology_fn(
            snap.x, y, snap.length, self._half_width, moving, self._origin_y[idx], goal, changing, target,
            sees_wall, road.MERGE_END_X, followers,
        )  # fmt: skip
        self._headway_gap[idx] = topo.physical_gap
        return topo

    def _remember_neighbours(self, idx: np.ndarray, snap, topo) -> None:
        """Neighbours for the regional reward: own-path leader and follower, and the nearest vehicles ahead and
        behind in the other lane family (main road vs ramp / acceleration lane), within perception range."""
        threshold = road.ACCEL_LANE_Y + road.LANE_WIDTH / 2
        family_main = [y > threshold for y in snap.y.tolist()]
        xs = snap.x.tolist()
        reach = self.scenario.observation.perception_range
        slots, inf = idx.tolist(), math.inf
        leaders, followers = topo.leader.tolist(), topo.follower.tolist()
        rows = []
        for i, xi in enumerate(xs):
            family = family_main[i]
            ahead = behind = NONE
            ahead_dx = behind_dx = inf
            for j, xj in enumerate(xs):
                if family_main[j] != family:
                    dx = xj - xi
                    if abs(dx) <= reach:
                        if dx > 0:
                            if dx < ahead_dx:
                                ahead_dx, ahead = dx, j
                        elif -dx < behind_dx:
                            behind_dx, behind = -dx, j
            rows.append([slots[k] if k >= 0 else NONE for k in (leaders[i], followers[i], ahead, behind)])
        self._neighbours[idx] = rows

    def _apply_actions(self, acting: list[str], actions: dict[str, int]) -> None:
        lowest, spacing = self._speed_grid
        speeds = self._target_speeds
        last = len(speeds) - 1
        for agent in acting:
            if agent not in actions:
                continue  # no action: keep the targets (as IDLE)
            action = int(actions[agent])
            if not 0 <= action < self._n_actions:
                raise ValueError(
                    f"action {actions[agent]!r} of {agent} is not in Discrete(5) ({ACTION_NAMES})"
                )
            slot = self._slot[agent]
            if action in (FASTER, SLOWER):
                # the nearest grid speed to the current speed (ties to even, as np.round), one up or down
                index = round((float(self._speed[slot]) - lowest) / spacing) + (1 if action == FASTER else -1)
                self._target_speed[slot] = speeds[min(max(index, 0), last)]
            elif action == LANE_LEFT and self._merge_possible(slot):
                self._origin_y[slot] = road.ACCEL_LANE_Y
                self._target_y[slot] = road.MAIN_LANE_Y  # starts once the lateral rule allows it
            # LANE_RIGHT: the main road may not change into the acceleration lane (reference): a no-op

    def merge_possible(self, agent: str) -> bool:
        """Whether LANE_LEFT would start a lane change now: only from the acceleration lane into the main lane."""
        return self._merge_possible(self._slot[agent])

    def _merge_possible(self, slot: int) -> bool:
        return bool(
            self._lane[slot] == ACCEL
            and math.isnan(self._goal_y[slot])
            and math.isnan(self._target_y[slot])
            and self._x[slot] < road.MERGE_END_X
        )

    def _fast_parameters(self) -> np.ndarray:
        from marl_hss_sumo.env import fast

        sh = self.scenario.shield
        return fast.parameters(
            half_width=self._half_width, wall_x=road.MERGE_END_X, band_hi=ACCEL_BAND[1],
            accel_y=road.ACCEL_LANE_Y, ramp=RAMP, speed_gain=self.scenario.motion.speed_gain,
            ll_a_min=sh.a_min, ll_a_max=sh.a_max, dt=self.dt,
            shield=None if self.shield is None else self.shield.params, min_speed=MIN_SPEED_FOR_HEADWAY,
            main=MAIN, main_y=road.MAIN_LANE_Y, settle=LANE_CHANGE_DONE,
            reach=self.scenario.observation.perception_range,
        )  # fmt: skip

    def _fast_substep(self, idx: np.ndarray, snap, counts: np.ndarray, step_min_th: np.ndarray) -> np.ndarray:
        """:meth:`_remember`, :meth:`_topology_of`, :meth:`_motion_and_shield`, :meth:`_lateral`'s decisions and
        the headway update of :meth:`step` in one compiled call (:func:`marl_hss_sumo.env.fast.substep_kernel`:
        the same float operations); then the lateral commands it decided. Returns the speed commands."""
        from marl_hss_sumo.env.fast import substep_kernel

        self._vehicle_steps += len(idx)
        v_cmd, lateral, commands = substep_kernel(
            self._fast_params, idx, snap.columns,
            np.cos(snap.heading) if self.shield is not None else snap.heading, snap.lane, snap.length,
            self._motion, self._lane, self._length, self._merged, self._goal_y, self._target_y, self._origin_y,
            self._target_speed, self._headway_gap, step_min_th, counts,
        )  # fmt: skip
        if commands:
            names = snap.names
            for i in np.flatnonzero(lateral == lateral).tolist():  # not nan
                self.sim.move_lateral(names[i], float(lateral[i]))
        return v_cmd

    def _after_step(self, final, crashed: list[int]) -> None:
        """After the substeps: remember the cars still on the road (``final``), then find everyone's neighbours for
        the regional reward among them *and* the cars that crashed in this step, at their last positions, so that a
        crash penalty reaches the neighbours' regional reward (the paper's semantics)."""
        idx = self._index(final.names) if len(final) else np.zeros(0, dtype=int)
        if len(final):
            if self._fast:
                from marl_hss_sumo.env.fast import remember_kernel

                remember_kernel(
                    self._fast_params, idx, final.columns, final.lane, final.length, self._motion, self._lane,
                    self._length, self._merged, self._goal_y, self._target_y,
                )  # fmt: skip
            else:
                self._remember(idx, final)
        where = final
        if crashed:
            gone = np.array(crashed, dtype=int)
            idx = np.concatenate([idx, gone])
            where = SimpleNamespace(
                x=np.concatenate([final.x, self._x[gone]]), y=np.concatenate([final.y, self._y[gone]]),
                length=np.concatenate([final.length, self._length[gone]]),
            )  # fmt: skip
        if not len(idx):
            return
        if self._fast:
            from marl_hss_sumo.env.fast import neighbours_kernel

            neighbours_kernel(
                self._fast_params, idx, where.x, where.y, where.length, self._goal_y, self._target_y,
                self._origin_y, self._headway_gap, self._neighbours,
            )  # fmt: skip
        else:
            self._remember_neighbours(idx, where, self._topology_of(idx, where, followers=True))

    def _fast_rewards(self, slots: np.ndarray, crashed: np.ndarray, centre_all: np.ndarray):
        """:meth:`_local_terms`, their sum and the regional average, compiled around numpy's exp and log."""
        from marl_hss_sumo.env.fast import reward_arguments_kernel, rewards_kernel

        r = self._fast_reward_params
        arguments = reward_arguments_kernel(r, slots, self._speed, centre_all, self._headway_gap)
        terms, local, regional = rewards_kernel(
            r, slots, self._speed, self._lane, ACCEL, crashed, np.exp(arguments[0]), np.log(arguments[1]),
            self._neighbours, len(self.possible_agents),
        )  # fmt: skip
        return dict(zip(reward_mod.TERMS, terms, strict=True)), local, regional

    def _motion_and_shield(self, idx: np.ndarray, snap, topo, stats) -> tuple[np.ndarray, np.ndarray]:
        sh = self.scenario.shield
        v = snap.speed
        # np.clip without its overhead (the same for these non-zero bounds)
        a_ll = np.minimum(
            np.maximum(self.scenario.motion.speed_gain * (self._target_speed[idx] - v), sh.a_min), sh.a_max
        )
        v_ll = np.maximum(0.0, v + a_ll * self.dt)
        target = self._target_y[idx]
        changing = target == target  # not nan
        self._vehicle_steps += len(idx)
        if self.shield is None:
            return v_ll, np.ones(len(idx), dtype=bool)
        n = len(idx)
        # A car can have several obstacles ahead: its leader, the dead end, and (moving sideways) the leaders
        # in the lane it left and the lane it steers to. Each extra one enters as an extra row with the same
        # ego, and the row-wise minimum of the safe speeds satisfies every constraint (exact for this
        # one-variable QP: each feasible set is an interval below a bound). The lateral rule is checked at that minimum.
        speeds, leader = v.tolist(), topo.leader.tolist()
        owner, gaps = list(range(n)), topo.leader_gap.tolist()
        lead_v = [speeds[j] if j >= 0 else 0.0 for j in leader]  # an absent vehicle's speed is 0
        if topo.any_moving:
            for extra, extra_gap in (
                (topo.origin_leader, topo.origin_leader_gap),
                (topo.goal_leader, topo.goal_leader_gap),
            ):
                for i, (j, gap) in enumerate(zip(extra.tolist(), extra_gap.tolist(), strict=True)):
                    if j >= 0 and j != leader[i]:
                        owner.append(i), gaps.append(gap), lead_v.append(speeds[j])
        for i, gap in enumerate(topo.wall_gap.tolist()):
            if gap < math.inf:
                owner.append(i), gaps.append(gap), lead_v.append(0.0)
        if changing.any():
            tl_v = [speeds[j] if j >= 0 else 0.0 for j in topo.target_lead.tolist()]
            tr_v = [speeds[j] if j >= 0 else 0.0 for j in topo.target_rear.tolist()]
        else:  # nobody changing lanes: no target-lane neighbours were searched
            tl_v = tr_v = [0.0] * n
        # SUMO advances a car along its lane by v·dt whatever its lateral motion, so only the lane's own
        # direction (the converging ramp) shortens its progress along x
        cos_heading = np.where(snap.lane == RAMP, np.cos(snap.heading), 1.0)
        per_car = np.array([v, cos_heading, topo.target_lead_gap, tl_v, topo.target_rear_gap, tr_v, v_ll])
        rows = len(owner)
        if rows > n:
            per_car = per_car[:, owner]
        lead = np.array([gaps, lead_v])
        no_lane_change = np.zeros(rows, dtype=bool)  # the lateral rule runs once, below, at the final speeds
        state = NeighbourState.trusted(
            per_car[0], per_car[1], lead[0], lead[1], per_car[2], per_car[3], per_car[4], per_car[5],
            no_lane_change, no_lane_change,
        )  # fmt: skip
        v_safe, intervened, infeasible, _, fallback = self.shield.certify_speeds(state, per_car[6], self.dt)
        self._solver_fallbacks += fallback  # Clarabel gave no answer: the closed form did (never silent)
        v_safe, intervened, infeasible = v_safe.tolist(), intervened.tolist(), infeasible.tolist()
        for r in range(n, rows):  # the row-wise minimum over each car's rows, flags or-ed
            i = owner[r]
            if v_safe[r] < v_safe[i]:
                v_safe[i] = v_safe[r]
            intervened[i] = intervened[i] or intervened[r]
            infeasible[i] = infeasible[i] or infeasible[r]
        allowed = np.ones(n, dtype=bool)
        if changing.any():  # the lateral rule at the speed the car will drive: the row-wise minimum
            primary = NeighbourState.trusted(
                per_car[0, :n], per_car[1, :n], lead[0, :n], lead[1, :n], per_car[2, :n], per_car[3, :n],
                per_car[4, :n], per_car[5, :n], changing, np.zeros(n, dtype=bool),
            )  # fmt: skip
            allowed = self.shield.lane_change_allowed(primary, np.array(v_safe[:n]), self.dt)
        slots = idx.tolist()
        for i in range(n):
            if intervened[i]:
                stats[INTERVENED, slots[i]] += 1
            if infeasible[i]:
                stats[INFEASIBLE, slots[i]] += 1
        return v_safe[:n], allowed[:n]

    def _lateral(self, names: list[str], idx: np.ndarray, allowed: np.ndarray, stats) -> None:
        """Start, continue, refuse or abort lane changes as the lateral rule says."""
        targets = self._target_y[idx]
        requested = np.flatnonzero(targets == targets)  # not nan
        if not len(requested):
            return
        slots = idx.tolist()
        for i in requested.tolist():
            slot = slots[i]
            target = self._target_y[slot]
            started = not math.isnan(self._goal_y[slot])
            if allowed[i] or (started and bool(self._committed(slot))):
                self._goal_y[slot] = target
                self.sim.move_lateral(names[i], target - self._y[slot])
                if not allowed[i]:
                    stats[COMMITTED_DESPITE_CHECK, slot] += 1
            elif started:  # the rule failed midway: back to the origin lane's centre
                # it now moves back from the lane it was entering: both lanes stay occupied until it settles
                # (its lateral momentum carries it further in first)
                self._goal_y[slot], self._origin_y[slot] = self._origin_y[slot], target
                self._target_y[slot] = np.nan
                self.sim.move_lateral(names[i], self._goal_y[slot] - self._y[slot])
                stats[ABORTED, slot] += 1
            else:  # refused before it started: nothing moved
                self._target_y[slot] = np.nan
                stats[REFUSED, slot] += 1

    def _committed(self, slots: np.ndarray | int) -> np.ndarray:
        """Lane changes that can no longer be aborted: the car's centre has crossed the lane border (SUMO has
        moved it to the target lane), as the reference's lane index flip."""
        y = self._y[slots]
        return np.abs(y - self._target_y[slots]) < np.abs(y - self._origin_y[slots])

    def _local_terms(
        self, slots: np.ndarray, crashed: np.ndarray, centre_all: np.ndarray
    ) -> dict[str, np.ndarray]:
        centre = centre_all[slots]
        return reward_mod.local_rewards(
            self.scenario.reward, self._speed[slots], centre, self._lane[slots] == ACCEL,
            self._headway_gap[slots], crashed, road.MERGE_END_X,
        )  # fmt: skip

    def _regional_neighbours(self, slots: np.ndarray) -> np.ndarray:
        """Neighbour columns re-indexed into positions of ``slots`` (-1 when not among them)."""
        position = np.full(len(self.possible_agents) + 1, NONE)
        position[slots] = np.arange(len(slots))
        return position[self._neighbours[slots]]

    def _slot_kinematics(self) -> tuple[np.ndarray, np.ndarray]:
        """(x of the centre, normalised kinematics (N, 5)) of every slot, kept for :meth:`state` until the
        cars move again."""
        centre = self._x_centre()
        kin = obs_mod.kinematics(centre, self._y, self._speed, self._heading, self.scenario.observation)
        self._kin_cache = (centre, kin)
        return centre, kin

    def _observations(self, slots: np.ndarray, centre_all: np.ndarray, kin_all: np.ndarray) -> np.ndarray:
        cfg = self.scenario.observation
        centre, y, kin = centre_all[slots], self._y[slots], kin_all[slots]
        if self._fast:
            from marl_hss_sumo.env.fast import observations_kernel

            return observations_kernel(kin, centre, y, cfg.neighbours, cfg.perception_range)
        return obs_mod.build_observations(kin, centre, y, cfg)

    def _accumulate(self, slots, stats, step_min_th, crashed_now) -> None:
        alive_before = slots
        # np.mean's own sum and division, without its overhead: the same float
        self._speed_sum += (
            float(np.add.reduce(self._speed[alive_before]) / len(alive_before)) if len(alive_before) else 0.0
        )
        self._min_th = min(
            self._min_th, float(np.minimum.reduce(step_min_th)) if len(step_min_th) else math.inf
        )
        totals = np.add.reduce(stats, axis=1).tolist()
        self._interventions += totals[INTERVENED]
        self._infeasible += totals[INFEASIBLE]
        self._aborts += totals[ABORTED]
        self._refusals += totals[REFUSED]
        self._committed_despite_check += totals[COMMITTED_DESPITE_CHECK]
        self._crashes = sum(self._crash_counter.values())


def env_from_config(scenario: dict[str, Any], shield: str = "hss") -> MergeEnv:
    """Env factory for worker processes: ``functools.partial(env_from_config, scenario.to_dict(), "hss")`` pickles
    the fully resolved scenario, so every worker builds exactly the env the run directory records."""
    return MergeEnv(Scenario.model_validate(scenario), shield=shield)


def make_env(
    scenario: str = "moderate", shield: str = "hss", overrides: tuple[str, ...] = (), **kwargs
) -> MergeEnv:
    """Picklable-friendly factory: ``functools.partial(make_env, "light", "hss", ("shield.barrier=braking",))``."""
    return MergeEnv(load_scenario(scenario, list(overrides)), shield=shield, **kwargs)


__all__ = [
    "MergeEnv",
    "make_env",
    "ACTION_NAMES",
    "LANE_LEFT",
    "IDLE",
    "LANE_RIGHT",
    "FASTER",
    "SLOWER",
    "RAMP",
]
