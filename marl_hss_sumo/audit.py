"""Built-in policies and the safety audit: seeded episodes, collisions, headways, and the worst moment.

- :func:`run_audit` runs one env with one policy (``marl-hss-sumo stress``).
- :func:`run_grid` runs a grid of cases (density × barrier × policy, the unshielded baseline included) in
  worker processes (``marl-hss-sumo audit``) and locates, per case, the moment of the smallest time headway:
  seed, step, car, position, lane, speed and leader. Episodes that start with a barrier value h < 0 (possible
  only when a scenario's spawns allow it) are counted apart from the guarantee.
- A policy is a built-in one, by name (:data:`POLICIES`), or a checkpoint's actor (:class:`TrainedPolicy`,
  ``stress --checkpoint RUN``, ``audit --policies trained:RUN``), which plays each car on its own observation.
- :func:`audit_markdown` and :func:`write_audit` write a grid's report: audit.md, summary.json, episodes.csv.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from marl_hss_sumo import atomic
from marl_hss_sumo.env.merge_env import ACTION_NAMES, FASTER, LANE_LEFT, SLOWER, MergeEnv
from marl_hss_sumo.env.observation import observation_space
from marl_hss_sumo.env.state import NONE
from marl_hss_sumo.env.topology import snapshot_neighbours
from marl_hss_sumo.marl.learner import RolloutPolicy
from marl_hss_sumo.marl.rollout import TrainedActor
from marl_hss_sumo.scenario import Scenario
from marl_hss_sumo.shield.barriers import leader_constraint
from marl_hss_sumo.shield.barriers import registry as barrier_registry
from marl_hss_sumo.strict_json import finite_or_null
from marl_hss_sumo.sumo.simulation import LANE_NAMES

Policy = Callable[[MergeEnv, np.random.Generator], dict[str, int]]


def random_policy(env: MergeEnv, rng: np.random.Generator) -> dict[str, int]:
    return {agent: int(rng.integers(env.action_space(agent).n)) for agent in env.agents}


def aggressive_policy(env: MergeEnv, rng: np.random.Generator) -> dict[str, int]:
    """Always faster; on the acceleration lane, change into the main lane whenever it may start."""
    return {agent: LANE_LEFT if env.merge_possible(agent) else FASTER for agent in env.agents}


class AdversarialPolicy:
    """Brakes hard at random moments (bursts of SLOWER, which drive the motion layer to a_min), requests a lane
    change whenever one may start, and otherwise alternates faster and slower in random-length stretches.
    One instance per episode (it remembers each car's burst and stretch)."""

    BRAKE_PROBABILITY = 0.08  # per car and policy step
    BURST_STEPS = (2, 8)  # a hard-braking burst lasts this many policy steps (inclusive)
    SWITCH_PROBABILITY = 0.3  # per step, a faster stretch becomes a slower one and back

    def __init__(self) -> None:
        self._burst: dict[str, int] = {}
        self._faster: dict[str, bool] = {}

    def __call__(self, env: MergeEnv, rng: np.random.Generator) -> dict[str, int]:
        actions = {}
        for agent in env.agents:
            brake, burst, switch = (
                rng.random(),
                int(rng.integers(*self.BURST_STEPS, endpoint=True)),
                rng.random(),
            )
            left = self._burst.get(agent, 0)
            if left == 0 and brake < self.BRAKE_PROBABILITY:
                left = burst
            if left > 0:
                self._burst[agent] = left - 1
                actions[agent] = SLOWER
            elif env.merge_possible(agent):
                actions[agent] = LANE_LEFT
            else:
                faster = self._faster.get(agent, True) != (switch < self.SWITCH_PROBABILITY)
                self._faster[agent] = faster
                actions[agent] = FASTER if faster else SLOWER
        return actions


POLICY_FACTORIES: dict[str, Callable[[], Policy]] = {
    "random": lambda: random_policy,
    "aggressive": lambda: aggressive_policy,
    "adversarial": AdversarialPolicy,
}
POLICIES: tuple[str, ...] = tuple(POLICY_FACTORIES)


class ActorPolicy:
    """A trained actor driving every car on its own observation (that of the step before): greedy, or sampled
    with the episode's generator (one uniform per car and step, in ``env.agents`` order)."""

    def __init__(self, actor: RolloutPolicy, deterministic: bool) -> None:
        self.actor, self.deterministic = actor, deterministic

    def __call__(
        self, env: MergeEnv, rng: np.random.Generator, observations: dict[str, np.ndarray]
    ) -> dict[str, int]:
        agents = list(env.agents)
        obs = np.stack([observations[a] for a in agents])
        actions, _ = self.actor.act_rows(obs, [len(agents)], [rng], self.deterministic)
        return dict(zip(agents, actions.tolist(), strict=True))


@dataclass(frozen=True, eq=False)
class TrainedPolicy:
    """A checkpoint's actor as an audit policy, named as the tables show it (``trained:RUN``, ``:stochastic`` when
    it samples; :func:`trained_policy`). Its policy needs no torch: it pickles into the grid's workers."""

    name: str
    actor: TrainedActor
    deterministic: bool = True

    def __call__(self) -> ActorPolicy:
        return ActorPolicy(self.actor.policy, self.deterministic)

    def describe(self) -> str:
        mode = "greedy" if self.deterministic else "stochastic"
        return (
            f"{self.name}: {self.actor.source} (after {self.actor.episodes_done} training episodes, {mode})"
        )


AnyPolicy = str | TrainedPolicy  # a built-in policy's name, or a trained one

TRAINED = "trained:"  # how a trained policy's name starts


def trained_policy(name: str) -> TrainedPolicy:
    """The policy ``trained:PATH[:stochastic]``: the actor of a run directory's best checkpoint, or of a checkpoint
    file inside a run directory (``RUN/checkpoints/last.pt``), greedy or sampling (``:stochastic``). The run's
    config.json gives the observation settings the actor was trained on; ValueError when there is none."""
    from marl_hss_sumo.marl.checkpoints import load_actor  # here: torch only for a trained policy

    if not name.startswith(TRAINED):
        raise ValueError(f"{name!r} is not a trained policy: write trained:RUN or trained:RUN:stochastic")
    path, stochastic = name[len(TRAINED) :], name.endswith(":stochastic")
    path = path.removesuffix(":stochastic") if stochastic else path
    if not path:
        raise ValueError(f"{name!r}: give a run directory or a checkpoint, e.g. trained:runs/RUN")
    actor = load_actor(path)
    if actor.observation is None:
        raise ValueError(
            f"{path} lies in no run directory (RUN/checkpoints/ beside RUN/config.json), so the observation it was "
            "trained on is unknown: give the run directory, or a checkpoint inside its checkpoints/ folder"
        )
    return TrainedPolicy(name, actor, deterministic=not stochastic)


def policy_name(policy: AnyPolicy) -> str:
    return policy.name if isinstance(policy, TrainedPolicy) else policy


def make_policy(policy: AnyPolicy) -> Policy | ActorPolicy:
    """A fresh policy for one episode: a built-in one (``act(env, rng)``), or a trained one's
    :class:`ActorPolicy` (``act(env, rng, observations)``)."""
    if isinstance(policy, TrainedPolicy):
        return policy()
    if policy not in POLICY_FACTORIES:
        raise ValueError(f"unknown policy {policy!r}; use one of {', '.join(POLICIES)}")
    return POLICY_FACTORIES[policy]()


def check_fits(actor: TrainedActor, scenario: Scenario) -> None:
    """ValueError naming what differs when ``scenario``'s observation size, actions or feature scales are not
    the actor's (``TrainedActor.check``), before any env is built."""
    actor.check(
        int(observation_space(scenario.observation).shape[0]), len(ACTION_NAMES),
        scenario.observation.model_dump(),
    )  # fmt: skip


# ---------------------------------------------------------------------------------------------------------------
# one episode, with its worst moment


@dataclass
class Moment:
    """Where and when a car had its smallest time headway (at the end of that policy step)."""

    seed: int
    step: int
    car: str
    time_headway: float
    x: float
    y: float
    lane: str
    speed: float
    leader: str
    leader_speed: float
    gap: float


@dataclass
class EpisodeRecord:
    seed: int
    collisions: int
    crash_kinds: dict[str, int]
    min_time_headway: float
    initial_h: float
    """The smallest barrier value h(0) over the cars at the start (inf: nobody follows anybody)."""
    infeasible_qps: int
    shield_interventions: int
    lane_change_aborts: int
    commits_despite_check: int
    """SUMO steps in which a lane change went on past the lane border although its check failed."""
    solver_fallbacks: int
    """SUMO steps in which Clarabel gave no answer and the closed form did (``shield.solver = "cvxpy"``)."""
    merge_rate: float
    avg_speed: float
    sim_steps: int
    max_decel: float
    """The hardest deceleration commanded to SUMO [m/s², negative]."""
    jerk_sq_sum: float
    jerk_count: int
    worst: Moment | None
    first_infeasible: Moment | None = None
    """The first car whose QP was infeasible (its time headway at that step)."""
    crash_causes: dict[str, int] = field(default_factory=dict)
    """Collisions by who caused them (``Crash.cause``): "cav" (the shield failed) and "hdv" (a human driver hit a
    CAV within its own constraints). Empty: every collision is a CAV's (pure CAV traffic)."""
    first_crash: dict[str, Moment] = field(default_factory=dict)
    """Per cause, the episode's first crash of it: the crashed car at the start of that policy step."""

    def caused(self, cause: str) -> int:
        """The collisions caused by ``cause`` ("cav" or "hdv")."""
        if not self.crash_causes:
            return self.collisions if cause == "cav" else 0
        return int(self.crash_causes.get(cause, 0))


CAUSES = ("cav", "hdv", "hdvs")  # caused by a CAV, by an HDV (to a CAV), among HDVs (no CAV)


def _metric(cause: str) -> str:
    """The episode metric that counts the crashes of ``cause``."""
    return "crashes_among_hdvs" if cause == "hdvs" else f"crashes_{cause}_caused"


class CommandProbe:
    """Records the accelerations commanded to SUMO (after the shield), as one of the env's command listeners: the
    audit's comfort measure, without a cost in the env's own step."""

    def __init__(self, env: MergeEnv) -> None:
        self.sim = env.sim
        env.add_command_listener(self)
        self.reset()

    def reset(self) -> None:
        self.last: dict[str, float] = {}
        self.max_decel, self.jerk_sq_sum, self.jerk_count = 0.0, 0.0, 0

    def __call__(self, names: list[str], speeds: np.ndarray, current: np.ndarray) -> None:
        dt = self.sim.dt
        accel = ((np.asarray(speeds, dtype=float) - current) / dt).tolist()
        for name, a in zip(names, accel, strict=True):
            self.max_decel = min(self.max_decel, a)
            previous = self.last.get(name)
            if previous is not None:
                jerk = (a - previous) / dt
                self.jerk_sq_sum += jerk * jerk
                self.jerk_count += 1
            self.last[name] = a


def _initial_h(env: MergeEnv) -> float:
    """The smallest barrier value over the cars at the episode's start, w.r.t. their leaders (the scenario's
    barrier, also for an unshielded env)."""
    kin = env.sim.kinematics()
    topo = snapshot_neighbours(env.road_constants, kin)
    has = topo["leader"] >= 0
    if not has.any():
        return math.inf
    lead_v = kin.speed[topo["leader"][has]]
    h = leader_constraint(env.scenario.shield, env.dt, topo["leader_gap"][has], kin.speed[has], lead_v).h_now
    return float(h.min())


def _moment(env: MergeEnv, before, seed: int, step: int, car: str, th: float) -> Moment:
    """The car's state at the end of policy step ``step``, or at its start (``before``) if it crashed or left."""
    kin = env.sim.kinematics()
    if car not in kin.index():
        kin = before
    i = kin.index()[car]
    topo = snapshot_neighbours(env.road_constants, kin)
    j = int(topo["physical_leader"][i])
    return Moment(
        seed, step, car, th, float(kin.x[i]), float(kin.y[i]), LANE_NAMES[int(kin.lane[i])],
        float(kin.speed[i]), kin.names[j] if j != NONE else "-", float(kin.speed[j]) if j != NONE else math.nan,
        float(topo["physical_gap"][i]),
    )  # fmt: skip


def run_episode(
    env: MergeEnv,
    policy: AnyPolicy,
    seed: int,
    probe: CommandProbe | None = None,
    options: dict | None = None,
) -> EpisodeRecord:
    """One seeded episode: env seed ``seed``, policy randomness ``default_rng([seed])``; ``options`` go to
    ``env.reset`` (e.g. a ``video_file``)."""
    act = make_policy(policy)
    rng = np.random.default_rng([seed])
    observations, _ = env.reset(seed=seed, options=options)
    initial_h = _initial_h(env)
    if probe is not None:
        probe.reset()
    worst_th, worst, worst_moment, first_infeasible, step = math.inf, None, None, None, 0
    first_crash: dict[str, Moment] = {}
    caused = dict.fromkeys(CAUSES, 0.0)
    while env.agents:
        before = env.sim.kinematics()
        actions = act(env, rng, observations) if isinstance(act, ActorPolicy) else act(env, rng)
        observations, _, _, _, infos = env.step(actions)
        for agent, info in infos.items():
            if info["time_headway"] < worst_th:
                worst_th, worst = info["time_headway"], (step, agent)
            if first_infeasible is None and info["infeasible"]:
                first_infeasible = _moment(env, before, seed, step, agent, info["time_headway"])
        crashed = [agent for agent, info in infos.items() if info["crash"]]
        if crashed:  # who caused it: the episode's counts by cause, before and after this step
            now = env.episode_metrics()
            for cause in CAUSES:
                count = now.get(_metric(cause), now["crashes"] if cause == "cav" else 0.0)
                if count > caused[cause] and cause not in first_crash:
                    agent = crashed[0]
                    first_crash[cause] = _moment(env, before, seed, step, agent, infos[agent]["time_headway"])
                caused[cause] = count
        if worst is not None and worst[0] == step:
            worst_moment = _moment(env, before, seed, step, worst[1], worst_th)
        step += 1
    metrics = env.episode_metrics()
    return EpisodeRecord(
        seed=seed,
        collisions=int(metrics["crashes"]),
        crash_kinds={
            "rear-end": int(metrics["crashes_rear_end"]),
            "side": int(metrics["crashes_side"]),
            "lane-end": int(metrics["crashes_lane_end"]),
        },
        min_time_headway=metrics["min_time_headway"],
        initial_h=initial_h,
        infeasible_qps=int(metrics["infeasible_qps"]),
        shield_interventions=int(metrics["shield_interventions"]),
        lane_change_aborts=int(metrics["lane_change_aborts"]),
        commits_despite_check=int(metrics["lane_change_commits_despite_check"]),
        solver_fallbacks=int(metrics["solver_fallbacks"]),
        merge_rate=metrics["merge_rate"],
        avg_speed=metrics["avg_speed"],
        sim_steps=int(metrics["policy_steps"]) * env.scenario.simulation.policy_period,
        max_decel=probe.max_decel if probe is not None else math.nan,
        jerk_sq_sum=probe.jerk_sq_sum if probe is not None else math.nan,
        jerk_count=probe.jerk_count if probe is not None else 0,
        worst=worst_moment,
        first_infeasible=first_infeasible,
        crash_causes={cause: int(metrics.get(_metric(cause), 0.0)) for cause in CAUSES}
        if "crashes_cav_caused" in metrics
        else {},
        first_crash=first_crash,
    )


# ---------------------------------------------------------------------------------------------------------------
# aggregation


@dataclass
class AuditResult:
    """One case over its episodes. ``min_time_headway`` is over the episodes that started with h >= 0 (the
    guarantee's domain); those that did not are counted in ``unsafe_starts`` with their own minimum."""

    scenario: str
    shield: str
    barrier: str
    policy: str
    episodes: int
    collisions: int
    episodes_with_collision: int
    crash_kinds: dict[str, int]
    min_time_headway: float
    shield_interventions: int
    infeasible_qps: int
    lane_change_aborts: int
    commits_despite_check: int
    solver_fallbacks: int
    merge_rate: float
    avg_speed: float
    sim_steps: int
    sim_steps_per_s: float
    max_decel: float = math.nan
    rms_jerk: float = math.nan
    unsafe_starts: int = 0
    unsafe_start_min_time_headway: float = math.inf
    worst: Moment | None = None
    first_infeasible: Moment | None = None
    """The first infeasible QP of the case's first episode that had one."""
    crashes_cav_caused: int = 0
    """Collisions a CAV caused (it was outside its own constraints: the shield failed)."""
    crashes_hdv_caused: int = 0
    """Collisions a human driver caused (it hit a CAV that was within its own constraints)."""
    crashes_among_hdvs: int = 0
    """Collisions of two human drivers (no CAV involved)."""
    first_cav_caused: Moment | None = None
    """The first CAV-caused collision (the crashed car at the start of that policy step), of the case's first
    episode that had one."""
    first_hdv_caused: Moment | None = None
    """The same for the HDV-caused collisions."""
    case: str = ""
    overrides: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, object]:
        """The result as JSON would hold it: every value that is not finite is None (``strict_json``)."""
        return finite_or_null(asdict(self))


