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
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from marl_hss_sumo.env import observation as obs_mod
from marl_hss_sumo.env import reward as reward_mod
from marl_hss_sumo.env.topology import NONE, compute_topology
from marl_hss_sumo.scenario import Scenario, draw_spawns, load_scenario
from marl_hss_sumo.shield.params import ShieldParams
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
        self.shield = HybridSafetyShield(ShieldParams(**cfg.shield.model_dump())) if shield == "hss" else None
        self.sim = Simulation(cfg, backend=backend, gui=gui)
        self._target_speeds = np.asarray(cfg.motion.target_speeds, dtype=float)
        self._seed_rng = np.random.default_rng(seed)
        self._half_width = cfg.vehicle.width / 2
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
        slots = np.arange(len(spawns))
        self._alive[slots] = True
        self._from_ramp[slots] = [s.on_ramp for s in spawns]
        self._target_speed[slots] = self._target_speeds[self.scenario.motion.initial_target_speed_index]
        self._remember(slots, snap)
        self._policy_steps = 0
        self.seed_used = seed
        observations = self._observations(slots)
        return {a: observations[i] for i, a in enumerate(self.agents)}, {a: {} for a in self.agents}

    def step(self, actions: dict[str, int]):
        cfg = self.scenario
        acting = [a for a in self.agents]
        slots = np.array([self._slot[a] for a in acting], dtype=int)
        self._apply_actions(acting, actions)
        step_stats = {
            name: np.zeros(len(self.possible_agents))
            for name in ("intervened", "infeasible", "aborted", "refused")
        }
        step_min_th = np.full(len(self.possible_agents), np.inf)
        crashed_now: list[str] = []
        left_now: list[str] = []
        for _ in range(cfg.simulation.policy_period):
            snap = self.sim.snapshot()
            if not len(snap):
                break
            idx = np.array([self._slot[n] for n in snap.names], dtype=int)
            self._remember(idx, snap)
            topo = self._topology_of(idx)
            v_cmd, allowed = self._motion_and_shield(idx, topo, step_stats)
            self._lateral(snap.names, idx, allowed, step_stats)
            self.sim.set_speeds(snap.names, v_cmd)
            th = np.where(
                np.isfinite(topo.physical_gap),
                topo.physical_gap / np.maximum(snap.speed, MIN_SPEED_FOR_HEADWAY),
                np.inf,
            )
            step_min_th[idx] = np.minimum(step_min_th[idx], th)
            events = self.sim.step(snap)
            for crash in events.crashes:
                for name in crash.names:
                    self._crash_kind[self._slot[name]] = crash.kind
                    crashed_now.append(name)
                self._crash_counter[crash.kind] += 1
            left_now += events.left
            if crashed_now and cfg.simulation.end_on_crash:
                break
        self._policy_steps += 1
        final = self.sim.snapshot()
        if len(final):
            fidx = np.array([self._slot[n] for n in final.names], dtype=int)
            self._remember(fidx, final)
            self._remember_neighbours(fidx, self._topology_of(fidx))
        for name in crashed_now + left_now:
            self._alive[self._slot[name]] = False
        crashed_mask = np.zeros(len(self.possible_agents), dtype=bool)
        crashed_mask[[self._slot[n] for n in crashed_now]] = True

        terms = self._local_terms(slots, crashed_mask[slots])
        local = sum(terms.values())
        regional = reward_mod.regional_average(local, self._regional_neighbours(slots))
        observations = self._observations(slots)
        episode_over = self._policy_steps >= cfg.simulation.episode_policy_steps or (
            bool(crashed_now) and cfg.simulation.end_on_crash
        )
        self._accumulate(slots, step_stats, step_min_th, crashed_now)

        obs, rewards, terminations, truncations, infos = {}, {}, {}, {}, {}
        for i, agent in enumerate(acting):
            slot = slots[i]
            obs[agent] = observations[i]
            rewards[agent] = float(regional[i])
            terminations[agent] = agent in crashed_now or agent in left_now
            truncations[agent] = episode_over and not terminations[agent]
            infos[agent] = {
                "speed": float(self._speed[slot]),
                "time_headway": float(step_min_th[slot]),
                "intervened": int(step_stats["intervened"][slot]),
                "infeasible": int(step_stats["infeasible"][slot]),
                "lane_change_aborted": int(step_stats["aborted"][slot]),
                "lane_change_refused": int(step_stats["refused"][slot]),
                "crash": self._crash_kind[slot] if agent in crashed_now else None,
                "local_reward": float(local[i]),
                **{f"reward_{k}": float(v[i]) for k, v in terms.items()},
            }
        self.agents = [a for a in acting if not (terminations[a] or truncations[a])]
        return obs, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        kin = obs_mod.kinematics(
            self._x_centre(), self._y, self._speed, self._heading, self.scenario.observation
        )
        present = self._alive.astype(np.float32)[:, None]
        rows = np.concatenate([present, kin * present], axis=1).astype(np.float32)
        progress = self._policy_steps / self.scenario.simulation.episode_policy_steps
        return np.concatenate([rows.ravel(), [progress]]).astype(np.float32)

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
        self._x, self._y, self._speed, self._vlat = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
        self._heading, self._lane, self._length = np.zeros(n), np.zeros(n, dtype=int), np.zeros(n)
        self._headway_gap = np.full(n, np.inf)
        self._neighbours = np.full((n, 4), NONE)
        self._crash_kind: list[str | None] = [None] * n
        self._crash_counter: Counter[str] = Counter()
        self._policy_steps = 0
        self._speed_sum = 0.0
        self._min_th = math.inf
        self._interventions = self._infeasible = self._aborts = self._refusals = self._crashes = 0
        self._vehicle_steps = 0
        self._n_cars = 0

    def _remember(self, idx: np.ndarray, snap) -> None:
        self._x[idx], self._y[idx], self._speed[idx], self._vlat[idx] = (
            snap.x,
            snap.y,
            snap.speed,
            snap.lateral_speed,
        )
        self._heading[idx], self._lane[idx], self._length[idx] = snap.heading, snap.lane, snap.length
        self._merged[idx] |= snap.lane == MAIN
        self._n_cars = max(self._n_cars, int(self._alive.sum()))
        settled = np.abs(snap.y - self._goal_y[idx]) < LANE_CHANGE_DONE  # False where nan
        # past the end of the acceleration lane only the main lane is left to steer to
        no_way_back = (snap.x > road.MERGE_END_X) & (self._goal_y[idx] == road.ACCEL_LANE_Y)
        self._goal_y[idx[no_way_back]] = road.MAIN_LANE_Y
        self._goal_y[idx[settled]] = np.nan
        self._target_y[idx[settled]] = np.nan

    def _x_centre(self) -> np.ndarray:
        return self._x - 0.5 * self._length * np.cos(self._heading)

    def _topology_of(self, idx: np.ndarray):
        goal, target = self._goal_y[idx], self._target_y[idx]
        # the dead end matters to cars whose centre may still be on the acceleration lane when they reach it:
        # on it (or on the ramp), steering back to it, or changing lanes but still able to abort
        committed = goal == goal  # started (x == x is False only where x is nan)
        committed[committed] = self._committed(idx[committed])
        sees_wall = (
            (self._y[idx] < ACCEL_BAND[1]) | (goal == road.ACCEL_LANE_Y) | ((target == target) & ~committed)
        )
        topo = compute_topology(
            self._x[idx], self._y[idx], self._length[idx], self._half_width, goal == goal, self._origin_y[idx], goal,
            target == target, target, sees_wall, road.MERGE_END_X,
        )  # fmt: skip
        self._headway_gap[idx] = topo.physical_gap
        return topo

    def _remember_neighbours(self, idx: np.ndarray, topo) -> None:
        """Neighbours for the regional reward: own-path leader and follower, and the nearest vehicles ahead and
        behind in the other lane family (main road vs ramp / acceleration lane), within perception range."""
        family_main = self._y[idx] > road.ACCEL_LANE_Y + road.LANE_WIDTH / 2
        dx = self._x[idx][None, :] - self._x[idx][:, None]
        other = (family_main[:, None] != family_main[None, :]) & (
            np.abs(dx) <= self.scenario.observation.perception_range
        )
        rows = np.arange(len(idx))
        columns = [topo.leader, topo.follower]
        for masked in (np.where(other & (dx > 0), dx, np.inf), np.where(other & (dx <= 0), -dx, np.inf)):
            j = masked.argmin(axis=1)
            columns.append(np.where(masked[rows, j] < np.inf, j, NONE))
        local = np.column_stack(columns)
        self._neighbours[idx] = np.where(local >= 0, idx[np.maximum(local, 0)], NONE)

    def _apply_actions(self, acting: list[str], actions: dict[str, int]) -> None:
        for agent in acting:
            if agent not in actions:
                continue  # no action: keep the targets (as IDLE)
            action = int(actions[agent])
            if not self._act_space.contains(action):
                raise ValueError(
                    f"action {actions[agent]!r} of {agent} is not in Discrete(5) ({ACTION_NAMES})"
                )
            slot = self._slot[agent]
            if action in (FASTER, SLOWER):
                speeds = self._target_speeds
                step = (speeds[-1] - speeds[0]) / (len(speeds) - 1)
                index = int(np.round((self._speed[slot] - speeds[0]) / step)) + (
                    1 if action == FASTER else -1
                )
                self._target_speed[slot] = speeds[int(np.clip(index, 0, len(speeds) - 1))]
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
            and np.isnan(self._goal_y[slot])
            and np.isnan(self._target_y[slot])
            and self._x[slot] < road.MERGE_END_X
        )

    def _motion_and_shield(self, idx: np.ndarray, topo, stats) -> tuple[np.ndarray, np.ndarray]:
        sh = self.scenario.shield
        v = self._speed[idx]
        a_ll = np.clip(self.scenario.motion.speed_gain * (self._target_speed[idx] - v), sh.a_min, sh.a_max)
        v_ll = np.maximum(0.0, v + a_ll * self.dt)
        changing = ~np.isnan(self._target_y[idx])
        self._vehicle_steps += len(idx)
        if self.shield is None:
            return v_ll, np.ones(len(idx), dtype=bool)
        n = len(idx)

        def speed_of(leader: np.ndarray) -> np.ndarray:
            return np.where(leader >= 0, v[np.maximum(leader, 0)], 0.0)

        # A car can have several obstacles ahead: its leader, the dead end, and (moving sideways) the leaders
        # in the lane it left and the lane it steers to. Each extra one enters as an extra row with the same
        # ego, and the row-wise minimum of the safe speeds satisfies every constraint (exact for this
        # one-variable QP: each feasible set is an interval below a bound). The lateral rule uses primary rows.
        rows = [(np.arange(n), topo.leader_gap, speed_of(topo.leader))]
        for extra, gap in (
            (topo.origin_leader, topo.origin_leader_gap),
            (topo.goal_leader, topo.goal_leader_gap),
        ):
            which = np.flatnonzero((extra >= 0) & (extra != topo.leader))
            rows.append((which, gap[which], speed_of(extra)[which]))
        walls = np.flatnonzero(np.isfinite(topo.wall_gap))
        rows.append((walls, topo.wall_gap[walls], np.zeros(len(walls))))
        owner = np.concatenate([r[0] for r in rows])
        state = NeighbourState(
            v=v[owner],
            # SUMO advances a car along its lane by v·dt whatever its lateral motion, so only the lane's own
            # direction (the converging ramp) shortens its progress along x
            cos_heading=np.where(self._lane[idx] == RAMP, np.cos(self._heading[idx]), 1.0)[owner],
            lead_gap=np.concatenate([r[1] for r in rows]),
            lead_v=np.concatenate([r[2] for r in rows]),
            tl_gap=topo.target_lead_gap[owner],
            tl_v=speed_of(topo.target_lead)[owner],
            tr_gap=topo.target_rear_gap[owner],
            tr_v=speed_of(topo.target_rear)[owner],
            lane_change=np.concatenate([changing, np.zeros(len(owner) - n, dtype=bool)]),
        )
        full = self.shield.certify(state, v_ll[owner], self.dt)
        v_safe, intervened, infeasible = (
            full.v_safe[:n].copy(),
            full.intervened[:n].copy(),
            full.infeasible[:n].copy(),
        )
        if len(owner) > n:
            extra = owner[n:]
            np.minimum.at(v_safe, extra, full.v_safe[n:])
            np.logical_or.at(intervened, extra, full.intervened[n:])
            np.logical_or.at(infeasible, extra, full.infeasible[n:])
        stats["intervened"][idx] += intervened
        stats["infeasible"][idx] += infeasible
        return v_safe, np.asarray(full.lc_allowed[:n], dtype=bool)

    def _lateral(self, names: list[str], idx: np.ndarray, allowed: np.ndarray, stats) -> None:
        """Start, continue, refuse or abort lane changes as the lateral rule says."""
        for i, slot in enumerate(idx):
            target = self._target_y[slot]
            if np.isnan(target):
                continue
            started = not np.isnan(self._goal_y[slot])
            if allowed[i] or (started and self._committed(np.array([slot]))[0]):
                self._goal_y[slot] = target
                self.sim.move_lateral(names[i], target - self._y[slot])
            elif started:  # the rule failed midway: back to the origin lane's centre
                self._goal_y[slot] = self._origin_y[slot]
                self._target_y[slot] = np.nan
                self.sim.move_lateral(names[i], self._origin_y[slot] - self._y[slot])
                stats["aborted"][slot] += 1
            else:  # refused before it started: nothing moved
                self._target_y[slot] = np.nan
                stats["refused"][slot] += 1

    def _committed(self, slots: np.ndarray) -> np.ndarray:
        """Lane changes that can no longer be aborted: the car's centre has crossed the lane border (SUMO has
        moved it to the target lane), as the reference's lane index flip."""
        y = self._y[slots]
        return np.abs(y - self._target_y[slots]) < np.abs(y - self._origin_y[slots])

    def _local_terms(self, slots: np.ndarray, crashed: np.ndarray) -> dict[str, np.ndarray]:
        centre = self._x_centre()[slots]
        return reward_mod.local_rewards(
            self.scenario.reward, self._speed[slots], centre, self._lane[slots] == ACCEL,
            self._headway_gap[slots], crashed, road.MERGE_END_X,
        )  # fmt: skip

    def _regional_neighbours(self, slots: np.ndarray) -> np.ndarray:
        """Neighbour columns re-indexed into positions of ``slots`` (-1 when not among them)."""
        position = np.full(len(self.possible_agents) + 1, NONE)
        position[slots] = np.arange(len(slots))
        return position[self._neighbours[slots]]

    def _observations(self, slots: np.ndarray) -> np.ndarray:
        cfg = self.scenario.observation
        centre = self._x_centre()[slots]
        kin = obs_mod.kinematics(centre, self._y[slots], self._speed[slots], self._heading[slots], cfg)
        return obs_mod.build_observations(kin, centre, self._y[slots], cfg)

    def _accumulate(self, slots, stats, step_min_th, crashed_now) -> None:
        alive_before = slots
        self._speed_sum += float(self._speed[alive_before].mean()) if len(alive_before) else 0.0
        self._min_th = min(self._min_th, float(step_min_th.min()) if len(step_min_th) else math.inf)
        self._interventions += int(stats["intervened"].sum())
        self._infeasible += int(stats["infeasible"].sum())
        self._aborts += int(stats["aborted"].sum())
        self._refusals += int(stats["refused"].sum())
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
