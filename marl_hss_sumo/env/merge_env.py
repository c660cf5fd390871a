"""The co-simulation as a PettingZoo ParallelEnv.

One ``step()`` is one policy step (``policy_period`` SUMO steps), in named stages:

    _apply_actions → _simulate (per SUMO step: read → neighbours → motion → shield → decide → actuate → SUMO)
    → _after_step (regional neighbours) → _observe → _rewards → _done → _infos

With ``shield="hss"`` the Hybrid Safety Shield certifies the motion layer's commands; with ``shield="none"``
(the unsafe-MARL baseline) they go to SUMO unfiltered. The physics is :mod:`marl_hss_sumo.env.kernels`, the
shield :func:`marl_hss_sumo.shield.barriers.certify_rows`: each written once.
"""

from __future__ import annotations

import functools
import math
import warnings
from collections import Counter
from pathlib import Path
from typing import Any, get_args

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from marl_hss_sumo.env import kernels
from marl_hss_sumo.env import observation as obs_mod
from marl_hss_sumo.env.kernels import CAR, COUNTS, LANE_CHANGE, NONE, REWARD, ROAD
from marl_hss_sumo.jit import record
from marl_hss_sumo.scenario import RewardConfig, Scenario, ShieldMode, draw_spawns, load_scenario
from marl_hss_sumo.shield.barriers import RESULT, certify_rows
from marl_hss_sumo.shield.barriers import constants as shield_constants
from marl_hss_sumo.shield.shield import HybridSafetyShield
from marl_hss_sumo.sumo import network as road
from marl_hss_sumo.sumo.simulation import ACCEL, MAIN, RAMP, Simulation

LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(5)
ACTION_NAMES = ("lane_left", "idle", "lane_right", "faster", "slower")
TERMS = ("collision", "high_speed", "headway", "merging_lane")  # the reward's terms, in summation order
LANE_CHANGE_DONE = 0.05  # [m] within this of the target lane centre a lane change is complete
MIN_SPEED_FOR_HEADWAY = 0.1  # [m/s] time headway = gap / max(v, this)
MIN_GAP_FOR_LOG = 0.1  # [m] the headway log is undefined at contact; clamp so the cost stays finite