def summarise(
    records: list[EpisodeRecord], *, scenario: str, shield: str, barrier: str, policy: str, elapsed: float
) -> AuditResult:
    kinds = {"rear-end": 0, "side": 0, "lane-end": 0}
    for r in records:
        for kind, count in r.crash_kinds.items():
            kinds[kind] += count
    safe_start = [r for r in records if r.initial_h >= 0.0]
    unsafe_start = [r for r in records if r.initial_h < 0.0]
    worst_record = min(safe_start, key=lambda r: r.min_time_headway, default=None)
    jerk_count = sum(r.jerk_count for r in records)
    sim_steps = sum(r.sim_steps for r in records)
    return AuditResult(
        scenario=scenario,
        shield=shield,
        barrier=barrier,
        policy=policy,
        episodes=len(records),
        collisions=sum(r.collisions for r in records),
        episodes_with_collision=sum(r.collisions > 0 for r in records),
        crash_kinds=kinds,
        min_time_headway=min((r.min_time_headway for r in safe_start), default=math.inf),
        shield_interventions=sum(r.shield_interventions for r in records),
        infeasible_qps=sum(r.infeasible_qps for r in records),
        lane_change_aborts=sum(r.lane_change_aborts for r in records),
        commits_despite_check=sum(r.commits_despite_check for r in records),
        solver_fallbacks=sum(r.solver_fallbacks for r in records),
        merge_rate=float(np.mean([r.merge_rate for r in records])) if records else math.nan,
        avg_speed=float(np.mean([r.avg_speed for r in records])) if records else math.nan,
        sim_steps=sim_steps,
        sim_steps_per_s=sim_steps / elapsed if elapsed > 0 else math.nan,
        max_decel=min((r.max_decel for r in records), default=math.nan),
        rms_jerk=math.sqrt(sum(r.jerk_sq_sum for r in records) / jerk_count) if jerk_count else math.nan,
        unsafe_starts=len(unsafe_start),
        unsafe_start_min_time_headway=min((r.min_time_headway for r in unsafe_start), default=math.inf),
        worst=worst_record.worst if worst_record is not None else None,
        first_infeasible=next((r.first_infeasible for r in records if r.first_infeasible is not None), None),
        crashes_cav_caused=sum(r.caused("cav") for r in records),
        crashes_hdv_caused=sum(r.caused("hdv") for r in records),
        crashes_among_hdvs=sum(r.caused("hdvs") for r in records),
        first_cav_caused=next((r.first_crash["cav"] for r in records if "cav" in r.first_crash), None),
        first_hdv_caused=next((r.first_crash["hdv"] for r in records if "hdv" in r.first_crash), None),
    )


