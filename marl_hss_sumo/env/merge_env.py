"""The co-simulation as a PettingZoo ParallelEnv.

One ``step()`` is one policy step (``policy_period`` SUMO steps), in named stages:

    apply_actions → _simulate (per SUMO step: read → neighbours → motion → shield → decide → actuate → SUMO)
    → _after_step (regional neighbours) → _leave → _observe → _rewards → _done → _account → infos

With ``shield="hss"`` the Hybrid Safety Shield certifies the motion layer's commands; with ``shield="none"``
(the unsafe-MARL baseline) they go to SUMO unfiltered. The physics is in the modules of its concerns beside this one
(:mod:`.state`, :mod:`.topology`, :mod:`.motion`, :mod:`.observation`, :mod:`.reward`; an episode's bookkeeping
:mod:`.episode`), the shield :func:`marl_hss_sumo.shield.barriers.certify_rows`: each written once.

``copies=K`` runs up to K episodes side by side in one SUMO (K copies of the road, one group of agent slots each),
stepped together by :meth:`MergeEnv.reset_batch` and :meth:`MergeEnv.step_batch`: the same stages, each over the
cars of all the groups in one call, and every kernel that relates two cars confined to one group. An episode's
numbers do not depend on K or on the episodes beside it (tests/test_batch.py). The PettingZoo API plays one
episode: a batch of one.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, NamedTuple, get_args

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from marl_hss_sumo.batch_api import BatchStep
from marl_hss_sumo.env import agent_set, motion, reward, topology
from marl_hss_sumo.env import observation as obs_mod
from marl_hss_sumo.env.agent_set import CRASH_KINDS
from marl_hss_sumo.env.episode import Episode, blank_info, infos
from marl_hss_sumo.env.motion import (
    ACTION_NAMES,
    FASTER,
    IDLE,
    LANE_LEFT,
    LANE_RIGHT,
    NO_ACTION,
    SLOWER,
    apply_actions,
    merge_possible,
    road_constants,
)
from marl_hss_sumo.env.reward import reward_constants
from marl_hss_sumo.env.state import CAR, COUNTS, LANE_CHANGE, NONE
from marl_hss_sumo.env.view import EpisodeView, episode_view
from marl_hss_sumo.scenario import Scenario, ShieldMode, Spawn, draw_spawns, load_scenario, one_copy_only
from marl_hss_sumo.shield.barriers import RESULT
from marl_hss_sumo.shield.barriers import constants as shield_constants
from marl_hss_sumo.shield.shield import HybridSafetyShield
from marl_hss_sumo.sumo.simulation import RAMP, Simulation

AgentSet = Literal["episode", "all"]  # MergeEnv(agents=...): the paper's varying set, or every possible agent


CommandListener = Callable[[list[str], np.ndarray, np.ndarray], None]


class StepOutcome(NamedTuple):
    """One policy step of the acting agents, each array in their slots' order."""

    observations: np.ndarray
    terms: dict[str, np.ndarray]  # the reward's terms by name
    local: np.ndarray
    regional: np.ndarray  # the reward
    terminated: np.ndarray
    truncated: np.ndarray
    counts: np.ndarray  # the shield's counters (motion.count_rows)
    crashed: list[str]  # the names that crashed


