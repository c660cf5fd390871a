"""One SUMO simulation run: start, seeded reset, step, read a numpy snapshot, actuate, close.

SUMO does not protect anyone here (docs/architecture.md): every CAV runs with speed mode 0 and lane-change mode 0, so an
unsafe controller really crashes. Human-driven cars (HDVs, scenario ``traffic.hdv``) are background: SUMO's own
car-following and SL2015 models drive them with SUMO's safety on, and this class keeps the kinds apart. Collisions are physical contact (``--collision.mingap-factor 0``), and reaching
the dead end of the acceleration lane, which SUMO would silently stop at, is reported as a crash.
Lateral motion uses the sublane model and ``changeSublane``: the only lateral command that can be aborted midway.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import math
import warnings
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType

import numpy as np

from marl_hss_sumo import atomic
from marl_hss_sumo.jit import jit
from marl_hss_sumo.paths import cache_dir
from marl_hss_sumo.scenario import HDV_VTYPE_KEYS, Scenario, Spawn
from marl_hss_sumo.sumo import network as road
from marl_hss_sumo.sumo.locate import SumoError, SumoInstall, find_sumo, import_backend, import_sumolib

# Road lane codes of a snapshot (one code per lane family of the on-ramp).
MAIN, ACCEL, RAMP = 0, 1, 2
LANE_NAMES = ("main", "acceleration", "ramp")  # by lane code
_LIBSUMO_OWNER: weakref.ref | None = None  # the Simulation holding this process's one libsumo instance
SPAWN_TOLERANCE = 0.1  # [m] how far from its requested position SUMO may insert a car
LANE_END_TOLERANCE = 0.05  # [m] SUMO stops a car exactly at the dead end; within this it has hit the wall
OFF_CENTRE = 0.05  # [m] a car whose centre is further than this from both lane centres is moving sideways
VTYPE_ID = "cav"
# human drivers (scenario traffic.hdv): SUMO's car-following and SL2015 models, its safety on
HDV_VTYPE_ID = "hdv"
HDV_COLOUR = "140,140,140"  # their colour in sumo-gui, as in the frames (render.STATE_COLOURS[HUMAN])
ROUTES = {  # route id -> edges; a car departs on the first edge
    "r_main": (road.MAIN_IN, road.MERGE, road.MAIN_OUT),
    "r_ramp": (road.RAMP_IN, road.RAMP_MERGE, road.MERGE, road.MAIN_OUT),
    "r_ramp_late": (road.RAMP_MERGE, road.MERGE, road.MAIN_OUT),
    "r_merge": (road.MERGE, road.MAIN_OUT),
    "r_out": (road.MAIN_OUT,),
}


class _PerCar:
    """Arrays in the order of ``names``: the length and the name -> position map."""

    __slots__ = ()
    names: list[str]

    def __len__(self) -> int:
        return len(self.names)

    def index(self) -> dict[str, int]:
        return {name: i for i, name in enumerate(self.names)}


@dataclass
class Snapshot(_PerCar):
    """All CAVs of one step, as arrays in the order of ``names``.

    ``x``/``y`` locate the centre of the front bumper in the road's frame: ``x`` is SUMO's world x (the main
    road's longitudinal coordinate), ``y`` the road-frame lateral coordinate (:meth:`RoadGeometry.road_lateral`:
    world y except on the ramp, which is mapped onto the acceleration lane's band). ``heading`` is the world yaw
    (angle to +x), positive to the left, in radians. ``lane`` is MAIN, ACCEL or RAMP.
    """

    time: float
    names: list[str]
    x: np.ndarray
    y: np.ndarray
    lane: np.ndarray
    lane_pos: np.ndarray
    lateral_offset: np.ndarray
    speed: np.ndarray
    lateral_speed: np.ndarray
    heading: np.ndarray
    length: np.ndarray
    lane_ids: list[str] = field(default_factory=list)

    def as_array(self) -> np.ndarray:
        """Numeric columns stacked (N, 9), for hashing and comparisons."""
        return np.column_stack(
            [self.x, self.y, self.lane, self.lane_pos, self.lateral_offset, self.speed, self.lateral_speed,
             self.heading, self.length]
        )  # fmt: skip

    @property
    def columns(self) -> np.ndarray:
        """(4, N) [x, y, speed, heading], as :attr:`Kinematics.columns`."""
        return np.array([self.x, self.y, self.speed, self.heading])


@dataclass(slots=True)
class Kinematics(_PerCar):
    """The part of a :class:`Snapshot` a controller's loop needs, from 4 libsumo getters per car instead of 8
    (the same values as the snapshot's fields of the same names). ``Simulation.kinematics()``."""

    time: float
    names: list[str]
    x: np.ndarray
    y: np.ndarray
    lane: np.ndarray
    speed: np.ndarray
    heading: np.ndarray
    length: np.ndarray
    columns: np.ndarray
    """(4, N) [x, y, speed, heading] stacked: the rows are the arrays above (one copy writes them all)."""


@dataclass(frozen=True)
class Crash:
    names: tuple[str, ...]
    kind: str  # "rear-end", "side" or "lane-end"
    time: float
    cause: str = "cav"
    """Who caused it: "cav" (a CAV was outside its own constraints: it ran into the car ahead, or moved sideways
    into the other; a lane end; any crash between two CAVs), "hdv" (the CAV was hit while within its own
    constraints: a human driver ran into it from behind, or moved sideways into it) or "hdvs" (two human drivers,
    no CAV). :func:`crash_cause`."""


def _off_centre(y: float) -> float:
    """How far a car at lateral position ``y`` is from the nearest lane centre [m]."""
    return min(abs(y - road.MAIN_LANE_Y), abs(y - road.ACCEL_LANE_Y))


def crash_cause(kind: str, cars: tuple[tuple[bool, float, float], ...], collider_is_hdv: bool) -> str:
    """Who caused a crash of ``kind`` between ``cars`` ((is an HDV, x, y) each, the step before): "hdv" only when a
    human driver did it to a CAV that stayed within its own constraints, else "cav" (docs/shield.md, among human
    drivers). A rear-end is the follower's (the car behind, by its front bumper); a side collision is the car's
    that was moving sideways (off both lane centres), or of the two that were, the one further off its lane centre
    (a lane change, against a drift within a lane); when neither was, the kind of SUMO's collider decides."""
    if len(cars) != 2 or cars[0][0] == cars[1][0]:  # one kind: two CAVs, or two human drivers (no CAV hit)
        return "hdvs" if all(car[0] for car in cars) else "cav"
    if kind == "rear-end":
        follower = min(cars, key=lambda car: car[1])
        return "hdv" if follower[0] else "cav"
    off = [_off_centre(car[2]) for car in cars]
    if max(off) <= OFF_CENTRE or off[0] == off[1]:
        return "hdv" if collider_is_hdv else "cav"
    mover = cars[0] if off[0] > off[1] else cars[1]
    return "hdv" if mover[0] else "cav"


@dataclass
class StepEvents:
    crashes: list[Crash] = field(default_factory=list)
    left: list[str] = field(default_factory=list)  # reached the end of the road


def _routes_file(scenario: Scenario, copies: int = 1) -> Path:
    vehicle = scenario.vehicle
    vtype = (
        f'    <vType id="{VTYPE_ID}" length="{vehicle.length}" width="{vehicle.width}" minGap="2.5" '
        f'maxSpeed="{vehicle.max_speed}" maxSpeedLat="{vehicle.max_speed_lat}" lcAccelLat="{vehicle.accel_lat}" '
        'accel="6" decel="12.5" emergencyDecel="12.5" sigma="0" latAlignment="center" '
        'lcStrategic="-1" lcCooperative="-1" lcSpeedGain="0" lcKeepRight="0"/>\n'
    )
    hdv = scenario.traffic.hdv
    if hdv.enabled:  # only mixed scenarios: a pure-CAV scenario's routes file stays the one it always was
        driver = " ".join(f'{HDV_VTYPE_KEYS[key]}="{value:g}"' for key, value in hdv.driver().items())
        vtype += (
            f'    <vType id="{HDV_VTYPE_ID}" length="{vehicle.length}" width="{vehicle.width}" minGap="2.5" '
            f'maxSpeed="{vehicle.max_speed}" carFollowModel="{hdv.car_following}" laneChangeModel="SL2015" '
            f'{driver} latAlignment="center" color="{HDV_COLOUR}" guiShape="passenger/sedan"/>\n'
        )
    routes = "".join(
        f'    <route id="{road.copy_id(rid, c)}" edges="{" ".join(road.copy_id(e, c) for e in edges)}"/>\n'
        for c in range(copies)
        for rid, edges in ROUTES.items()
    )
    text = f"<routes>\n{vtype}{routes}</routes>\n"
    path = cache_dir() / "routes" / f"cav-{hashlib.sha256(text.encode()).hexdigest()[:12]}.rou.xml"
    if not path.is_file():
        atomic.write_text(path, text)
    return path


@dataclass(frozen=True)
class RoadGeometry:
    """What the Python side needs of the built network: lane codes and the converging ramp lane's centre line."""

    lane_code: dict[str, int]
    """Lane id -> MAIN, ACCEL or RAMP (internal lanes take the code of the lane they lead to), of every copy."""
    accel_lanes: frozenset[str]
    """The acceleration lane of every copy of the road."""
    accel_lane_length: float
    ramp_x: np.ndarray
    """The converging ramp lane's centre line (world x, world y) and arc length at its shape points."""
    ramp_y: np.ndarray
    ramp_arc: np.ndarray

    def road_lateral(self, x: np.ndarray, y: np.ndarray, lane: np.ndarray) -> np.ndarray:
        """World y -> the road-frame lateral coordinate, in place, and returned.

        On the main road and the merge section the road is straight along +x, so the road frame is the world
        frame. The ramp lane (straight at y = -12.5, then converging onto the acceleration lane) is one lane
        with the acceleration lane: a ramp car's coordinate is its offset from the ramp lane's centre at its x,
        added to the acceleration lane's centre. So one lane is one band of y along its whole length, and two
        cars in it see each other at any distance (docs/shield.md §5a).
        """
        _to_road_frame(x, y, lane, self.ramp_x, self.ramp_y)
        return y

    def world_lateral(self, x: np.ndarray, y: np.ndarray, lane: np.ndarray) -> np.ndarray:
        """The road-frame lateral coordinate -> world y (a new array): :meth:`road_lateral` undone."""
        y = np.array(y, dtype=float)
        on_ramp = lane == RAMP
        if on_ramp.any():
            y[on_ramp] += np.interp(x[on_ramp], self.ramp_x, self.ramp_y) - road.ACCEL_LANE_Y
        return y


@jit
def _to_road_frame(x, y, lane, ramp_x, ramp_y):
    """:meth:`RoadGeometry.road_lateral`, in place. np.interp clamps: before the bend, the straight ramp's centre
    (the table's first point)."""
    for i in range(x.shape[0]):
        if lane[i] == RAMP:
            y[i] -= np.interp(x[i], ramp_x, ramp_y) - road.ACCEL_LANE_Y


@jit
def _kinematics_columns(cols, lane, ramp_x, ramp_y):
    """SUMO's (x, y, speed, compass angle) columns, in place, into the road frame's (x, y, speed, heading): SUMO
    angles are compass degrees (90 = east = +x)."""
    for i in range(cols.shape[1]):
        cols[3, i] = math.radians(90.0 - cols[3, i])
    _to_road_frame(cols[0], cols[1], lane, ramp_x, ramp_y)


@dataclass(frozen=True)
class _Calls:
    """The SUMO calls made every step for every car."""

    position: object
    speed: object
    angle: object
    lane: object
    set_speed: object
    id_count: object
    collisions: object
    time: object


def _per_step_calls(module: ModuleType, api) -> _Calls:
    """libsumo: its SWIG functions themselves, without the Python wrapper each ``vehicle.getX`` is (half the cost of
    a call: ≈ 0.25 instead of 0.5 µs, and a step makes 5 per car); traci: the connection's own methods."""
    raw = getattr(getattr(module, "libsumo", None), "_libsumo", None)
    if raw is not None and hasattr(raw, "vehicle_getPosition"):
        return _Calls(
            raw.vehicle_getPosition, raw.vehicle_getSpeed, raw.vehicle_getAngle, raw.vehicle_getLaneID,
            raw.vehicle_setSpeed, raw.vehicle_getIDCount, raw.simulation_getCollisions, raw.simulation_getTime,
        )  # fmt: skip
    vehicle, simulation = api.vehicle, api.simulation
    return _Calls(
        vehicle.getPosition, vehicle.getSpeed, vehicle.getAngle, vehicle.getLaneID, vehicle.setSpeed,
        vehicle.getIDCount, simulation.getCollisions, simulation.getTime,
    )  # fmt: skip


@functools.cache
def _road_geometry(net_file: str) -> RoadGeometry:
    sumolib = import_sumolib()
    net = sumolib.net.readNet(net_file, withInternal=True)
    family = {road.MAIN_IN: MAIN, road.MAIN_OUT: MAIN, road.RAMP_IN: RAMP, road.RAMP_MERGE: RAMP}
    codes: dict[str, int] = {}
    accel_lanes = set()
    for edge in net.getEdges(withInternal=False):
        _, base = road.copy_of_id(edge.getID())
        for lane in edge.getLanes():
            if base == road.MERGE:
                codes[lane.getID()] = ACCEL if road.copy_of_id(lane.getID())[1] == road.ACCEL_LANE else MAIN
                if codes[lane.getID()] == ACCEL:
                    accel_lanes.add(lane.getID())
            else:
                codes[lane.getID()] = family[base]
    for edge in net.getEdges(withInternal=False):
        for lane in edge.getLanes():
            for conn in lane.getOutgoing():
                if conn.getViaLaneID():
                    codes[conn.getViaLaneID()] = codes[conn.getToLane().getID()]
    accel_length = net.getLane(road.ACCEL_LANE).getLength()
    shape = np.asarray(net.getLane(f"{road.RAMP_MERGE}_0").getShape())
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(shape, axis=0).T))])
    return RoadGeometry(codes, frozenset(accel_lanes), accel_length, shape[:, 0], shape[:, 1], arc)