def run_audit(
    env: MergeEnv,
    policy: AnyPolicy,
    episodes: int,
    seed: int = 0,
    comfort: bool = False,
    options: Callable[[int, int], dict | None] | None = None,
) -> AuditResult:
    """``episodes`` seeded episodes (seeds ``seed`` ... ``seed + episodes - 1``) of one env and policy;
    ``options(k, seed)``: the ``env.reset`` options of episode k (e.g. a video for the first few), or None."""
    make_policy(policy)  # an unknown name fails before any episode
    if isinstance(policy, TrainedPolicy):  # and an actor the env does not fit
        check_fits(policy.actor, env.scenario)
    probe = CommandProbe(env) if comfort else None
    start = time.perf_counter()
    records = [
        run_episode(env, policy, seed + k, probe, options(k, seed + k) if options else None)
        for k in range(episodes)
    ]
    return summarise(
        records, scenario=env.scenario.name, shield=env.shield_mode,
        barrier=env.scenario.shield.barrier if env.shield_mode == "hss" else "-", policy=policy_name(policy),
        elapsed=time.perf_counter() - start,
    )  # fmt: skip


# ---------------------------------------------------------------------------------------------------------------
# the grid, in worker processes

DENSITIES: dict[str, list[str]] = {
    "moderate": [],  # the scenario's own counts (moderate: 4-8 CAVs)
    "dense": ["traffic.cav_count_draws=[[5, 6], [5, 6]]"],  # 10-12 CAVs: a queue on the ramp
}
BARRIERS = (*barrier_registry.NAMES, "none")  # every registered barrier; none: the unshielded baseline
AUDIT_INITIAL_SPEED = "traffic.initial_speed=[20.0, 30.0]"


