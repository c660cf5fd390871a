"""Typed, validated scenario configuration (scenarios/*.toml) and the seeded spawn logic.

A scenario file holds every parameter of an experiment. ``load_scenario("moderate", ["shield.barrier=braking"])``
reads ``scenarios/moderate.toml``, applies ``--set`` overrides and validates: an unknown key or a bad value is a
:class:`ScenarioError` naming the file, the key and what is allowed.
"""

from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from marl_hss_sumo.marl.learner import learner_names
from marl_hss_sumo.paths import data_dir
from marl_hss_sumo.shield.params import ShieldParams
from marl_hss_sumo.sumo.network import MERGE_END_X, ROAD_END_X

# Road extents for validating spawn points (networks/onramp.*.xml; x is the main road's coordinate).
ShieldMode = Literal["hss", "none"]
Kind = Literal["cav", "hdv"]
"""A car's kind: ``cav``, an agent (MARL acts, the shield certifies); ``hdv``, background (SUMO drives it)."""
"""``hss``: the Hybrid Safety Shield certifies every command; ``none``: the unsafe-MARL baseline."""


TRAINING_SECTIONS = ("learner", *learner_names(), "train")
"""``--set`` prefixes that are not the scenario's: the learner's choice and settings, and the schedule's
(marl_hss_sumo.settings)."""


class ScenarioError(ValueError):
    """A scenario file or override is invalid; the message names the key and the allowed values."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)  # every number finite


CarFollowing = Literal["Krauss", "IDM", "EIDM"]
"""SUMO's car-following models a human driver may use (``carFollowModel``)."""
Behaviour = Literal["cautious", "normal", "aggressive"]

HDV_PRESETS: dict[str, dict[str, float]] = {
    # normal: SUMO's own defaults for a passenger car (Krauss, SL2015)
    "normal": {"accel": 2.6, "decel": 4.5, "emergency_decel": 9.0, "tau": 1.0, "sigma": 0.5,
               "speed_factor": 1.0, "speed_dev": 0.1, "lc_assertive": 1.0, "lc_speed_gain": 1.0,
               "lc_cooperative": 1.0},
    # cautious: gentle, long reaction time, keeps below the limit, yields
    "cautious": {"accel": 2.0, "decel": 3.5, "emergency_decel": 9.0, "tau": 1.5, "sigma": 0.2,
                 "speed_factor": 0.9, "speed_dev": 0.05, "lc_assertive": 0.7, "lc_speed_gain": 0.5,
                 "lc_cooperative": 1.0},
    # aggressive: small tau, high sigma, above the limit, assertive cut-ins into small gaps, rarely cooperates
    "aggressive": {"accel": 3.5, "decel": 6.0, "emergency_decel": 9.0, "tau": 0.6, "sigma": 0.8,
                   "speed_factor": 1.1, "speed_dev": 0.1, "lc_assertive": 3.0, "lc_speed_gain": 2.0,
                   "lc_cooperative": 0.2},
}  # fmt: skip
"""What each ``traffic.hdv.behaviour`` sets: the value of every driver parameter the scenario leaves out (one it
gives wins). The keys are :class:`HdvConfig`'s; each maps onto one SUMO vType attribute (:data:`HDV_VTYPE_KEYS`)."""
HDV_VTYPE_KEYS = {
    "accel": "accel", "decel": "decel", "emergency_decel": "emergencyDecel", "tau": "tau", "sigma": "sigma",
    "speed_factor": "speedFactor", "speed_dev": "speedDev", "lc_assertive": "lcAssertive",
    "lc_speed_gain": "lcSpeedGain", "lc_cooperative": "lcCooperative",
}  # fmt: skip