class MergeEnv(ParallelEnv):
    """MARL-HSS at the 1420 m on-ramp. ``possible_agents`` is a fixed pool as large as the scenario's largest
    CAV count; each episode's CAVs are its first ``agents``. Crashed or departed agents are removed for good.
    ``copies``: the episodes :meth:`reset_batch` may run side by side (module docstring).

    ``agents="all"`` (for libraries that need one agent set, docs/interop.md): every episode presents all of
    ``possible_agents`` from reset to its end. A car absent from the episode, or gone from it (crashed, or
    left the road), is *inactive*: its info says ``active: False`` with an ``action_mask`` that allows only
    IDLE, its observation is zeros, its reward 0, its action is ignored, and it enters no metric. The step in
    which a car leaves still carries its last observation and reward (as with the default set); every agent
    is done in the step the episode ends: the inactive ones terminated, the cars with their own termination,
    and all truncated if the time limit ended it. The cars, the physics and the metrics are those of the
    default ``agents="episode"``, the paper's varying set.

    A pickled env (cloudpickle, ``copy.deepcopy``, a spawned process) is rebuilt from its constructor's
    arguments and its seed generator's state: a fresh env with no episode (the episode lives in SUMO)."""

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
        copies: int = 1,
        agents: AgentSet = "episode",
    ) -> None:
        """``render_mode``: ``"human"``, live sumo-gui playing at real time, following the CAV ``follow`` (default:
        the first) with the cars coloured by their state (:data:`~marl_hss_sumo.render.STATE_COLOURS`);
        ``"rgb_array"``, :meth:`render` returns top-down frames (no display needed). ``gui=True``: sumo-gui
        without either (it waits for Play). ``backend``: ``"libsumo"`` or ``"traci"``; left out, the scenario's,
        and traci with a warning while another libsumo simulation is open in this process (libsumo runs one).
        ``agents``: ``"episode"`` (the paper's varying set) or ``"all"`` (the class docstring)."""
        if agents not in get_args(AgentSet):
            raise ValueError(f"agents must be one of {', '.join(get_args(AgentSet))}, got {agents!r}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}"
            )
        if shield not in get_args(ShieldMode):
            raise ValueError(f"shield must be one of {', '.join(get_args(ShieldMode))}, got {shield!r}")
        if isinstance(copies, bool) or not isinstance(copies, int | np.integer) or copies < 1:
            raise ValueError(f"copies must be an integer >= 1, got {copies!r}")
        copies = int(copies)
        if copies > 1 and (gui or render_mode is not None):
            raise ValueError("a view shows one episode: use copies=1 with gui or render_mode")
        self.scenario = cfg = load_scenario(scenario) if isinstance(scenario, str) else scenario
        if copies > 1 and (reason := one_copy_only(cfg)):
            raise ValueError(f"copies={copies}: {reason}")
        self._init_args = {"scenario": cfg, "shield": shield, "seed": seed, "backend": backend, "gui": gui,
                           "render_mode": render_mode, "follow": follow, "copies": copies, "agents": agents}  # fmt: skip
        self.agent_set: AgentSet = agents
        self._presented: list[str] = []  # agents="all": the agents presented (possible_agents while playing)
        self.shield_mode = shield
        self.copies = copies
        self.possible_agents = [f"cav_{i}" for i in range(cfg.traffic.max_cavs)]
        self._pool = pool = len(self.possible_agents)
        # group g's agents: the pool's names, with "#g" beyond the first group (SUMO needs one id per car). "#" sorts
        # before the digits, as the "." of a SUMO id ("cav_1.5") does: SUMO orders its collisions by id, so every
        # group's cars come in the first group's order
        self._group_names = [
            [a if g == 0 else f"{a}#{g}" for a in self.possible_agents] for g in range(copies)
        ]
        self._slot = {
            name: g * pool + i for g, names in enumerate(self._group_names) for i, name in enumerate(names)
        }
        # background cars (HDVs, scenario traffic.hdv): slots after every group's agents, hdv_pool per group, so
        # the agents' slots, and everything read per agent slot, are those of pure-CAV traffic
        self._hdv_pool = hdv_pool = cfg.traffic.max_hdvs
        self._hdv_names = [
            [f"hdv_{j}" if g == 0 else f"hdv_{j}#{g}" for j in range(hdv_pool)] for g in range(copies)
        ]
        for g, names in enumerate(self._hdv_names):
            self._slot.update({name: copies * pool + g * hdv_pool + j for j, name in enumerate(names)})
        self._group = np.concatenate([  # slot -> its episode (group)
            np.repeat(np.arange(copies, dtype=np.int64), pool), np.repeat(np.arange(copies, dtype=np.int64), hdv_pool)
        ])  # fmt: skip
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
        self.sim = Simulation(cfg, backend=backend, gui=gui or live, extra_args=live_args, copies=copies)
        self.metadata = {
            **self.metadata,
            "render_fps": 1.0 / (cfg.step_length * cfg.simulation.policy_period),
        }
        self._viewer = None  # frames, the live view and recordings (marl_hss_sumo.render), made on first use
        self._command_listeners: list[CommandListener] = []
        self._target_speeds = np.asarray(cfg.motion.target_speeds, dtype=float)
        self._seed_rng = np.random.default_rng(seed)
        self._reward = reward_constants(cfg.reward)
        self._idx_cache: tuple[list[str], np.ndarray, np.ndarray, np.ndarray] = _NO_CARS
        self._relative = obs_mod.relative(cfg.observation)
        self._ego_cache: dict[int, np.ndarray] = {}
        self._batch = 1  # episodes of the batch being played
        self._started = False
        self._allocate()

    def __getstate__(self) -> dict[str, Any]:
        return {"init": self._init_args, "seed_rng": self._seed_rng.bit_generator.state}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(**state["init"])  # type: ignore[misc]
        self._seed_rng.bit_generator.state = state["seed_rng"]

    # -- PettingZoo API --------------------------------------------------------------------------------------
    @functools.cache  # noqa: B019 - spaces must be the same object on every call
    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Discrete:
        return self._act_space

    @property
    def agents(self) -> list[str]:
        """The agents of the episode being played (the PettingZoo API's one episode: the batch's first); with
        ``agents="all"``, every possible agent until the episode ends."""
        return self._presented if self.agent_set == "all" else self._episodes[0].agents

    @agents.setter
    def agents(self, value: list[str]) -> None:
        if self.agent_set == "all":
            self._presented = list(value)
        else:
            self._episodes[0].agents = list(value)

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
        fcd = options.get("fcd_file")
        _, observations = self._reset_groups([seed], [options.get("spawns")], Path(fcd) if fcd else None)
        if self.agent_set == "all":
            self._presented = list(self.possible_agents)
        if options.get("video_file") or options.get("telemetry_file"):
            self._view().start_recording(options.get("video_file"), options.get("telemetry_file"))
        self._after_view_step()
        # every info has the step's keys from the start (wrappers build their specs at reset), nothing counted yet
        present = self._episodes[0].agents
        speeds = dict(zip(present, self._cars["speed"][: len(present)].tolist(), strict=True))
        if self.agent_set == "all":
            blank = {a: blank_info(speeds.get(a, 0.0)) for a in self.possible_agents}
            return self._all_agents({a: observations[i] for i, a in enumerate(present)}, None, blank)
        return {a: observations[i] for i, a in enumerate(present)}, {
            a: blank_info(speeds[a]) for a in present
        }

    def step(self, actions: dict[str, int]):
        """One policy step. ``actions``: an action per agent of :attr:`agents` (one left out keeps its targets,
        as IDLE); an agent not in the episode, or a step after the episode's end, is an error."""
        self._check_step(actions)
        acting = list(self._episodes[0].agents)
        slots = np.array([self._slot[a] for a in acting], dtype=np.int64)
        step = self._step_groups(slots, _chosen(acting, actions))
        obs = {agent: step.observations[i] for i, agent in enumerate(acting)}
        rewards = dict(zip(acting, step.regional.tolist(), strict=True))
        terminations = dict(zip(acting, step.terminated.tolist(), strict=True))
        truncations = dict(zip(acting, step.truncated.tolist(), strict=True))
        crash_kinds = [self._crash_kind[slot] for slot in slots.tolist()]
        info = infos(
            acting, self._cars["speed"][slots], step.counts, crash_kinds, step.crashed, step.terms, step.local
        )
        if self.agent_set == "all":
            obs, rewards, info = self._all_agents(obs, rewards, info)
            episode = self._episodes[0]
            over, limit = not episode.agents, self.scenario.simulation.episode_policy_steps
            terminations, truncations = agent_set.done_together(
                self.possible_agents, acting, over, episode.policy_steps >= limit, terminations
            )
            if over:
                self._presented = []
        self._after_view_step()  # after the agents are updated: a recording ends with the episode
        return obs, rewards, terminations, truncations, info

    def _check_step(self, actions: Mapping[str, int]) -> None:
        self._check_started("step")
        if self._batch != 1:
            raise RuntimeError(
                f"step: the env plays a batch of {self._batch} episodes (reset_batch): use step_batch, or reset()"
            )
        if not self.agents:
            raise RuntimeError(
                "step: the episode is over (every agent is done): call reset() to start another"
            )
        if not isinstance(actions, Mapping):
            raise TypeError(f"step: actions must be a dict of agent -> action, got {type(actions).__name__}")
        strangers = [a for a in actions if a not in self.agents]
        if strangers:
            raise ValueError(
                f"step: action(s) for {', '.join(map(str, strangers))}, not in the episode; its agents are "
                f"{', '.join(self.agents)}"
            )

    def _all_agents(self, obs, rewards, infos):
        """agents="all": completed for every possible agent (:func:`.agent_set.complete`)."""
        zero = np.zeros(self._obs_space.shape, self._obs_space.dtype)
        still = set(self._episodes[0].agents)
        return agent_set.complete(self.possible_agents, still, zero, obs, rewards, infos)

    def reset_batch(self, seeds: Sequence[int]) -> np.ndarray:
        """Start ``len(seeds)`` (at most ``copies``) episodes side by side, episode b as ``reset(seed=seeds[b])``
        would. Returns their observations, float32 (B, pool, obs_dim), zero rows for agents not in an episode."""
        seeds = list(seeds)
        if not 1 <= len(seeds) <= self.copies:
            raise ValueError(f"reset_batch: 1 to {self.copies} seeds (the env's copies), got {len(seeds)}")
        slots, observations = self._reset_groups([int(s) for s in seeds], [None] * len(seeds))
        return self._per_agent(slots, observations)

    def step_batch(self, actions: np.ndarray) -> BatchStep:
        """One policy step of every episode of the batch: ``actions`` (B, pool) ints, read for the agents still
        in their episodes (:meth:`acting`); ``NO_ACTION`` keeps an agent's targets. An episode that is over
        stays over (no agents) until the next :meth:`reset_batch`; when all are, nothing moves."""
        self._check_started("step_batch")
        actions = np.asarray(actions)
        if actions.shape != (self._batch, self._pool) or not np.issubdtype(actions.dtype, np.integer):
            raise ValueError(f"step_batch: actions must be integers of shape {(self._batch, self._pool)}, "
                             f"got {actions.dtype} {actions.shape}")  # fmt: skip
        acting = self.acting()
        slots = np.flatnonzero(acting.reshape(-1))
        if not len(slots):
            nothing = np.zeros(acting.shape, bool)
            obs = np.zeros((*acting.shape, *self._obs_space.shape), np.float32)
            return BatchStep(obs, np.zeros(acting.shape), acting, nothing, nothing.copy())
        chosen = actions.reshape(-1)[slots].astype(np.int64)
        bad = (chosen < NO_ACTION) | (chosen >= len(ACTION_NAMES))
        if bad.any():
            slot = int(slots[np.argmax(bad)])
            raise ValueError(
                f"step_batch: action {int(chosen[np.argmax(bad)])} of {self.possible_agents[slot % self._pool]} "
                f"in episode {slot // self._pool} is not in Discrete({len(ACTION_NAMES)}) ({ACTION_NAMES}) or NO_ACTION"
            )
        step = self._step_groups(slots, chosen)
        return BatchStep(
            self._per_agent(slots, step.observations), self._per_agent(slots, step.regional), acting,
            self._per_agent(slots, step.terminated), self._per_agent(slots, step.truncated),
        )  # fmt: skip

    def acting(self) -> np.ndarray:
        """bool (B, pool): the agents still in each episode of the batch (the next step's actors)."""
        mask = np.zeros(self._batch * self._pool, bool)
        mask[[self._slot[a] for episode in self._episodes[: self._batch] for a in episode.agents]] = True
        return mask.reshape(self._batch, self._pool)

    def _per_agent(self, slots: np.ndarray, values: np.ndarray) -> np.ndarray:
        """Rows of ``slots`` -> (B, pool, ...), zero where no slot."""
        out = np.zeros((self._batch * self._pool, *values.shape[1:]), values.dtype)
        out[slots] = values
        return out.reshape(self._batch, self._pool, *values.shape[1:])

    def state(self) -> np.ndarray:
        """Per slot (present, its kinematics or zeros), then the episode's progress; float32."""
        if self._batch != 1:
            raise RuntimeError(f"state: the env plays a batch of {self._batch} episodes: use state_batch")
        return self.state_batch()[0]

    def _check_started(self, what: str) -> None:
        if not self._started:
            raise RuntimeError(f"{what}: no episode yet; call reset() (or reset_batch) first")

    def state_batch(self) -> np.ndarray:
        """:meth:`state` of every episode of the batch, float32 (B, state_dim)."""
        batch, n = self._batch, self._pool
        kin = self._kinematics()[1][: batch * n].reshape(batch, n, -1)
        limit = self.scenario.simulation.episode_policy_steps
        progress = [episode.policy_steps / limit for episode in self._episodes[:batch]]
        return obs_mod.state(kin, self._cars["alive"][: batch * n].reshape(batch, n), progress)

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

    def view(self) -> EpisodeView:
        """The episode being played (the batch's first) after the last reset or step, read-only: its cars, their
        lane-change states, the shield's counters, the crashes (:class:`~marl_hss_sumo.env.view.EpisodeView`)."""
        self._check_started("view")
        episode, pool = self._episodes[0], self._pool
        counts, crashed = episode.last_step
        background, background_cars = None, None
        if self._hdv_pool:  # the first episode's HDVs on the road
            first = self.copies * pool
            records = self._cars[first : first + self._hdv_pool]
            on_road = np.flatnonzero(records["alive"])
            background, background_cars = [self._hdv_names[0][j] for j in on_road.tolist()], records[on_road]
        return episode_view(
            self.possible_agents, self._cars[:pool], self._lane_changes[:pool], counts[:pool], crashed,
            self._crash_kind[:pool], episode.agents, episode.policy_steps,
            self.scenario.simulation.policy_period, self.dt, episode.min_th, episode.totals, background,
            background_cars,
        )  # fmt: skip

    def add_command_listener(self, listener: CommandListener) -> None:
        """Call ``listener(names, commanded, current)`` in every SUMO step with the speeds commanded to SUMO
        (after the shield) and the speeds the cars have now, both per name (m/s): for comfort measures and
        recorders. A listener must not change the arrays."""
        self._command_listeners.append(listener)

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
        return merge_possible(self._cars, self._lane_changes, self._slot[agent])

    # -- metrics --------------------------------------------------------------------------------------------
    def episode_metrics(self, episode: int = 0) -> dict[str, float]:
        """Summary of the episode so far (the paper's evaluation metrics plus the shield's telemetry); ``episode``:
        which of a batch's."""
        if not 0 <= episode < self._batch:
            raise IndexError(f"episode_metrics: episode {episode} is not in the batch of {self._batch}")
        return self._episodes[episode].metrics(self._cars[episode * self._pool : (episode + 1) * self._pool])

    # -- stages ---------------------------------------------------------------------------------------------
    def _reset_groups(
        self, seeds: list[int], given: list[list[Spawn] | None], fcd_file: Path | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """New episodes, episode g on copy g of the road (its spawns given or drawn from its seed). Returns the
        agents' slots and their observations."""
        if self._viewer is not None:
            self._viewer.finish_recording()  # an episode cut short still leaves its files
        self._batch = len(seeds)
        self._allocate()
        self._idx_cache = _NO_CARS
        placed, copy_of, slots, from_ramp, background, hdv_ramp = [], [], [], [], [], []
        for g, (seed, spawns) in enumerate(zip(seeds, given, strict=True)):
            spawns = spawns or draw_spawns(self.scenario.traffic, seed)
            cavs = [s for s in spawns if s.kind == "cav"]
            hdvs = [s for s in spawns if s.kind == "hdv"]
            if len(cavs) > self._pool:
                raise ValueError(f"{len(cavs)} CAV spawns but the scenario allows at most {self._pool} CAVs")
            if len(hdvs) > self._hdv_pool:
                raise ValueError(
                    f"{len(hdvs)} HDV spawns but the scenario allows at most {self._hdv_pool} HDVs (traffic.hdv)"
                )
            episode = self._episodes[g]
            episode.agents = self._group_names[g][: len(cavs)]
            episode.n_cars, episode.hdvs = len(cavs), len(hdvs)
            hdv_names = self._hdv_names[g][: len(hdvs)]
            # SUMO keeps its cars in insertion order: episode by episode, each episode's agents, then its HDVs
            placed += [*zip(episode.agents, cavs, strict=True), *zip(hdv_names, hdvs, strict=True)]
            copy_of += [g] * len(spawns)
            slots += range(g * self._pool, g * self._pool + len(cavs))
            from_ramp += [s.on_ramp for s in cavs]
            background += [self._slot[name] for name in hdv_names]
            hdv_ramp += [s.on_ramp for s in hdvs]
        snap = self.sim.reset(placed, seeds[0], fcd_file, copy_of=copy_of)
        self._started = True
        self.dt = dt = self.sim.dt
        self._shield_constants = shield_constants(
            self.scenario.shield, dt
        )  # unshielded too: the kernel's argument
        self.road_constants = road_constants(self.scenario, dt)
        slot_array, cars = np.array(slots, dtype=np.int64), self._cars
        cars["alive"][slot_array] = True
        cars["from_ramp"][slot_array] = from_ramp
        cars["target_speed"][slot_array] = self._target_speeds[
            self.scenario.motion.initial_target_speed_index
        ]
        cars["alive"][background] = cars["background"][background] = True
        cars["from_ramp"][background] = hdv_ramp
        if background:  # the human drivers' own worst case and reaction, as the shield models them
            driver = self.scenario.traffic.hdv.driver()
            for field in ("emergency_decel", "tau", "decel"):
                cars[field][background] = driver[field]
        idx = self._index(snap.names)[0]
        motion.remember(
            self.road_constants, cars, self._lane_changes, idx, snap.columns, snap.lane, snap.length
        )
        return slot_array, self._observe(slot_array)

    def _step_groups(self, slots: np.ndarray, chosen: np.ndarray) -> StepOutcome:
        """One policy step of the batch's episodes: ``slots`` the acting agents (episode by episode), ``chosen``
        their actions (NO_ACTION: none). The stages, in order."""
        starts = self._starts(slots)
        active = [g for g in range(self._batch) if starts[g] < starts[g + 1]]
        apply_actions(self._cars, self._lane_changes, slots, chosen, self._target_speeds)
        counts = self._no_counts.copy()
        self._kinematics_cache = None  # the cars move
        crashed, left, ended = self._simulate(counts)
        for g in active:
            self._episodes[g].policy_steps += 1
        self._after_step(crashed, ended)
        seen = self._background_on_road()  # before they leave: as the agents, seen in the step they leave in
        crashed_mask, gone_mask = self._leave(slots, crashed, left)
        observations = self._observe(slots, starts, seen)
        terms, local, regional = self._rewards(slots, crashed_mask)
        terminated, truncated = self._done(
            starts, active, gone_mask, {int(self._group[self._slot[n]]) for n in crashed}
        )
        rows = motion.count_rows(counts, slots)
        self._account(slots, starts, active, counts, rows, crashed, terminated | truncated)
        return StepOutcome(observations, terms, local, regional, terminated, truncated, rows, crashed)

    def _simulate(self, counts: np.ndarray) -> tuple[list[str], list[str], dict[int, list[int]]]:
        """The policy step's SUMO steps; each: read the cars, certify their commands, actuate, advance SUMO.
        An episode a crash ends stops there: its cars are read and taken out of SUMO. Returns the names that
        crashed and that left the road, and the slots of the cars of each episode a crash ended."""
        sim, crashed, left, ended = self.sim, [], [], {}
        end_on_crash, group_of = self.scenario.simulation.end_on_crash, self._group
        for _ in range(self.scenario.simulation.policy_period):
            snap = sim.kinematics()
            if not len(snap):
                break
            idx, starts, agents = self._index(snap.names)[:3]
            if not agents.any():
                break  # only background cars are left: no episode goes on
            for g, n in enumerate(self._agents_per_group(idx, starts, agents)):
                self._episodes[g].vehicle_steps += n
            readings = motion.Readings(snap.columns, snap.lane, snap.length, np.cos(snap.heading))
            if self._solve is None:  # closed form or unshielded: one compiled call for every episode
                commands = motion.substep_groups(
                    self.road_constants, self._shield_constants, self.shield is not None, self._cars,
                    self._lane_changes, counts, idx, starts, readings,
                )  # fmt: skip
            else:  # the same kernels, with the solver between them: one problem per episode
                commands = self._solved_substep(counts, idx, starts, readings)
            self._actuate(snap.names, commands)
            if self._command_listeners:
                self._tell_listeners(snap, commands, agents)
            events = sim.step(snap)
            ending = set()
            for crash in events.crashes:
                crashed += crash.names
                group = int(group_of[self._slot[crash.names[0]]])
                self._episodes[group].crash_counter[crash.kind] += 1
                self._episodes[group].crash_causes[crash.cause] += 1
                for name in crash.names:
                    self._crash_kind[self._slot[name]] = crash.kind
                ending.add(group)
            left += events.left
            if ending and end_on_crash:
                if not {int(group_of[self._slot[n]]) for n in sim.names if self._is_agent(n)} - ending:
                    break  # no other episode goes on: the cars stay where they are, as after any episode's end
                ended.update(self._end_by_crash(ending))
        return crashed, left, ended

    def _tell_listeners(self, snap, commands: motion.Commands, agents: np.ndarray) -> None:
        """The command listeners hear the agents' commands (SUMO drives the background cars)."""
        names, speed, current = snap.names, commands.speed, snap.speed
        if not agents.all():
            names, speed, current = (
                [n for n, a in zip(names, agents, strict=True) if a],
                speed[agents],
                current[agents],
            )
        for listener in self._command_listeners:
            listener(names, speed, current)

    def _solved_substep(self, counts, idx, starts, readings: motion.Readings) -> motion.Commands:
        n = len(idx)
        v_cmd, lateral, sideways = np.empty(n), np.empty(n), 0
        for g in range(self._batch):
            a, b = int(starts[g]), int(starts[g + 1])
            if a == b:
                continue
            group = motion.Readings(*(values[..., a:b] for values in readings))
            rows = motion.prepare(
                self.road_constants, self._cars, self._lane_changes, counts, idx[a:b], group
            )
            solved, fallback = self._solve(self._shield_constants, *rows[:7])
            self._episodes[g].solver_fallbacks += fallback  # Clarabel gave no answer: the closed form did
            result = np.empty(b - a, RESULT)
            motion.certify(self._shield_constants, rows, solved, result)
            commands = motion.decide(self._cars, self._lane_changes, counts, idx[a:b], result)
            v_cmd[a:b], lateral[a:b] = commands.speed, commands.lateral
            sideways += commands.sideways
        return motion.Commands(v_cmd, lateral, sideways)

    def _end_by_crash(self, groups: set[int]) -> dict[int, list[int]]:
        """A crash ended the episodes ``groups`` while others go on: remember their cars where they are now (as
        :meth:`_after_step` would), and take them out of SUMO, which goes on stepping the other episodes."""
        slots, names = self._remember_on_road(groups)
        ended: dict[int, list[int]] = {g: [] for g in groups}
        for slot in slots.tolist():
            ended[int(self._group[slot])].append(slot)
        if names:
            self.sim.remove(names)
        return ended

    def _remember_on_road(self, groups: set[int] | None = None) -> tuple[np.ndarray, list[str]]:
        """Remember where the cars on the road are now (those of the episodes ``groups``, or all of them).
        Returns their slots and names."""
        final = self.sim.kinematics()
        if not len(final):
            return np.zeros(0, dtype=np.int64), []
        idx, names = self._index(final.names)[0], final.names
        columns, lane, length = final.columns, final.lane, final.length
        if groups is not None:
            mine = np.flatnonzero(np.isin(self._group[idx], list(groups)))
            idx, columns, lane, length = idx[mine], columns[:, mine], lane[mine], length[mine]
            names = [names[i] for i in mine.tolist()]
        motion.remember(self.road_constants, self._cars, self._lane_changes, idx, columns, lane, length)
        return idx, names

    def _actuate(self, names: list[str], commands: motion.Commands) -> None:
        """The one place commands reach SUMO: every car's speed, and the sideways moves decided."""
        self.sim.set_speeds(names, commands.speed)
        lateral = commands.lateral
        if commands.sideways:
            for i in np.flatnonzero(lateral == lateral).tolist():  # not nan
                self.sim.move_lateral(names[i], float(lateral[i]))

    def _after_step(self, crashed: list[str], ended: dict[int, list[int]]) -> None:
        """Remember the cars still on the road, then find everyone's regional neighbours among the cars of their
        episode still on the road *and* those that crashed in this step, at their last positions, so that a crash
        penalty reaches the neighbours' regional reward (the paper's semantics). ``ended``: the cars of the
        episodes a crash ended, remembered then."""
        idx, _ = self._remember_on_road()
        if crashed or ended:
            groups: list[list[int]] = [[] for _ in range(self._batch)]
            for slot in idx.tolist():
                groups[int(self._group[slot])].append(slot)
            for g, slots in ended.items():
                groups[g] = list(slots)
            for name in crashed:
                groups[int(self._group[self._slot[name]])].append(self._slot[name])
            idx = np.array([slot for group in groups for slot in group], dtype=np.int64)
        topology.regional_neighbours_groups(
            self.road_constants, self._cars, self._lane_changes, idx, self._starts(idx)
        )

    def _leave(self, slots: np.ndarray, crashed: list[str], left: list[str]) -> tuple[np.ndarray, np.ndarray]:
        """The cars that crashed or left the road are gone from it. Returns (crashed, gone) per acting slot."""
        crashed_slots = [self._slot[n] for n in crashed]
        gone_slots = crashed_slots + [self._slot[n] for n in left]
        if gone_slots:
            self._cars["alive"][gone_slots] = False
        slot_list, crashed_set, gone_set = slots.tolist(), set(crashed_slots), set(gone_slots)
        crashed_mask = np.array([s in crashed_set for s in slot_list], dtype=bool)
        gone_mask = np.array([s in gone_set for s in slot_list], dtype=bool)
        return crashed_mask, gone_mask

    def _observe(
        self, slots: np.ndarray, starts: np.ndarray | None = None, background: np.ndarray | None = None
    ) -> np.ndarray:
        """The observations of the agents ``slots``: each sees the nearest of them and of the ``background``
        slots (default: the HDVs on the road), of its own episode."""
        centre, kin = self._kinematics()
        cfg = self.scenario.observation
        if background is None:
            background = self._background_on_road()
        rows, ego = slots, self._all_egos(len(slots))
        if starts is None:
            starts = self._starts(slots)
        if len(background):  # each episode's agents, then its background cars
            rows, ego = self._with_background(slots, starts, background)
            starts = self._starts(rows)
        return obs_mod.observations_groups(
            kin[rows], centre[rows], self._cars["y"][rows], cfg.neighbours, cfg.perception_range,
            self._relative, starts, ego,
        )  # fmt: skip

    def _all_egos(self, n: int) -> np.ndarray:
        ego = self._ego_cache.get(n)
        if ego is None:
            ego = self._ego_cache[n] = np.ones(n, bool)
        return ego

    def _background_on_road(self) -> np.ndarray:
        """The slots of the background cars (HDVs) still on the road, episode by episode."""
        if not self._hdv_pool:
            return _NO_SLOTS
        first = self.copies * self._pool
        return first + np.flatnonzero(self._cars["alive"][first:])

    def _with_background(self, slots, starts, background) -> tuple[np.ndarray, np.ndarray]:
        """(each episode's ``slots`` followed by its ``background`` slots, True where a row is one of ``slots``)."""
        groups = self._group[background]
        rows, ego = [], []
        for g in range(self._batch):
            mine = background[groups == g]
            rows += [slots[starts[g] : starts[g + 1]], mine]
            ego += [np.ones(starts[g + 1] - starts[g], bool), np.zeros(len(mine), bool)]
        return np.concatenate(rows), np.concatenate(ego)

    def _rewards(
        self, slots: np.ndarray, crashed: np.ndarray
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        # no group form: a car's regional neighbours are slots of its own episode (regional_neighbours_groups)
        terms, local, regional = reward.rewards(
            self._reward, self.road_constants, self._cars, slots, crashed, self._kinematics()[0]
        )
        return dict(zip(reward.TERMS, terms, strict=True)), local, regional

    def _done(
        self, starts: np.ndarray, active: list[int], gone: np.ndarray, crashed_groups: set[int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """A crash that ends the episode ends it for everyone: terminated, no bootstrap (the paper's env). A car
        that crashed or left (``gone``, per acting slot) is terminated; the rest are truncated at the time limit."""
        terminated = gone.copy()
        truncated = np.zeros(len(gone), dtype=bool)
        end_on_crash, limit = (
            self.scenario.simulation.end_on_crash,
            self.scenario.simulation.episode_policy_steps,
        )
        for g in active:
            a, b = starts[g], starts[g + 1]
            crash_ends_it = end_on_crash and g in crashed_groups
            over = self._episodes[g].policy_steps >= limit or crash_ends_it
            terminated[a:b] |= crash_ends_it
            truncated[a:b] = over & ~terminated[a:b]
        return terminated, truncated

    def _account(self, slots, starts, active, counts, rows, crashed, done) -> None:
        """Each episode's totals, its last step for the views, and its agents still going (not ``done``)."""
        names = [self._name_of(s) for s in slots.tolist()]
        for g in active:
            a, b = starts[g], starts[g + 1]
            episode = self._episodes[g]
            episode.accumulate(self._cars["speed"][slots[a:b]], rows[:, a:b])
            episode.last_step = (
                counts, [n for n in crashed if self._group[self._slot[n]] == g and self._is_agent(n)]
            )  # fmt: skip
            episode.agents = [n for n, over in zip(names[a:b], done[a:b], strict=True) if not over]

    # -- bookkeeping ----------------------------------------------------------------------------------------
    def _allocate(self) -> None:
        n = self.copies * (self._pool + self._hdv_pool)
        self._cars = np.zeros(n, CAR)
        self._cars["headway_gap"] = np.inf
        for neighbour in ("leader", "follower", "ahead", "behind"):
            self._cars[neighbour] = NONE
        self._lane_changes = np.full(n, np.nan, LANE_CHANGE)
        self._crash_kind: list[str | None] = [None] * n
        self._kinematics_cache: tuple[np.ndarray, np.ndarray] | None = None
        self._no_counts = np.zeros(n, COUNTS)  # a policy step's counters before it starts
        self._no_counts["min_th"] = np.inf
        self._episodes = [Episode(self._no_counts, mixed=self._hdv_pool > 0) for _ in range(self.copies)]

    def _name_of(self, slot: int) -> str:
        return self._group_names[slot // self._pool][slot % self._pool]

    def _starts(self, slots: np.ndarray) -> np.ndarray:
        """Where each episode's slots begin in ``slots`` (ordered episode by episode), and their end."""
        return np.searchsorted(self._group[slots], np.arange(self._batch + 1)).astype(np.int64)

    def _index(self, names: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(slots of ``names``, where each episode's begin, which are agents), cached while the cars stay the same:
        do not modify the arrays. SUMO keeps its cars in the order they were inserted, episode by episode."""
        cached_names, cached, starts, agents = self._idx_cache
        if names != cached_names:
            cached = np.array([self._slot[n] for n in names], dtype=np.int64)
            if (np.diff(self._group[cached]) < 0).any():
                raise RuntimeError("SUMO's cars are not in the order of their episodes")
            starts = self._starts(cached)
            agents = ~self._cars["background"][cached]
            self._idx_cache = (list(names), cached, starts, agents)
        return cached, starts, agents

    def _is_agent(self, name: str) -> bool:
        """Whether the car ``name`` is an agent (its record's kind: :mod:`.state`)."""
        return not self._cars["background"][self._slot[name]]

    def _agents_per_group(self, idx: np.ndarray, starts: np.ndarray, agents: np.ndarray) -> list[int]:
        """How many of each episode's cars ``idx`` (``starts``: :meth:`_index`) are agents."""
        if not self._hdv_pool:
            return np.diff(starts).tolist()
        return [
            int(agents[a:b].sum()) for a, b in zip(starts[:-1].tolist(), starts[1:].tolist(), strict=True)
        ]

    def _kinematics(self) -> tuple[np.ndarray, np.ndarray]:
        """(x of each slot's centre, normalised kinematics (N, 5)) of every slot, kept until the cars move."""
        if self._kinematics_cache is None:
            self._kinematics_cache = obs_mod.of_cars(self._cars, self.scenario.observation)
        return self._kinematics_cache


_NO_CARS = ([], np.zeros(0, np.int64), np.zeros(1, np.int64), np.zeros(0, bool))
_NO_SLOTS = np.zeros(0, np.int64)


def _chosen(acting: list[str], actions: Mapping[str, int]) -> np.ndarray:
    """The actions of ``acting`` (NO_ACTION where none is given), each checked to be one of ACTION_NAMES."""
    chosen = np.full(len(acting), NO_ACTION, np.int64)
    for i, agent in enumerate(acting):
        if agent in actions:
            action = int(actions[agent])
            if not 0 <= action < len(ACTION_NAMES):
                raise ValueError(
                    f"action {actions[agent]!r} of {agent} is not in Discrete({len(ACTION_NAMES)}) ({ACTION_NAMES})"
                )
            chosen[i] = action
    return chosen


def env_from_config(scenario: dict[str, Any], shield: ShieldMode = "hss", copies: int = 1) -> MergeEnv:
    """Env factory for worker processes: ``functools.partial(env_from_config, scenario.to_dict(), "hss")`` pickles
    the fully resolved scenario, so every worker builds exactly the env the run directory records."""
    return MergeEnv(Scenario.model_validate(scenario), shield=shield, copies=copies)


def make_env(
    scenario: str = "moderate", shield: ShieldMode = "hss", overrides: tuple[str, ...] = (), **kwargs
) -> MergeEnv:
    """Picklable-friendly factory: ``functools.partial(make_env, "light", "hss", ("shield.barrier=braking",))``."""
    return MergeEnv(load_scenario(scenario, list(overrides)), shield=shield, **kwargs)


__all__ = [
    "MergeEnv",
    "BatchStep",
    "NO_ACTION",
    "make_env",
    "ACTION_NAMES",
    "LANE_LEFT",
    "IDLE",
    "LANE_RIGHT",
    "FASTER",
    "SLOWER",
    "RAMP",
    "CRASH_KINDS",
]