HDV_BEHAVIOURS = ("cautious", "normal", "aggressive")  # the human drivers' presets (scenario.HDV_PRESETS)


@dataclass(frozen=True)
class AuditCase:
    density: str
    barrier: str  # a registered barrier, or none (no shield)
    policy: str
    scenario: str = ""  # the case's own scenario (a grid over scenarios); "": the grid's
    hdv: str = ""  # the human drivers' preset (traffic.hdv.behaviour); "": the scenario's own

    @property
    def label(self) -> str:
        head = "/".join(part for part in (self.scenario, f"hdv-{self.hdv}" if self.hdv else "") if part)
        return f"{head}/" * bool(head) + f"{self.density}/{self.barrier}/{self.policy}"

    @property
    def shield(self) -> str:
        return "none" if self.barrier == "none" else "hss"

    def overrides(self, scenario: str, extra: Iterable[str] = ()) -> list[str]:
        """Density, initial speeds 20-30 m/s, and the largest spawn noise the scenario's validation allows under
        the case's barrier (the unshielded baseline: the braking barrier's, the stricter)."""
        from marl_hss_sumo.scenario import load_scenario, spawn_noise_limit

        barrier = "braking" if self.barrier == "none" else self.barrier
        scenario = self.scenario or scenario
        hdv = [f"traffic.hdv.behaviour={self.hdv}"] if self.hdv else []
        base = [*DENSITIES[self.density], AUDIT_INITIAL_SPEED, *hdv, *extra, f"shield.barrier={barrier}"]
        limit = spawn_noise_limit(load_scenario(scenario, [*base, "traffic.spawn_noise=0"]))
        noise = math.floor(limit.noise * 100) / 100  # a hair inside the limit: h(0) >= 0
        return [*base, f"traffic.spawn_noise={noise}"]