class HdvConfig(_Section):
    """Human-driven vehicles (HDVs): background cars that SUMO's own car-following and SL2015 lane-change models
    drive, with SUMO's own safety on. Off by default (no HDVs: the paper's pure-CAV traffic).

    Where they come from: ``share`` turns that fraction of the cars drawn by ``traffic.cav_count_draws`` into
    HDVs (rounded, always leaving one CAV), and ``main_count_draws``/``ramp_count_draws`` add HDVs on the grid
    points left free on the main road and the ramp. Both place HDVs on the CAVs' seeded spawn grid, with the same
    noise, initial speeds and spawn validation (docs/shield.md §5b)."""

    share: float = Field(0.0, ge=0.0, lt=1.0, description="fraction of the drawn cars that are human")
    main_count_draws: list[tuple[int, int]] = Field(
        [(0, 0)], min_length=1, description="extra HDVs, main road"
    )
    ramp_count_draws: list[tuple[int, int]] = Field([(0, 0)], min_length=1, description="extra HDVs, ramp")
    behaviour: Behaviour = "normal"
    car_following: CarFollowing = "Krauss"
    accel: float | None = Field(None, gt=0.0, le=10.0, description="[m/s^2]")
    decel: float | None = Field(None, gt=0.0, le=12.5, description="[m/s^2], its usual braking")
    emergency_decel: float | None = Field(
        None, gt=0.0, le=20.0, description="[m/s^2], its hardest braking (the shield: max(it, |a_min|))"
    )
    tau: float | None = Field(None, gt=0.0, le=5.0, description="[s] desired time headway (reaction time)")
    sigma: float | None = Field(None, ge=0.0, le=1.0, description="driver imperfection (Krauss, EIDM)")
    speed_factor: float | None = Field(None, gt=0.0, le=2.0, description="desired speed / the speed limit")
    speed_dev: float | None = Field(
        None, ge=0.0, le=1.0, description="spread of speed_factor between drivers"
    )
    lc_assertive: float | None = Field(None, gt=0.0, le=10.0, description="SL2015: accepts smaller gaps > 1")
    lc_speed_gain: float | None = Field(None, ge=0.0, le=100.0, description="SL2015: eagerness to overtake")
    lc_cooperative: float | None = Field(None, ge=-1.0, le=1.0, description="SL2015: yielding to others")

    @model_validator(mode="after")
    def _consistent(self) -> HdvConfig:
        for key in ("main_count_draws", "ramp_count_draws"):
            for low, high in getattr(self, key):
                if not 0 <= low <= high:
                    raise ValueError(
                        f"traffic.hdv.{key}: each range needs 0 <= low <= high, got [{low}, {high}]; "
                        f"e.g. {key} = [[0, 2]]"
                    )
        driver = self.driver()
        if driver["decel"] > driver["emergency_decel"]:
            raise ValueError(
                f"traffic.hdv.decel = {driver['decel']:g} exceeds traffic.hdv.emergency_decel = "
                f"{driver['emergency_decel']:g} m/s^2: a driver's hardest braking is at least its usual one; "
                "raise emergency_decel or lower decel"
            )
        return self

    def driver(self) -> dict[str, float]:
        """Every driver parameter: the ones given, the rest from the ``behaviour`` preset (:data:`HDV_PRESETS`)."""
        given = {key: getattr(self, key) for key in HDV_PRESETS["normal"]}
        return {
            key: value if value is not None else HDV_PRESETS[self.behaviour][key]
            for key, value in given.items()
        }

    @property
    def enabled(self) -> bool:
        """Whether an episode can have HDVs at all."""
        return self.share > 0 or self.max_main > 0 or self.max_ramp > 0

    @property
    def random(self) -> bool:
        """Whether the drivers draw random numbers in SUMO: driver imperfection (sigma) or a spread of desired
        speeds (speed_dev)."""
        driver = self.driver()
        return self.enabled and (driver["sigma"] > 0 or driver["speed_dev"] > 0)

    @property
    def max_main(self) -> int:
        return sum(high for _, high in self.main_count_draws)

    @property
    def max_ramp(self) -> int:
        return sum(high for _, high in self.ramp_count_draws)

    def from_share(self, count: int) -> int:
        """How many of ``count`` drawn cars are human: ``share`` of them, rounded to the nearest (ties to even),
        and always at least one CAV."""
        return min(count - 1, round(self.share * count)) if count > 0 else 0