class Simulation:
    """One SUMO process (libsumo: in this process; traci: a child process) for many episodes.

    ``reset`` removes the previous episode's cars and inserts the new ones in the running simulation
    (≈ 0.3 ms, no new process); an episode that writes FCD reloads SUMO with the FCD option instead.
    ``copies`` > 1 puts that many copies of the road into the network, on the same coordinates, each with its own
    edges and junctions: ``reset`` then places each car on the copy it is given, and one step advances the
    episodes of all copies (SUMO keeps them independent to the bit: docs/architecture.md §4).
    """

    def __init__(
        self,
        scenario: Scenario,
        *,
        backend: str | None = None,
        gui: bool = False,
        install: SumoInstall | None = None,
        extra_args: list[str] | None = None,
        copies: int = 1,
    ) -> None:
        self.scenario = scenario
        self.copies = copies
        self.install = install or find_sumo()
        self.backend_name = "traci" if gui else (backend or scenario.simulation.backend)
        # a backend the caller did not name falls back to traci while another libsumo simulation is open (start)
        self._may_fall_back = backend is None
        self.gui = gui
        self._module: ModuleType = import_backend(self.backend_name)
        self.api = self._module  # libsumo: the module; traci: this simulation's own connection
        self._label = f"marl-hss-sumo-{id(self):x}"
        self.net = road.build_network(install=self.install, copies=copies)
        self.routes = _routes_file(scenario, copies)
        self.extra_args = list(extra_args or [])
        self.geometry = _road_geometry(str(self.net.net_file))
        self._lane_code, self.accel_lane_length = self.geometry.lane_code, self.geometry.accel_lane_length
        self._running = False
        self._fcd_file: Path | None = None
        self._episode = 0
        self._sumo_id: dict[str, str] = {}  # caller's name -> SUMO vehicle id of this episode
        self._name: dict[str, str] = {}
        # the kinds kept apart here, in one place: the background cars (HDVs) by name; every other car is an agent
        self._background: set[str] = set()
        self._reseed = scenario.traffic.hdv.random  # SUMO draws random numbers: every episode reloads it
        self._agent_ids: list[str] | None = None  # the SUMO ids of the present agents, while the cars stay
        self._agent_rows: np.ndarray | None = None  # where they are in the present cars' order
        self._roster: tuple[list[str], list[str]] | None = (
            None  # (names, SUMO ids) while the cars do not change
        )
        self._generation = 0  # counts every change made through this object (see kinematics())
        self._kinematics: tuple[int, float, Kinematics] | None = None
        self._length_cache: dict[int, np.ndarray] = {}
        self.dt = float("nan")

    # ----------------------------------------------------------------------------------------------------------
    def command(self, seed: int, fcd_file: Path | None = None) -> list[str]:
        sim = self.scenario.simulation
        binary = self.install.binary("sumo-gui" if self.gui else "sumo")
        cmd = [str(binary), "-n", str(self.net.net_file), "-r", str(self.routes)]
        cmd += ["--step-length", repr(sim.step_length), "--lateral-resolution", repr(sim.lateral_resolution)]
        cmd += ["--collision.mingap-factor", "0", "--collision.action", sim.collision_action]
        cmd += ["--collision.check-junctions", "true", "--time-to-teleport", "-1", "--seed", str(seed)]
        cmd += ["--no-step-log", "true", "--no-warnings", "true", "--duration-log.disable", "true"]
        if fcd_file is not None:
            cmd += ["--fcd-output", str(fcd_file), "--fcd-output.acceleration", "true"]
        return cmd + self.extra_args

    def start(self, seed: int = 0, fcd_file: Path | None = None) -> None:
        cmd = self.command(seed, fcd_file)
        global _LIBSUMO_OWNER
        if self.backend_name == "libsumo" and not self._running:
            owner = _LIBSUMO_OWNER() if _LIBSUMO_OWNER is not None else None
            if owner is not None and owner is not self and owner._running:
                if not self._may_fall_back:
                    raise SumoError(
                        "libsumo runs one simulation per process and another one is still open: close it first, "
                        "use worker processes, or use the traci backend (--set simulation.backend=traci)"
                    )
                warnings.warn(
                    "libsumo runs one simulation per process and another one is open: this simulation runs on "
                    "traci instead (a SUMO child process: the same trajectories, each step slower; "
                    "docs/architecture.md decision 8)",
                    stacklevel=2,
                )
                self.backend_name = "traci"
                self._module = self.api = import_backend("traci")
        try:
            if self._running:
                self.api.load(cmd[1:])
            elif self.backend_name == "traci":
                self._module.start(cmd, label=self._label)
                self.api = self._module.getConnection(self._label)
            else:
                self.api.start(cmd)
        except Exception as err:  # SUMO's own exception types: libsumo.TraCIException, FatalTraCIError
            raise SumoError(f"SUMO failed to start with `{' '.join(cmd)}`: {err}") from None
        if self.backend_name == "libsumo":
            _LIBSUMO_OWNER = weakref.ref(self)
        self._running = True
        self._fcd_file = fcd_file
        # libsumo's simulationStep wraps its raw step with step listeners and, up to SUMO 1.15, a collection of every
        # domain's subscription results: none are used here, so step it raw (read after start: tracing rebinds it)
        self._advance = getattr(self._module, "_libsumo_step", None) or self.api.simulationStep
        self._calls = _per_step_calls(self._module, self.api)
        self.dt = float(self.api.simulation.getDeltaT())
        self._sumo_id.clear()
        self._name.clear()
        self._background.clear()
        self._changed()

    def _changed(self, roster: bool = True) -> None:
        """Something changed through this object: no cached kinematics; ``roster``: the set of cars too."""
        self._generation += 1
        self._kinematics = None
        if roster:
            self._roster = self._agent_ids = self._agent_rows = None

    def _ids(self) -> tuple[list[str], list[str]]:
        """(names, SUMO ids) of the present cars, rebuilt only when cars are added or removed."""
        roster = self._roster
        if roster is None:
            roster = self._roster = (list(self._sumo_id), list(self._sumo_id.values()))
        return roster

    def close(self) -> None:
        if self._running:
            self._running = False
            self.api.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # at interpreter shutdown SUMO may be gone already
            self.close()

    def __enter__(self) -> Simulation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----------------------------------------------------------------------------------------------------------
    def reset(
        self,
        cars: list[tuple[str, Spawn]],
        seed: int,
        fcd_file: Path | None = None,
        copy_of: list[int] | None = None,
    ) -> Snapshot:
        """Start a new episode with ``cars`` = [(name, spawn)], car k on copy ``copy_of[k]`` of the road (default:
        all on copy 0); returns the snapshot after insertion, the cars in the order given. A spawn of kind
        ``"hdv"`` is a background car: SUMO's own models drive it (:meth:`is_agent`)."""
        if copy_of is not None and any(not 0 <= c < self.copies for c in copy_of):
            raise ValueError(
                f"copy_of: every copy must lie in 0..{self.copies - 1}, got {sorted(set(copy_of))}"
            )
        # a fresh run: so the FCD file holds just this episode; and, with random human drivers, so that SUMO's
        # random streams start from this episode's seed (in a running simulation they go on from the last one)
        if not self._running or fcd_file is not None or self._fcd_file is not None or self._reseed:
            self.start(seed, fcd_file)
        else:
            present = set(self.api.vehicle.getIDList())
            for sumo_id in self._sumo_id.values():
                if sumo_id in present:
                    self.api.vehicle.remove(sumo_id)
            self._sumo_id.clear()
            self._name.clear()
            self._background.clear()
            self._changed()
        self._episode += 1
        for k, (name, spawn) in enumerate(cars):
            self._add(name, spawn, copy_of[k] if copy_of is not None else 0)
        # Insert standing (SUMO's insertion check would refuse a fast car close behind a slow one), then give
        # every car its speed at once; SUMO inserts at the end of a step.
        self._advance()
        pending = [self._name[v] for v in self.api.simulation.getPendingVehicles() if v in self._name]
        if pending:
            raise SumoError(f"SUMO could not insert {pending}: cars overlap at their spawn positions")
        for name, spawn in cars:
            self.api.vehicle.setPreviousSpeed(self._sumo_id[name], spawn.speed)
        self._changed()
        snap = self.snapshot()
        half = self.scenario.vehicle.length / 2
        for name, spawn, x in zip(snap.names, (spawn for _, spawn in cars), snap.x.tolist(), strict=True):
            if abs(x - (spawn.x + half)) > SPAWN_TOLERANCE:
                raise SumoError(
                    f"SUMO put {name} with its front bumper at x = {x:.2f} m, not at the requested "
                    f"{spawn.x + half:.2f} m ({'ramp' if spawn.on_ramp else 'main road'}): a spawn must lie on "
                    "the road (see the scenario's traffic.*_spawn_x and traffic.spawn_noise)"
                )
        return snap

    def _add(self, name: str, spawn: Spawn, copy: int = 0) -> None:
        api, half = self.api, self.scenario.vehicle.length / 2
        sumo_id = f"{name}.{self._episode}"
        route, lane, pos = self._place(
            spawn.on_ramp, spawn.x + half
        )  # spawns are centres; SUMO uses the front
        agent = spawn.kind == "cav"
        if not agent and not self.scenario.traffic.hdv.enabled:
            raise SumoError(
                f"{name} is a human-driven car, but the scenario has no HDVs (traffic.hdv): set "
                "traffic.hdv.share or traffic.hdv.*_count_draws, whose vType the routes then hold"
            )
        api.vehicle.add(
            sumo_id, road.copy_id(route, copy), typeID=VTYPE_ID if agent else HDV_VTYPE_ID, depart="now",
            departLane=str(lane), departPos=f"{pos:.6f}", departSpeed="0",
        )  # fmt: skip
        if agent:
            api.vehicle.setSpeedMode(sumo_id, 0)  # no safe speed, no accel limits: the shield keeps it safe
            api.vehicle.setLaneChangeMode(sumo_id, 0)  # no lane changes of SUMO's own; ours are never vetoed
            api.vehicle.setSpeed(sumo_id, spawn.speed)
        else:  # SUMO's own driver, with SUMO's own safety (speed and lane-change modes left at their defaults)
            self._background.add(name)
        self._sumo_id[name] = sumo_id
        self._name[sumo_id] = name
        self._changed()

    def _place(self, on_ramp: bool, front_x: float) -> tuple[str, int, float]:
        """(route, lane index, lane position) of a car whose front bumper is at ``front_x``."""
        merge_begin = road.MERGE_START_X + 0.1  # after the 0.1 m junction
        if front_x > road.MERGE_END_X + 0.1:
            if on_ramp:
                raise SumoError(
                    f"a ramp car cannot start at x = {front_x:.1f} m, past the acceleration lane's end"
                )
            return "r_out", 0, front_x - (road.MERGE_END_X + 0.1)
        if front_x > merge_begin:
            return "r_merge", 0 if on_ramp else 1, front_x - merge_begin
        if not on_ramp:
            return "r_main", 0, front_x
        if front_x <= road.RAMP_STRAIGHT_END_X:
            return "r_ramp", 0, front_x
        return "r_ramp_late", 0, float(np.interp(front_x, self.geometry.ramp_x, self.geometry.ramp_arc))

    # ----------------------------------------------------------------------------------------------------------
    @property
    def names(self) -> list[str]:
        return list(self._sumo_id)

    def is_agent(self, name: str) -> bool:
        """Whether the car ``name`` is an agent (a CAV, commanded through this object) rather than background
        (an HDV, which SUMO drives: :meth:`set_speeds` and :meth:`move_lateral` leave it alone)."""
        return name not in self._background

    @property
    def background(self) -> frozenset[str]:
        """The names of the background cars (HDVs) of this episode still in the simulation."""
        return frozenset(self._background)

    def sumo_id(self, name: str) -> str:
        """SUMO's vehicle id of the car ``name`` in this episode (for calls to :attr:`api` by hand)."""
        return self._sumo_id[name]

    @property
    def time(self) -> float:
        return float(self.api.simulation.getTime())

    def snapshot(self) -> Snapshot:
        vehicle = self.api.vehicle
        names, ids = self._ids()
        names = list(names)
        n = len(names)
        cols = np.empty((7, n))
        lane = np.empty(n, dtype=np.int8)
        lane_ids = []
        for i, vid in enumerate(ids):
            x, y = vehicle.getPosition(vid)
            lane_id = vehicle.getLaneID(vid)
            lane_ids.append(lane_id)
            lane[i] = self._lane_code.get(lane_id, MAIN)
            cols[:, i] = (
                x, y, vehicle.getLanePosition(vid), vehicle.getLateralLanePosition(vid), vehicle.getSpeed(vid),
                vehicle.getLateralSpeed(vid), vehicle.getAngle(vid),
            )  # fmt: skip
        heading = np.radians(90.0 - cols[6])  # SUMO angles are compass degrees: 90 = east = +x
        self.geometry.road_lateral(cols[0], cols[1], lane)
        length = np.full(n, self.scenario.vehicle.length)
        snap = Snapshot(
            self.time,
            names,
            cols[0],
            cols[1],
            lane,
            cols[2],
            cols[3],
            cols[4],
            cols[5],
            heading,
            length,
            lane_ids,
        )
        self._kinematics = (self._generation, snap.time, snap)
        return snap

    def kinematics(self) -> Kinematics:
        """Position, lane, speed and heading of every car: a controller's per-step read (4 getters per car).

        The object is cached until anything changes through this Simulation or SUMO's clock moves, so asking
        twice between two steps costs nothing; it is shared: do not modify its arrays. It may be the
        :class:`Snapshot` last taken (a superset with the same values).
        """
        calls = self._calls
        time = float(calls.time())
        cached = self._kinematics
        if cached is not None and cached[0] == self._generation and cached[1] == time:
            return cached[2]
        names, ids = self._ids()
        n = len(ids)
        position, speed_of, angle_of, lane_of, code = (
            calls.position, calls.speed, calls.angle, calls.lane, self._lane_code.get
        )  # fmt: skip
        # one row (x, y, speed, angle, lane code) per car, one conversion; then 4 contiguous columns and the codes
        table = np.array(
            [(*position(v), speed_of(v), angle_of(v), code(lane_of(v), MAIN)) for v in ids], dtype=float
        ).reshape(n, 5)
        cols = np.ascontiguousarray(table[:, :4].T)
        lane = table[:, 4].astype(np.int8)
        _kinematics_columns(cols, lane, self.geometry.ramp_x, self.geometry.ramp_y)
        kin = Kinematics(time, list(names), cols[0], cols[1], lane, cols[2], cols[3], self._lengths(n), cols)
        self._kinematics = (self._generation, time, kin)
        return kin

    def _lengths(self, n: int) -> np.ndarray:
        """The cars' lengths (all of the scenario's one type), shared read-only between reads of ``n`` cars."""
        cached = self._length_cache.get(n)
        if cached is None:
            cached = self._length_cache[n] = np.full(n, self.scenario.vehicle.length)
            cached.flags.writeable = False
        return cached

    def set_speeds(self, names: list[str], speeds: np.ndarray) -> None:
        """Command the speeds of the cars ``names``; background cars among them are skipped (SUMO drives them)."""
        set_speed = self._calls.set_speed
        present, ids = self._ids()
        values = speeds.tolist() if isinstance(speeds, np.ndarray) else [float(v) for v in speeds]
        if self._background:
            if names == present:
                if self._agent_ids is None:
                    rows = [i for i, name in enumerate(present) if name not in self._background]
                    self._agent_rows, self._agent_ids = np.array(rows, np.int64), [ids[i] for i in rows]
                ids, values = self._agent_ids, [values[i] for i in self._agent_rows.tolist()]
            else:
                pairs = [(n, v) for n, v in zip(names, values, strict=True) if n not in self._background]
                ids, values = [self._sumo_id[n] for n, _ in pairs], [v for _, v in pairs]
        elif names != present:
            ids = [self._sumo_id[name] for name in names]
        self._changed(roster=False)
        for sumo_id, speed in zip(ids, values, strict=True):
            set_speed(sumo_id, speed)

    def move_lateral(self, name: str, lateral_distance: float) -> None:
        """Ask SUMO to shift the car sideways by ``lateral_distance`` (m, + = left), at its lateral limits.
        Calling it again with the distance back to the origin lane aborts a manoeuvre midway. A background car
        is an error: SUMO's lane-change model moves it."""
        if name in self._background:
            raise ValueError(f"move_lateral: {name} is a background car (an HDV): SUMO's own model steers it")
        self._changed(roster=False)
        self.api.vehicle.changeSublane(self._sumo_id[name], float(lateral_distance))

    def remove(self, names: list[str]) -> None:
        present = set(self.api.vehicle.getIDList())
        self._changed()
        for name in names:
            sumo_id = self._sumo_id.pop(name, None)
            if sumo_id is not None:
                self._name.pop(sumo_id, None)
                self._background.discard(name)
                if sumo_id in present:
                    self.api.vehicle.remove(sumo_id)

    def step(self, before: Snapshot | Kinematics | None = None) -> StepEvents:
        """Advance SUMO one step and report crashes (contact, lane end) and cars that left the road.
        Crashed cars are removed from the simulation and from ``names``. ``before``, the snapshot taken
        before this step, tells a rear-end from a side collision (SUMO 1.15 does not). A crash's ``cause`` is the
        kind of SUMO's collider. Only an agent can hit the lane's end: SUMO stops a background car before it."""
        self._advance()
        self._changed(roster=False)
        events = StepEvents()
        calls = self._calls
        collisions = calls.collisions()
        # only our cars (of both kinds) are in the simulation: when SUMO still holds as many, none has left
        # (the set is skipped)
        alive = None if calls.id_count() == len(self._name) else set(self.api.vehicle.getIDList())
        near_wall = None
        if before is not None:  # only cars that were on the acceleration lane within a step of its end
            near_wall = set()
            lanes = before.lane.tolist()
            if ACCEL in lanes:
                limit = road.MERGE_END_X - (self.scenario.vehicle.max_speed * self.dt + 1.0)
                xs = before.x.tolist()
                near_wall = {
                    before.names[i] for i, lane in enumerate(lanes) if lane == ACCEL and xs[i] > limit
                }
        if not collisions and alive is None and near_wall is not None and not near_wall:
            return events  # the common step: nothing to report
        time = float(calls.time())
        seen: set[str] = set()
        for collision in collisions:
            pair = tuple(self._name[v] for v in (collision.collider, collision.victim) if v in self._name)
            # a chain (a hits b, b hits c in one step) comes as two pairs: c crashed too, it did not leave
            new = tuple(p for p in pair if p not in seen)
            if not new:
                continue
            seen.update(new)
            kind = "side" if collision.type == "side" else "rear-end"
            collider = self._name.get(collision.collider)
            cause = "hdv" if collider in self._background else "cav"
            if len(pair) == 2 and all(name in self._background for name in pair):
                cause = "hdvs"
            if before is not None and len(pair) == 2:
                where = before.index()
                if pair[0] in where and pair[1] in where:
                    lateral = abs(before.y[where[pair[0]]] - before.y[where[pair[1]]])
                    kind = "rear-end" if lateral < 0.5 * self.scenario.vehicle.width else "side"
                    if self._background:  # mixed traffic: who caused it (pure CAV traffic: always a CAV)
                        at = [where[name] for name in pair]
                        cars = tuple(
                            (name in self._background, float(before.x[i]), float(before.y[i]))
                            for name, i in zip(pair, at, strict=True)
                        )
                        cause = crash_cause(kind, cars, collider in self._background)
            events.crashes.append(Crash(new, kind, time, cause))
        for sumo_id, name in list(self._name.items()):
            if name in seen:
                continue
            if alive is not None and sumo_id not in alive:
                events.left.append(name)
            elif (
                (near_wall is None or name in near_wall)
                and name not in self._background
                and self._at_lane_end(sumo_id)
            ):
                seen.add(name)
                events.crashes.append(Crash((name,), "lane-end", time))
        if seen or events.left:
            self.remove([n for n in seen] + events.left)
        return events

    def _at_lane_end(self, sumo_id: str) -> bool:
        vehicle = self.api.vehicle
        return (
            vehicle.getLaneID(sumo_id) in self.geometry.accel_lanes
            and vehicle.getLanePosition(sumo_id) >= self.accel_lane_length - LANE_END_TOLERANCE
        )