def grid(
    densities: Iterable[str] = tuple(DENSITIES), barriers: Iterable[str] = BARRIERS,
    policies: Iterable[str] = POLICIES, scenarios: Iterable[str] = ("",), hdvs: Iterable[str] = ("",),
) -> list[AuditCase]:  # fmt: skip
    """Every combination; ``scenarios`` and ``hdvs`` (the human drivers' presets, mixed scenarios only) are axes
    too, ("",) meaning the grid's one scenario and its own drivers."""
    return [
        AuditCase(d, b, p, s, h)
        for s in scenarios for h in hdvs for d in densities for b in barriers for p in policies
    ]  # fmt: skip


_WORKER_ENV: tuple[tuple, MergeEnv, CommandProbe] | None = None


def _run_chunk(
    scenario: str, case: AuditCase, overrides: list[str], seeds: list[int], policy: AnyPolicy | None = None
) -> list[EpisodeRecord]:
    """Worker: the episodes ``seeds`` of ``case`` (the env is kept while the case stays the same); ``policy``: the
    trained policy that ``case.policy`` names, or None for a built-in one."""
    global _WORKER_ENV
    from marl_hss_sumo.scenario import load_scenario

    key = (scenario, case, tuple(overrides))
    if _WORKER_ENV is None or _WORKER_ENV[0] != key:
        if _WORKER_ENV is not None:
            _WORKER_ENV[1].close()
        env = MergeEnv(load_scenario(scenario, overrides), shield=case.shield)
        _WORKER_ENV = (key, env, CommandProbe(env))
    _, env, probe = _WORKER_ENV
    return [run_episode(env, policy or case.policy, seed, probe) for seed in seeds]