class TrafficConfig(_Section):
    cav_count_draws: list[tuple[int, int]] = Field(
        min_length=1, description="inclusive ranges of uniform draws"
    )
    main_spawn_x: list[float] = Field(min_length=1)
    ramp_spawn_x: list[float] = Field(min_length=1)
    spawn_noise: float = Field(4.0, ge=0.0, le=20.0)
    initial_speed: tuple[float, float] = (25.0, 27.0)
    hdv: HdvConfig = HdvConfig()

    @model_validator(mode="after")
    def _consistent(self) -> TrafficConfig:
        for low, high in self.cav_count_draws:
            if not 0 <= low <= high:
                raise ValueError(f"cav_count_draws: each range needs 0 <= low <= high, got [{low}, {high}]")
        lo, hi = self.initial_speed
        if not 0.0 <= lo <= hi <= 40.0:
            raise ValueError(f"initial_speed: need 0 <= low <= high <= 40 m/s, got [{lo}, {hi}]")
        if self.min_cavs < 1:
            raise ValueError(
                "cav_count_draws allow an episode without CAVs; the smallest count must be at least 1"
            )
        if not all(0.0 <= x < ROAD_END_X for x in self.main_spawn_x):
            raise ValueError(f"main_spawn_x: every point must be in [0, {ROAD_END_X:g}) m (the main road)")
        if not all(0.0 <= x < MERGE_END_X for x in self.ramp_spawn_x):
            raise ValueError(
                f"ramp_spawn_x: every point must be in [0, {MERGE_END_X:g}) m (ramp and acceleration lane)"
            )
        if self.max_cavs > len(self.main_spawn_x) + len(self.ramp_spawn_x):
            raise ValueError(
                f"cav_count_draws allow {self.max_cavs} CAVs but there are only "
                f"{len(self.main_spawn_x) + len(self.ramp_spawn_x)} spawn points"
            )
        for count in range(
            max(self.min_cavs, 2), self.max_cavs + 1
        ):  # draw_spawns: half (rounded down) on main
            n_main = min(count // 2, len(self.main_spawn_x))
            if count - n_main > len(self.ramp_spawn_x):
                raise ValueError(
                    f"cav_count_draws allow {count} CAVs, of which {count - n_main} start on the ramp, but "
                    f"ramp_spawn_x has {len(self.ramp_spawn_x)} points: add ramp points or lower the counts"
                )
        hdv = self.hdv
        if hdv.max_main or hdv.max_ramp:  # the extra HDVs take grid points the CAVs left free
            for count in range(self.min_cavs, self.max_cavs + 1):
                for n_main in (0, 1) if count == 1 else (min(count // 2, len(self.main_spawn_x)),):
                    for key, taken, extra, points in (
                        ("main", n_main, hdv.max_main, self.main_spawn_x),
                        ("ramp", count - n_main, hdv.max_ramp, self.ramp_spawn_x),
                    ):
                        if taken + extra > len(points):
                            raise ValueError(
                                f"traffic.hdv.{key}_count_draws allow {extra} HDVs on the {key} grid, but with "
                                f"{count} drawn cars {taken} of its {len(points)} points (traffic.{key}_spawn_x) "
                                f"are taken: lower traffic.hdv.{key}_count_draws or add points to "
                                f"traffic.{key}_spawn_x"
                            )
        return self

    @property
    def max_hdvs(self) -> int:
        """The most HDVs an episode can have (0: pure-CAV traffic)."""
        hdv = self.hdv
        shared = max(hdv.from_share(count) for count in range(self.min_cavs, self.max_cavs + 1))
        return shared + hdv.max_main + hdv.max_ramp

    @property
    def max_cavs(self) -> int:
        return sum(high for _, high in self.cav_count_draws)

    @property
    def min_cavs(self) -> int:
        return sum(low for low, _ in self.cav_count_draws)


class VehicleConfig(_Section):
    length: float = Field(5.0, gt=0.0, le=20.0)
    width: float = Field(2.0, gt=0.0, le=4.0)
    max_speed: float = Field(40.0, gt=0.0, le=70.0, description="vType maxSpeed; above every target speed")
    max_speed_lat: float = Field(3.0, gt=0.0, le=10.0, description="lateral speed limit in the sublane model")
    accel_lat: float = Field(3.0, gt=0.0, le=20.0, description="lateral acceleration limit (lcAccelLat)")


class SimulationConfig(_Section):
    step_length: float = Field(1 / 15, gt=0.0, le=1.0, description="requested; SUMO rounds to whole ms")
    policy_period: int = Field(3, ge=1, le=100, description="SUMO steps per policy step")
    episode_policy_steps: int = Field(100, ge=1, le=100_000)
    backend: Literal["libsumo", "traci"] = "libsumo"
    lateral_resolution: float = Field(
        0.8, gt=0.0, le=4.0, description="sublane width of SUMO's sublane model"
    )
    collision_action: Literal["warn", "remove"] = "remove"
    end_on_crash: bool = Field(True, description="a crash ends the episode for all agents (as the reference)")


class MotionConfig(_Section):
    target_speeds: list[float] = Field([10.0, 15.0, 20.0, 25.0, 30.0], min_length=2)
    speed_gain: float = Field(1 / 0.6, gt=0.0, le=100.0, description="K in a_ll = K (v_target - v)")
    initial_target_speed_index: int = Field(3, ge=0)

    @model_validator(mode="after")
    def _index_in_range(self) -> MotionConfig:
        if self.initial_target_speed_index >= len(self.target_speeds):
            raise ValueError(f"initial_target_speed_index must be < {len(self.target_speeds)}")
        if list(self.target_speeds) != sorted(self.target_speeds) or min(self.target_speeds) < 0:
            raise ValueError("target_speeds must be non-negative and increasing")
        return self


class ObservationConfig(_Section):
    neighbours: int = Field(4, ge=0, le=32)
    perception_range: float = Field(180.0, gt=0.0, le=2000.0)
    x_scale: float = Field(150.0, gt=0.0)
    y_scale: float = Field(12.0, gt=0.0)
    v_scale: float = Field(45.0, gt=0.0)
    heading_scale: float = Field(math.pi / 2, gt=0.0)
    connected: bool = Field(
        False, description="a last column per row: 1 for a connected car (CAV), 0 for a human-driven one"
    )


class RewardConfig(_Section):
    collision: float = Field(200.0, ge=0.0)
    high_speed: float = Field(1.0, ge=0.0)
    headway: float = Field(4.0, ge=0.0)
    merging_lane: float = Field(4.0, ge=0.0)
    headway_time: float = Field(0.5, gt=0.0, le=10.0)
    reward_speed_range: tuple[float, float] = (10.0, 30.0)
    merging_lane_scale: float = Field(1000.0, gt=0.0, description="r_m = -exp(-(x - x_end)^2 / scale)")
    headway_cap: float = Field(60.0, gt=0.0)

    @model_validator(mode="after")
    def _speed_range_is_a_range(self) -> RewardConfig:
        lo, hi = self.reward_speed_range
        if not 0.0 <= lo < hi:
            raise ValueError(f"reward_speed_range: need 0 <= low < high [m/s], got [{lo:g}, {hi:g}]")
        return self


class Scenario(_Section):
    name: str = Field(
        pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$", description="a slug: run directories are named by it"
    )
    description: str = ""
    traffic: TrafficConfig
    vehicle: VehicleConfig = VehicleConfig()
    simulation: SimulationConfig = SimulationConfig()
    motion: MotionConfig = MotionConfig()
    shield: ShieldParams = ShieldParams()
    observation: ObservationConfig = ObservationConfig()
    reward: RewardConfig = RewardConfig()

    @model_validator(mode="after")
    def _spawns_are_what_they_say(self) -> Scenario:
        limit = spawn_noise_limit(self)
        if self.traffic.spawn_noise > limit.noise + 1e-9:
            raise ValueError(
                f"traffic.spawn_noise = {self.traffic.spawn_noise:g} m is too large for {limit.key}: {limit.reason} "
                f"at noise > {limit.noise:.2f} m; lower traffic.spawn_noise to <= {max(limit.noise, 0.0):.2f} m "
                f"or move the spawn points (docs/shield.md, 'Valid spawns')"
            )
        return self

    def to_dict(self) -> dict[str, Any]:
        """The scenario as JSON data. A setting added after 0.3.0 is left out while it holds its "off" default
        (:data:`LATER_SETTINGS`): the resolved scenario of a pure-CAV run, its config.json, its checkpoints'
        provenance hash and its sweep cell's key (``sweep.Cell.key``) stay those of 0.3.0, whose results
        (docs/results/paper) a sweep resumes by that key. Leaving one out changes nothing: it validates back to
        the same default."""
        data = self.model_dump(mode="json")
        for path, off in LATER_SETTINGS:
            *sections, key = path
            node = data
            for section in sections:
                node = node[section]
            if node[key] == off:
                del node[key]
        return data

    @property
    def step_length(self) -> float:
        """The step SUMO will run: the requested one in whole milliseconds."""
        return max(1, round(self.simulation.step_length * 1000)) / 1000


LATER_SETTINGS: tuple[tuple[tuple[str, ...], Any], ...] = (
    (("traffic", "hdv"), HdvConfig().model_dump(mode="json")),  # mixed traffic, since 0.3.0
    (("observation", "connected"), False),
)
"""Settings that 0.3.0 did not have, each with its "off" value (:meth:`Scenario.to_dict`)."""


@dataclass(frozen=True)
class NoiseLimit:
    """The largest spawn noise with which every reachable spawn is valid, and the constraint that sets it."""

    noise: float
    key: str
    reason: str


def one_copy_only(scenario: Scenario) -> str | None:
    """Why ``scenario``'s episodes cannot be played side by side on copies of the road (``MergeEnv(copies=K)``,
    ``--copies``), or None when they can. SUMO draws its drivers' random numbers from streams of the whole
    simulation, seeded by its one ``--seed``: random human drivers would make an episode depend on the ones
    beside it (docs/architecture.md decision 16)."""
    if not scenario.traffic.hdv.random:
        return None
    return (
        "the scenario's human drivers are random (traffic.hdv.sigma > 0 or traffic.hdv.speed_dev > 0), and SUMO "
        "draws their random numbers from streams of the whole simulation (one --seed), so episodes played side by "
        "side on copies of the road would not be independent: play one copy (--copies 1), or set "
        "traffic.hdv.sigma=0 and traffic.hdv.speed_dev=0"
    )


def spawn_noise_limit(scenario: Scenario) -> NoiseLimit:
    """The largest ``traffic.spawn_noise`` for which every reachable spawn (grid point ± noise, front and rear
    bumper, any initial speed) is valid:

    - the front bumper is on the road (SUMO reads a negative position as measured from the lane's end); the
      rear bumper may hang over the road's upstream start, where nothing can be behind it (the reference's
      ramp point 5 m ± 4 m puts it at -1.5 m);
    - a ramp car starts with h >= 0 towards the acceleration lane's dead end, a stationary obstacle;
    - consecutive points of one grid (one lane) start with h >= 0 at the initial speeds, the rear car at the
      fastest and the front car at the slowest, under the scenario's barrier (so bodies cannot overlap either).

    Every constraint is linear in the noise (h grows one for one with the gap), so the limit is their minimum.
    """
    from marl_hss_sumo.shield.barriers import leader_constraint

    traffic, half = scenario.traffic, scenario.vehicle.length / 2
    params = scenario.shield
    dt = scenario.step_length
    v_slow, v_fast = traffic.initial_speed

    def h_at_gap(gap: float, v_rear: float, v_front: float) -> float:
        constraint = leader_constraint(
            params, dt, np.array([gap]), np.array([v_rear]), np.array([v_front]), 1.0
        )
        return float(constraint.h_now[0])

    limits = []
    for key, points in (
        ("traffic.main_spawn_x", traffic.main_spawn_x),
        ("traffic.ramp_spawn_x", traffic.ramp_spawn_x),
    ):
        first = min(points)
        limits.append(
            NoiseLimit(
                first + half, key, f"the point {first:g} m puts a front bumper before the road's start"
            )
        )
        ordered = sorted(points)
        for rear, front in zip(ordered, ordered[1:], strict=False):
            # at zero noise; each metre of noise on both sides takes 2 m. h <= gap, so h >= 0 also rules out overlap
            h = h_at_gap(front - rear - 2 * half, v_fast, v_slow)
            reason = (
                f"the points {rear:g} and {front:g} m start a car at {v_fast:g} m/s with h < 0 (or overlapping) "
                f"behind one at {v_slow:g} m/s ({params.barrier} barrier)"
            )
            limits.append(NoiseLimit(h / 2, key, reason))
    furthest = max(traffic.main_spawn_x)
    limits.append(
        NoiseLimit(
            ROAD_END_X - half - furthest,
            "traffic.main_spawn_x",
            f"the point {furthest:g} m puts a front bumper past the road's end at x = {ROAD_END_X:g} m",
        )
    )
    last = max(traffic.ramp_spawn_x)
    wall_gap = MERGE_END_X - (last + half)
    limits.append(
        NoiseLimit(
            h_at_gap(wall_gap, v_fast, 0.0),
            "traffic.ramp_spawn_x",
            f"the point {last:g} m starts a ramp car at {v_fast:g} m/s with h < 0 towards the dead end at "
            f"x = {MERGE_END_X:g} m ({params.barrier} barrier)",
        )
    )
    return min(limits, key=lambda limit: limit.noise)


def scenario_path(name_or_path: str | Path) -> Path:
    candidate = Path(name_or_path)
    if candidate.suffix == ".toml" or candidate.exists():
        if candidate.is_dir():
            raise ScenarioError(f"scenario {candidate} is a folder; give a .toml file or a scenario name")
        if not candidate.is_file():
            raise ScenarioError(f"scenario file {candidate} does not exist")
        return candidate
    folder = data_dir("scenarios")
    path = folder / f"{name_or_path}.toml"
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in folder.glob("*.toml")))
        raise ScenarioError(
            f"unknown scenario {name_or_path!r}; use one of [{known}] or a path to a .toml file"
        )
    return path


def parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"value = {text}")["value"]
    except tomllib.TOMLDecodeError:
        return text  # bare words such as braking or cvxpy


