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
"""``hss``: the Hybrid Safety Shield certifies every command; ``none``: the unsafe-MARL baseline."""


TRAINING_SECTIONS = ("learner", *learner_names(), "train")
"""``--set`` prefixes that are not the scenario's: the learner's choice and settings, and the schedule's
(marl_hss_sumo.settings)."""


class ScenarioError(ValueError):
    """A scenario file or override is invalid; the message names the key and the allowed values."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)  # every number finite


class TrafficConfig(_Section):
    cav_count_draws: list[tuple[int, int]] = Field(
        min_length=1, description="inclusive ranges of uniform draws"
    )
    main_spawn_x: list[float] = Field(min_length=1)
    ramp_spawn_x: list[float] = Field(min_length=1)
    spawn_noise: float = Field(4.0, ge=0.0, le=20.0)
    initial_speed: tuple[float, float] = (25.0, 27.0)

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
        return self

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
        return self.model_dump(mode="json")

    @property
    def step_length(self) -> float:
        """The step SUMO will run: the requested one in whole milliseconds."""
        return max(1, round(self.simulation.step_length * 1000)) / 1000


@dataclass(frozen=True)
class NoiseLimit:
    """The largest spawn noise with which every reachable spawn is valid, and the constraint that sets it."""

    noise: float
    key: str
    reason: str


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
    """One CAV's initial state: on the main road (``on_ramp=False``) or the ramp, at longitudinal x."""

    on_ramp: bool
    x: float
    speed: float


def draw_spawns(traffic: TrafficConfig, seed: int) -> list[Spawn]:
    """The reference's spawn rule: count = sum of uniform draws; half (rounded down) on the main road;
    grid points without replacement, ±noise, uniform initial speeds. Main-road CAVs first, then ramp CAVs."""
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
    return [
        Spawn(on_ramp=i >= n_main, x=float(xs[i]), speed=float(speeds[i]))
        for i in range(count)  # main-road cars first, then ramp cars, each group front-to-back sorted by grid
    ]