def run_grid(
    scenario: str,
    cases: list[AuditCase],
    episodes: int,
    *,
    seed: int = 0,
    workers: int = 2,
    extra_overrides: Iterable[str] = (),
    chunk: int = 25,
    progress: Callable[[int, int], None] | None = None,
    trained: Iterable[TrainedPolicy] = (),
) -> tuple[list[AuditResult], dict[str, list[EpisodeRecord]]]:
    """Every case runs the same seeds ``seed`` ... ``seed + episodes - 1`` (the same initial states for the
    shielded and the unshielded cars). Returns the per-case results and the episode records per case label.
    ``trained``: the trained policies that cases name (``TrainedPolicy.name``) beside the built-in ones."""
    import multiprocessing

    from marl_hss_sumo.scenario import ScenarioError, load_scenario

    extra = list(extra_overrides)
    by_name = {p.name: p for p in trained}
    plans = []
    for case in cases:  # every case's scenario is valid, and fits its trained actor, before any worker starts
        if case.policy not in POLICY_FACTORIES and case.policy not in by_name:
            raise ValueError(
                f"case {case.label}: unknown policy {case.policy!r}; use one of {', '.join(POLICIES)} or a "
                "trained policy given with it"
            )
        try:
            overrides = case.overrides(scenario, extra)
            resolved = load_scenario(case.scenario or scenario, overrides)
            if case.hdv and not resolved.traffic.hdv.enabled:
                raise ValueError(
                    f"the HDV preset {case.hdv!r} needs human drivers, but {resolved.name} has none: use a mixed "
                    "scenario (mixed-light, mixed-moderate, mixed-moderate-aggressive) or set traffic.hdv.share"
                )
            if case.policy in by_name:
                check_fits(by_name[case.policy].actor, resolved)
        except ScenarioError as err:
            raise ScenarioError(f"case {case.label}: {err}") from None
        except ValueError as err:
            raise ValueError(f"case {case.label}: {err}") from None
        plans.append((case, overrides))
    tasks = [
        (case, overrides, list(range(seed + start, seed + min(start + chunk, episodes))))
        for case, overrides in plans
        for start in range(0, episodes, chunk)
    ]
    records: dict[str, list[EpisodeRecord]] = {case.label: [] for case in cases}
    done = 0
    start = time.perf_counter()
    context = multiprocessing.get_context("spawn")  # a fresh interpreter: one libsumo per worker process
    with ProcessPoolExecutor(max_workers=max(1, workers), mp_context=context) as pool:
        futures = [
            (
                case,
                pool.submit(
                    _run_chunk, case.scenario or scenario, case, overrides, seeds, by_name.get(case.policy)
                ),
            )
            for case, overrides, seeds in tasks
        ]
        for case, future in futures:  # in submission order: each case's records come in seed order
            chunk_records = future.result()
            records[case.label] += chunk_records
            done += len(chunk_records)
            if progress is not None:
                progress(done, len(cases) * episodes)
    total = time.perf_counter() - start
    steps = {label: sum(r.sim_steps for r in recs) for label, recs in records.items()}
    all_steps = sum(steps.values()) or 1
    results = []
    for case, overrides in plans:
        label = case.label
        result = summarise(
            records[label], scenario=f"{case.scenario or scenario}/{case.density}", shield=case.shield,
            barrier=case.barrier if case.shield == "hss" else "-", policy=case.policy,
            # worker time shared out by simulated steps (chunks interleave across workers)
            elapsed=total * max(1, workers) * steps[label] / all_steps,
        )  # fmt: skip
        result.case, result.overrides = label, overrides
        results.append(result)
    return results, records