def apply_overrides(
    raw: dict[str, Any], overrides: list[str], template: type[BaseModel] = Scenario
) -> dict[str, Any]:
    """Apply ``key.sub=value`` overrides; an unknown key is an error that lists the known ones."""
    data = copy.deepcopy(raw)
    for item in overrides:
        if "=" not in item:
            raise ScenarioError(f"--set {item!r}: expected KEY=VALUE, e.g. --set shield.barrier=braking")
        key, value = item.split("=", 1)
        parts = key.strip().split(".")
        model: type[BaseModel] | None = template
        node = data
        for depth, part in enumerate(parts):
            fields = model.model_fields if model is not None else {}
            if part not in fields:
                prefix = ".".join(parts[:depth])
                known = ", ".join(f"{prefix}.{f}" if prefix else f for f in fields)
                raise ScenarioError(f"--set {key}: unknown key {part!r}; known keys here: {known}")
            annotation = fields[part].annotation
            model = annotation if isinstance(annotation, type) and issubclass(annotation, BaseModel) else None
            if depth < len(parts) - 1 and model is None:
                raise ScenarioError(f"--set {key}: {'.'.join(parts[: depth + 1])} is a value, not a section")
            if depth == len(parts) - 1:
                if model is not None:
                    raise ScenarioError(f"--set {key}: {key} is a section; set one of its keys")
                node[part] = parse_value(value.strip())
            else:
                node = node.setdefault(part, {})
                if not isinstance(node, dict):
                    raise ScenarioError(
                        f"--set {key}: the file gives {'.'.join(parts[: depth + 1])} a value ({node!r}), but it is a "
                        "section: write it as a [table] in the file"
                    )
    return data