class MergeEnv(ParallelEnv):
    """MARL-HSS at the 1420 m on-ramp. ``possible_agents`` is a fixed pool as large as the scenario's largest
    CAV count; each episode's CAVs are its first ``agents``. Crashed or departed agents are removed for good."""

    metadata = {
        "name": "marl_hss_sumo_merge_v0",
        "render_modes": ["human", "rgb_array"],
        "is_parallelizable": True,
    }

    def __init__(
        self,
        scenario: Scenario | str = "moderate",
        shield: ShieldMode = "hss",
        seed: int | None = None,
        *,
        backend: str | None = None,
        gui: bool = False,
        render_mode: str | None = None,
        follow: str | None = None,
    ) -> None:
        """``render_mode``: ``"human"``, live sumo-gui playing at real time, following the CAV ``follow`` (default:
        the first) with the cars coloured by their state (:data:`~marl_hss_sumo.render.STATE_COLOURS`);
        ``"rgb_array"``, :meth:`render` returns top-down frames (no display needed). ``gui=True``: sumo-gui
        without either (it waits for Play)."""
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}"
            )
        if shield not in get_args(ShieldMode):
            raise ValueError(f"shield must be one of {', '.join(get_args(ShieldMode))}, got {shield!r}")
        self.scenario = cfg = load_scenario(scenario) if isinstance(scenario, str) else scenario
        self.shield_mode = shield
        self.possible_agents = [f"cav_{i}" for i in range(cfg.traffic.max_cavs)]
        self.agents: list[str] = []
        self._slot = {name: i for i, name in enumerate(self.possible_agents)}
        self._obs_space = obs_mod.observation_space(cfg.observation)
        self._act_space = spaces.Discrete(len(ACTION_NAMES))
        self.state_space = obs_mod.state_space(cfg.observation, len(self.possible_agents))
        self.shield = HybridSafetyShield(cfg.shield) if shield == "hss" else None
        self._solve = self.shield.solve if self.shield and cfg.shield.solver != "closed_form" else None
        self.render_mode, self.follow = render_mode, follow
        live = (
            render_mode == "human"
        )  # sumo-gui that runs at once (render() paces it) and closes with the env
        live_args = ["--start", "--quit-on-end"] if live else []
        self.sim = Simulation(cfg, backend=backend, gui=gui or live, extra_args=live_args)
        self.metadata = {
            **self.metadata,
            "render_fps": 1.0 / (cfg.step_length * cfg.simulation.policy_period),
        }
        self._viewer = None  # frames, the live view and recordings (marl_hss_sumo.render), made on first use
        self._target_speeds = np.asarray(cfg.motion.target_speeds, dtype=float)
        self._seed_rng = np.random.default_rng(seed)
        self._reward = reward_constants(cfg.reward)
        self._idx_cache: tuple[list[str], np.ndarray] = ([], np.zeros(0, dtype=np.int64))
        self._allocate()

    # -- PettingZoo API --------------------------------------------------------------------------------------
    @functools.cache  # noqa: B019 - spaces must be the same object on every call
    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Discrete:
        return self._act_space

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        """``options``: ``spawns`` (a list of :class:`~marl_hss_sumo.scenario.Spawn`, instead of drawing them),
        ``fcd_file`` (write SUMO's floating car data there, for ``sumo-gui`` replay), ``video_file`` (.gif or .mp4
        of the top-down frames) and ``telemetry_file`` (CSV: every agent's position, speed, time headway and
        shield events per policy step), the last two written when the episode ends. Other keys are ignored, with
        a warning (PettingZoo's API test passes some)."""
        options = dict(options or {})
        unknown = set(options) - {"spawns", "fcd_file", "video_file", "telemetry_file"}
        if unknown:
            warnings.warn(f"reset: ignoring unknown option(s) {', '.join(sorted(unknown))}", stacklevel=2)
        if seed is None:
            seed = int(self._seed_rng.integers(0, 2**31 - 1))
        if self._viewer is not None:
            self._viewer.finish_recording()  # an episode cut short still leaves its files
        self._allocate()
        spawns = options.get("spawns") or draw_spawns(self.scenario.traffic, seed)
        if len(spawns) > len(self.possible_agents):
            raise ValueError(
                f"{len(spawns)} spawns but the scenario allows at most {len(self.possible_agents)} CAVs"
            )
        self.agents = self.possible_agents[: len(spawns)]
        fcd = options.get("fcd_file")
        snap = self.sim.reset(list(zip(self.agents, spawns, strict=True)), seed, Path(fcd) if fcd else None)
        self.dt = dt = self.sim.dt
        self._shield_constants = shield_constants(
            self.scenario.shield, dt
        )  # unshielded too: the kernel's argument
        self.road_constants = road_constants(self.scenario, dt)
        motion = self.scenario.motion
        slots = np.arange(len(spawns))
        cars = self._cars
        cars["alive"][slots] = True
        cars["from_ramp"][slots] = [s.on_ramp for s in spawns]
        cars["target_speed"][slots] = self._target_speeds[motion.initial_target_speed_index]
        kernels.remember(
            self.road_constants, cars, self._lane_changes, slots, snap.columns, snap.lane, snap.length
        )
        self._n_cars = len(spawns)  # the most cars alive at once: cars only leave during an episode
        observations = self._observe(slots)
        if options.get("video_file") or options.get("telemetry_file"):
            self._view().start_recording(options.get("video_file"), options.get("telemetry_file"))
        self._after_view_step()
        return {a: observations[i] for i, a in enumerate(self.agents)}, {a: {} for a in self.agents}

    def step(self, actions: dict[str, int]):
        acting = list(self.agents)
        slots = np.array([self._slot[a] for a in acting], dtype=np.int64)
        self._apply_actions(acting, actions)
        counts = self._no_counts.copy()
        self._kinematics_cache = None  # the cars move
        crashed, left = self._simulate(counts)
        self._policy_steps += 1
        self._after_step(crashed)
        if crashed or left:
            self._cars["alive"][[self._slot[n] for n in crashed + left]] = False
        observations = self._observe(slots)
        crashed_mask = (
            np.array([a in crashed for a in acting], dtype=bool) if crashed else np.zeros(len(acting), bool)
        )
        terms, local, regional = self._rewards(slots, crashed_mask)
        terminations, truncations = self._done(acting, crashed, left)
        rows = kernels.count_rows(counts, slots)
        infos = self._infos(acting, slots, rows, crashed, terms, local)
        self._accumulate(slots, rows)
        self._last_step = (counts, crashed)
        self.agents = [a for a in acting if not (terminations[a] or truncations[a])]
        self._after_view_step()
        obs = {agent: observations[i] for i, agent in enumerate(acting)}
        rewards = dict(zip(acting, regional.tolist(), strict=True))
        return obs, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """Per slot (present, its kinematics or zeros), then the episode's progress; float32."""
        kin = self._kinematics()[1]
        n, alive = len(self.possible_agents), self._cars["alive"]
        state = np.empty(n * (1 + kin.shape[1]) + 1, np.float32)
        rows = state[:-1].reshape(n, -1)
        rows[:, 0] = alive
        np.multiply(kin, alive[:, None], out=rows[:, 1:], casting="same_kind")  # in float64, then cast
        state[-1] = self._policy_steps / self.scenario.simulation.episode_policy_steps
        return state

    def close(self) -> None:
        if self._viewer is not None:
            self._viewer.finish_recording()
        self.sim.close()

    def render(self) -> np.ndarray | None:
        """``rgb_array``: the current frame (H×W×3 uint8). ``human``: colour the cars in sumo-gui and follow one
        (:class:`marl_hss_sumo.render.Viewer`)."""
        if self.render_mode == "rgb_array":
            return self._view().frame()
        if self.render_mode == "human":
            self._view().show_live()
        return None

    def frame_state(self):
        """What the renderers show now (:meth:`marl_hss_sumo.render.Viewer.frame_state`)."""
        return self._view().frame_state()

    def _view(self):
        if self._viewer is None:
            from marl_hss_sumo.render import Viewer

            self._viewer = Viewer(self)
        return self._viewer

    def _after_view_step(self) -> None:
        """The views' part of a reset or step: record it if asked, show it live in ``human`` mode."""
        if self._viewer is not None:
            self._viewer.record_step()
        if self.render_mode == "human":
            self.render()

    def merge_possible(self, agent: str) -> bool:
        """Whether LANE_LEFT would request a lane change now: only from the acceleration lane into the main lane,
        and none requested yet. A car returning from an aborted change may ask again at once (the reference
        re-targets at the next policy step); the lateral rule decides, as for any request."""
        slot, cars = self._slot[agent], self._cars
        return bool(
            cars["lane"][slot] == ACCEL
            and cars["x"][slot] < road.MERGE_END_X
            and math.isnan(self._lane_changes["target"][slot])
        )

    # -- metrics --------------------------------------------------------------------------------------------
    def episode_metrics(self) -> dict[str, float]:
        """Summary of the episode so far (the paper's evaluation metrics plus the shield's telemetry)."""
        n, totals, cars = max(1, self._n_cars), self._totals, self._cars
        ramp = int(cars["from_ramp"].sum())
        merged = int((cars["from_ramp"] & cars["merged"]).sum())
        crashes = sum(self._crash_counter.values())
        return {
            "cavs": float(self._n_cars),
            "avg_speed": self._speed_sum / max(1, self._policy_steps),
            "crashed": float(crashes > 0),
            "crashes": float(crashes),
            "crashes_rear_end": float(self._crash_counter["rear-end"]),
            "crashes_side": float(self._crash_counter["side"]),
            "crashes_lane_end": float(self._crash_counter["lane-end"]),
            "min_time_headway": self._min_th,
            "shield_interventions": float(totals["intervened"]),
            "intervention_rate": totals["intervened"] / max(1, self._vehicle_steps),
            "infeasible_qps": float(totals["infeasible"]),
            "lane_change_aborts": float(totals["aborted"]),
            "lane_change_refusals": float(totals["refused"]),
            "lane_change_commits_despite_check": float(totals["committed_despite_check"]),
            "solver_fallbacks": float(self._solver_fallbacks),
            "merges": float(merged),
            "merge_rate": merged / ramp if ramp else 1.0,
            "policy_steps": float(self._policy_steps),
            "vehicle_steps_per_car": self._vehicle_steps / n,
        }

    # -- stages ---------------------------------------------------------------------------------------------
    def _apply_actions(self, acting: list[str], actions: dict[str, int]) -> None:
        """Behavioural targets: a target speed one grid step up or down, or a lane change requested (it starts
        once the lateral rule allows it). LANE_RIGHT is a no-op: the main road may not change into the
        acceleration lane (reference). A missing action keeps the targets (as IDLE)."""
        speeds, speed_now, target_speed = self._target_speeds, self._cars["speed"], self._cars["target_speed"]
        lowest, spacing, last = (
            float(speeds[0]),
            float((speeds[-1] - speeds[0]) / (len(speeds) - 1)),
            len(speeds) - 1,
        )
        for agent in acting:
            if agent not in actions:
                continue
            action = int(actions[agent])
            if not 0 <= action < len(ACTION_NAMES):
                raise ValueError(
                    f"action {actions[agent]!r} of {agent} is not in Discrete(5) ({ACTION_NAMES})"
                )
            slot = self._slot[agent]
            if action in (FASTER, SLOWER):
                # the nearest grid speed to the current speed (ties to even, as np.round), one up or down
                index = round((float(speed_now[slot]) - lowest) / spacing) + (1 if action == FASTER else -1)
                target_speed[slot] = speeds[min(max(index, 0), last)]
            elif action == LANE_LEFT and self.merge_possible(agent):
                changes = self._lane_changes
                # steering back after an abort: resume towards the main lane, both lanes still occupied; the
                # lateral rule confirms or aborts it again in the very next SUMO step, before anything is actuated
                if not math.isnan(changes["goal"][slot]):
                    changes["goal"][slot] = road.MAIN_LANE_Y
                changes["target"][slot], changes["origin"][slot] = road.MAIN_LANE_Y, road.ACCEL_LANE_Y

    def _simulate(self, counts: np.ndarray) -> tuple[list[str], list[str]]:
        """The policy step's SUMO steps; each: read the cars, certify their commands, actuate, advance SUMO.
        Stops early when a crash ends the episode. Returns the names that crashed and that left the road."""
        sim, crashed, left = self.sim, [], []
        for _ in range(self.scenario.simulation.policy_period):
            snap = sim.kinematics()
            if not len(snap):
                break
            idx = self._index(snap.names)
            self._vehicle_steps += len(idx)
            cos_heading = np.cos(snap.heading)
            if self._solve is None:  # closed form or unshielded: one compiled call
                commands = kernels.substep(
                    self.road_constants, self._shield_constants, self.shield is not None, self._cars,
                    self._lane_changes, counts, idx, snap.columns, snap.lane, snap.length, cos_heading,
                )  # fmt: skip
            else:  # the same kernels, with the solver between them
                rows = kernels.prepare(
                    self.road_constants, self._cars, self._lane_changes, counts, idx, snap.columns, snap.lane,
                    snap.length, cos_heading,
                )  # fmt: skip
                solved, fallback = self._solve(self._shield_constants, *rows[:6])
                self._solver_fallbacks += (
                    fallback  # Clarabel gave no answer: the closed form did (never silent)
                )
                result = np.empty(len(idx), RESULT)
                certify_rows(self._shield_constants, *rows, solved, result)
                commands = kernels.decide(self._cars, self._lane_changes, counts, idx, result)
            self._actuate(snap.names, *commands)
            events = sim.step(snap)
            for crash in events.crashes:
                crashed += crash.names
                self._crash_counter[crash.kind] += 1
                for name in crash.names:
                    self._crash_kind[self._slot[name]] = crash.kind
            left += events.left
            if crashed and self.scenario.simulation.end_on_crash:
                break
        return crashed, left

    def _actuate(self, names: list[str], v_cmd: np.ndarray, lateral: np.ndarray, sideways: int) -> None:
        """The one place commands reach SUMO: every car's speed, and the ``sideways`` moves decided."""
        self.sim.set_speeds(names, v_cmd)
        if sideways:
            for i in np.flatnonzero(lateral == lateral).tolist():  # not nan
                self.sim.move_lateral(names[i], float(lateral[i]))

    def _after_step(self, crashed: list[str]) -> None:
        """Remember the cars still on the road, then find everyone's regional neighbours among them *and* the
        cars that crashed in this step, at their last positions, so that a crash penalty reaches the
        neighbours' regional reward (the paper's semantics)."""
        final = self.sim.kinematics()
        idx = self._index(final.names) if len(final) else np.zeros(0, dtype=np.int64)
        kernels.remember(
            self.road_constants, self._cars, self._lane_changes, idx, final.columns, final.lane, final.length
        )
        if crashed:
            idx = np.concatenate([idx, np.array([self._slot[n] for n in crashed], dtype=np.int64)])
        kernels.regional_neighbours(self.road_constants, self._cars, self._lane_changes, idx)

    def _observe(self, slots: np.ndarray) -> np.ndarray:
        centre, kin = self._kinematics()
        cfg = self.scenario.observation
        return kernels.observations(
            kin[slots], centre[slots], self._cars["y"][slots], cfg.neighbours, cfg.perception_range
        )

    def _rewards(
        self, slots: np.ndarray, crashed: np.ndarray
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        terms, local, regional = kernels.rewards(
            self._reward, self.road_constants, self._cars, slots, crashed, self._kinematics()[0]
        )
        return dict(zip(TERMS, terms, strict=True)), local, regional

    def _done(
        self, acting: list[str], crashed: list[str], left: list[str]
    ) -> tuple[dict[str, bool], dict[str, bool]]:
        """A crash that ends the episode ends it for everyone: terminated, no bootstrap (the paper's env). A car
        that crashed or left is terminated; the rest are truncated at the time limit."""
        crash_ends_it = bool(crashed) and self.scenario.simulation.end_on_crash
        over = self._policy_steps >= self.scenario.simulation.episode_policy_steps or crash_ends_it
        gone = set(crashed) | set(left)
        terminations = {a: a in gone or crash_ends_it for a in acting}
        return terminations, {a: over and not terminations[a] for a in acting}

    def _infos(self, acting, slots, counts, crashed, terms, local) -> dict[str, dict[str, Any]]:
        speed = self._cars["speed"][slots].tolist()
        row = dict(zip(kernels.COUNT_ROWS, counts.tolist(), strict=True))
        term_lists = {f"reward_{key}": values.tolist() for key, values in terms.items()}
        infos = {}
        for i, agent in enumerate(acting):
            info = {
                "speed": speed[i],
                "time_headway": row["min_th"][i],
                "intervened": int(row["intervened"][i]),
                "infeasible": int(row["infeasible"][i]),
                "lane_change_aborted": int(row["aborted"][i]),
                "lane_change_refused": int(row["refused"][i]),
                "lane_change_committed_despite_check": int(row["committed_despite_check"][i]),
                "crash": self._crash_kind[slots[i]] if agent in crashed else None,
                "local_reward": float(local[i]),
            }
            infos[agent] = info | {key: values[i] for key, values in term_lists.items()}
        return infos

    # -- bookkeeping ----------------------------------------------------------------------------------------
    def _allocate(self) -> None:
        n = len(self.possible_agents)
        self._cars = np.zeros(n, CAR)
        self._cars["headway_gap"] = np.inf
        for neighbour in ("leader", "follower", "ahead", "behind"):
            self._cars[neighbour] = NONE
        self._lane_changes = np.full(n, np.nan, LANE_CHANGE)
        self._crash_kind: list[str | None] = [None] * n
        self._crash_counter: Counter[str] = Counter()
        self._totals = dict.fromkeys(COUNTS.names[:-1], 0)
        self._policy_steps = self._vehicle_steps = self._solver_fallbacks = self._n_cars = 0
        self._speed_sum, self._min_th = 0.0, math.inf
        self._kinematics_cache: tuple[np.ndarray, np.ndarray] | None = None
        self._no_counts = np.zeros(n, COUNTS)  # a policy step's counters before it starts
        self._no_counts["min_th"] = np.inf
        self._last_step: tuple[np.ndarray, list[str]] = (self._no_counts, [])

    def _index(self, names: list[str]) -> np.ndarray:
        """Slots of ``names`` (cached while the cars stay the same: do not modify the array)."""
        cached_names, cached = self._idx_cache
        if names != cached_names:
            cached = np.array([self._slot[n] for n in names], dtype=np.int64)
            self._idx_cache = (list(names), cached)
        return cached

    def _kinematics(self) -> tuple[np.ndarray, np.ndarray]:
        """(x of each slot's centre, normalised kinematics (N, 5)) of every slot, kept until the cars move."""
        if self._kinematics_cache is None:
            cars, config = self._cars, self.scenario.observation
            centre = cars["x"] - 0.5 * cars["length"] * np.cos(cars["heading"])
            kin = obs_mod.kinematics(centre, cars["y"], cars["speed"], cars["heading"], config)
            self._kinematics_cache = (centre, kin)
        return self._kinematics_cache

    def _accumulate(self, slots: np.ndarray, counts: np.ndarray) -> None:
        """Episode totals from the policy step's :func:`kernels.count_rows` of the cars that acted (the only ones
        with counts)."""
        # np.mean's own sum and division, without its overhead: the same float
        speeds = self._cars["speed"][slots]
        self._speed_sum += float(np.add.reduce(speeds) / len(speeds)) if len(speeds) else 0.0
        if len(slots):
            self._min_th = min(
                self._min_th, float(np.minimum.reduce(counts[kernels.COUNT_ROWS.index("min_th")]))
            )
        for name, total in zip(kernels.COUNT_ROWS, np.add.reduce(counts, axis=1).tolist(), strict=True):
            if name in self._totals:
                self._totals[name] += int(total)


def road_constants(scenario: Scenario, dt: float) -> np.void:
    """The kernels' record of the road and the motion layer of a scenario at step length ``dt``."""
    motion, shield, band_hi = scenario.motion, scenario.shield, road.ACCEL_LANE_Y + road.LANE_WIDTH / 2
    return record(
        ROAD, half_width=scenario.vehicle.width / 2, wall_x=road.MERGE_END_X, band_hi=band_hi,
        accel_y=road.ACCEL_LANE_Y, main_y=road.MAIN_LANE_Y, ramp=RAMP, main=MAIN, accel=ACCEL, gain=motion.speed_gain,
        a_min=shield.a_min, a_max=shield.a_max, dt=dt, min_speed=MIN_SPEED_FOR_HEADWAY, settle=LANE_CHANGE_DONE,
        reach=scenario.observation.perception_range,
    )  # fmt: skip


def reward_constants(config: RewardConfig) -> np.record:
    """The reward kernel's record of a scenario's ``reward`` section."""
    lo, hi = config.reward_speed_range
    return record(
        REWARD, lo=lo, span=hi - lo, collision=config.collision, high_speed=config.high_speed,
        headway=config.headway, merging_lane=config.merging_lane, tau_h=config.headway_time,
        scale=config.merging_lane_scale, cap=config.headway_cap, min_gap=MIN_GAP_FOR_LOG, end_x=road.MERGE_END_X,
    )  # fmt: skip


def env_from_config(scenario: dict[str, Any], shield: ShieldMode = "hss") -> MergeEnv:
    """Env factory for worker processes: ``functools.partial(env_from_config, scenario.to_dict(), "hss")`` pickles
    the fully resolved scenario, so every worker builds exactly the env the run directory records."""
    return MergeEnv(Scenario.model_validate(scenario), shield=shield)


def make_env(
    scenario: str = "moderate", shield: ShieldMode = "hss", overrides: tuple[str, ...] = (), **kwargs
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