def audit_markdown(results, episodes: int, seed: int, elapsed: float, command: str, trained=()) -> str:
    """The audit's report: one line of provenance (``command``, seeds, wall time), the trained policies, and a
    Markdown table with one row per case; then each case's first infeasible QP."""
    lines = [
        f"`{command}`: {len(results)} cases × {episodes} episodes (seeds {seed}–{seed + episodes - 1}), "
        f"{elapsed:.0f} s wall.",
        "",
        *([*(f"- {policy.describe()}" for policy in trained), ""] if trained else []),
        "| case | collisions (rear-end/side/lane-end) | episodes with a collision | min TH [s] | infeasible QPs "
        "| caused by a CAV / by an HDV / among HDVs "
        "| unsafe starts | LC steps past the border despite a failed check | speed [m/s] | merge rate | max decel [m/s²] "
        "| RMS jerk [m/s³] | worst moment |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        k = r.crash_kinds
        where = moment_text(r.worst)
        lines.append(
            f"| {r.case} | {r.collisions} ({k['rear-end']}/{k['side']}/{k['lane-end']}) | "
            f"{r.episodes_with_collision} | {r.min_time_headway:.3f} | {r.infeasible_qps} | "
            f"{r.crashes_cav_caused} / {r.crashes_hdv_caused} / {r.crashes_among_hdvs} | {r.unsafe_starts} | "
            f"{r.commits_despite_check} | "
            f"{r.avg_speed:.2f} | {r.merge_rate:.3f} | {r.max_decel:.1f} | {r.rms_jerk:.1f} | {where} |"
        )
    infeasible = [r for r in results if r.first_infeasible is not None]
    if infeasible:
        lines += ["", "First infeasible QP per case (TH at that policy step):", ""]
        lines += [f"- {r.case}: {moment_text(r.first_infeasible)}" for r in infeasible]
    for cause, title in (
        ("cav", "CAV-caused (the shield failed)"),
        ("hdv", "HDV-caused (a human hit a CAV)"),
    ):
        moments = [(r, getattr(r, f"first_{cause}_caused")) for r in results]
        moments = [(r, m) for r, m in moments if m is not None]
        if moments:
            lines += ["", f"First {title} collision per case (the crashed CAV at that step's start):", ""]
            lines += [f"- {r.case}: {moment_text(m)}" for r, m in moments]
    return "\n".join(lines) + "\n"


def moment_text(w: Moment | None) -> str:
    """A moment in one line: seed, step, car, place, speed, leader, gap and time headway; ``-`` for none."""
    if w is None:
        return "-"
    return (
        f"seed {w.seed}, step {w.step}, {w.car} at x = {w.x:.1f} m, y = {w.y:.2f} m ({w.lane}), {w.speed:.1f} m/s "
        f"behind {w.leader} ({w.leader_speed:.1f} m/s, gap {w.gap:.2f} m), TH {w.time_headway:.3f} s"
    )


def write_audit(out: Path, results, records, markdown: str) -> None:
    """``out``/audit.md (``markdown``), summary.json (the cases) and episodes.csv (one row per episode, with the
    worst moment's and the first infeasible QP's fields and the collisions by kind), each written atomically."""
    import dataclasses

    import pandas as pd

    out.mkdir(parents=True, exist_ok=True)
    atomic.write_text(out / "audit.md", markdown)
    atomic.write_json(out / "summary.json", [r.as_dict() for r in results])
    rows = []
    for label, recs in records.items():
        for r in recs:
            row = {
                "case": label,
                **{
                    k: v
                    for k, v in dataclasses.asdict(r).items()
                    if k not in ("worst", "first_infeasible", "crash_causes", "first_crash")
                },
                "crashes_cav_caused": r.caused("cav"),
                "crashes_hdv_caused": r.caused("hdv"),
                "crashes_among_hdvs": r.caused("hdvs"),
            }
            for name in ("worst", "first_infeasible"):
                moment = getattr(r, name)
                for key, value in (dataclasses.asdict(moment) if moment is not None else {}).items():
                    if key != "seed":
                        row[f"{name}_{key}"] = value
            row.update({f"kind_{k}": v for k, v in row.pop("crash_kinds").items()})
            rows.append(row)
    atomic.write_text(out / "episodes.csv", pd.DataFrame(rows).to_csv(index=False))