def _format_errors(err: ValidationError, source: str) -> str:
    lines = []
    for item in err.errors():
        key = ".".join(str(p) for p in item["loc"]) or "(top level)"
        if item["type"] == "extra_forbidden":
            lines.append(f"{source}: unknown key {key!r}")
        elif item["type"] == "value_error" and not item["loc"]:  # a whole-scenario check names its own keys
            lines.append(f"{source}: {item['ctx']['error']}")
        else:
            given = item.get("input")
            shown = "" if isinstance(given, dict) else f" (got {given!r})"
            lines.append(f"{source}: {key}: {item['msg']}{shown}")
    return "\n".join(lines)


def load_scenario(name_or_path: str | Path = "moderate", overrides: list[str] | None = None) -> Scenario:
    path = scenario_path(name_or_path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ScenarioError(f"{path}: not valid TOML: {err}") from None
    raw = apply_overrides(raw, overrides or [])
    try:
        return Scenario.model_validate(raw)
    except ValidationError as err:
        source = f"{path} with --set {' '.join(overrides)}" if overrides else str(path)
        raise ScenarioError(_format_errors(err, source)) from None


# ---------------------------------------------------------------------------------------------------------------
# Spawning


@dataclass(frozen=True)
class Spawn:
    """One car's initial state: on the main road (``on_ramp=False``) or the ramp, at longitudinal x; ``kind``
    ``"cav"`` (an agent) or ``"hdv"`` (a human driver, SUMO drives it)."""

    on_ramp: bool
    x: float
    speed: float
    kind: Kind = "cav"


def draw_spawns(traffic: TrafficConfig, seed: int) -> list[Spawn]:
    """The reference's spawn rule: count = sum of uniform draws; half (rounded down) on the main road;
    grid points without replacement, ±noise, uniform initial speeds. Main-road cars first, then ramp cars.

    Mixed traffic (``traffic.hdv``) draws more from the same generator afterwards, so the drawn cars are the
    same: ``share`` of them become HDVs, then the extra HDVs of the main road and of the ramp follow, each on a
    grid point of its lane that no drawn car took."""
    rng = np.random.default_rng(seed)
    count = int(sum(rng.integers(low, high + 1) for low, high in traffic.cav_count_draws))
    n_main = count // 2 if count != 1 else int(rng.integers(0, 2))
    n_ramp = count - n_main
    if n_main > len(traffic.main_spawn_x) or n_ramp > len(traffic.ramp_spawn_x):
        n_main = min(n_main, len(traffic.main_spawn_x))
        n_ramp = count - n_main
    main_x = np.sort(rng.choice(traffic.main_spawn_x, size=n_main, replace=False))
    ramp_x = np.sort(rng.choice(traffic.ramp_spawn_x, size=n_ramp, replace=False))
    speeds = rng.uniform(*traffic.initial_speed, size=count)
    noise = rng.uniform(-traffic.spawn_noise, traffic.spawn_noise, size=count)
    xs = np.concatenate([main_x, ramp_x]) + noise
    spawns = [
        Spawn(on_ramp=i >= n_main, x=float(xs[i]), speed=float(speeds[i]))
        for i in range(count)  # main-road cars first, then ramp cars, each group front-to-back sorted by grid
    ]
    hdv = traffic.hdv
    if not hdv.enabled:  # pure-CAV traffic: the draws above, and nothing else drawn (0.3.0's spawns)
        return spawns
    # mixed traffic, from the same generator after the CAVs' draws: a share of the drawn cars are human ...
    human = rng.choice(count, size=hdv.from_share(count), replace=False) if count else []
    for i in human:
        spawns[i] = Spawn(spawns[i].on_ramp, spawns[i].x, spawns[i].speed, "hdv")
    # ... and extra HDVs take grid points left free on each lane (TrafficConfig checks that there are enough)
    for on_ramp, grid, taken, draws in (
        (False, traffic.main_spawn_x, main_x, hdv.main_count_draws),
        (True, traffic.ramp_spawn_x, ramp_x, hdv.ramp_count_draws),
    ):
        extra = int(sum(rng.integers(low, high + 1) for low, high in draws))
        if not extra:
            continue
        free = [x for x in grid if x not in set(taken.tolist())]
        points = np.sort(rng.choice(free, size=extra, replace=False))
        speeds = rng.uniform(*traffic.initial_speed, size=extra)
        noise = rng.uniform(-traffic.spawn_noise, traffic.spawn_noise, size=extra)
        spawns += [
            Spawn(on_ramp, float(x), float(v), "hdv") for x, v in zip(points + noise, speeds, strict=True)
        ]
    return spawns
