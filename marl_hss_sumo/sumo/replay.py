"""Replaying an FCD file in sumo-gui (or headless sumo, to check the replay).

SUMO ≥ 1.20 replays natively (``--device.fcd-replay.files``, approximate: lane changes lag). For older SUMO
(Debian's 1.15) and for an exact replay, every frame's vehicles are placed with ``moveToXY`` through traci
(docs/architecture.md §4: position error 0.0000 m).
"""

from __future__ import annotations

import subprocess
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from pathlib import Path

from marl_hss_sumo.scenario import Scenario
from marl_hss_sumo.sumo import network as road
from marl_hss_sumo.sumo.locate import SumoError, SumoInstall, find_sumo, import_backend
from marl_hss_sumo.sumo.simulation import ROUTES, VTYPE_ID, _routes_file


def read_fcd(path: Path) -> Iterator[tuple[float, list[dict[str, str]]]]:
    """(time, [vehicle attributes]) per ``<timestep>``, streamed."""
    if not path.is_file():
        raise SumoError(
            f"FCD file {path} does not exist; write one with `marl-hss-sumo evaluate RUN --fcd K`"
        )
    try:
        for _, element in ET.iterparse(path, events=("end",)):
            if element.tag == "timestep":
                try:
                    time = float(element.get("time", ""))
                except ValueError:
                    raise SumoError(
                        f"{path}: a <timestep> has no valid time ({element.get('time')!r})"
                    ) from None
                yield time, [dict(v.attrib) for v in element.findall("vehicle")]
                element.clear()
    except ET.ParseError as err:
        raise SumoError(f"{path} is not a complete FCD XML file ({err})") from None


FCD_FIELDS = ("id", "x", "y", "angle", "speed", "lane")  # what a replay needs of each vehicle record


def parse_vehicle(
    record: dict[str, str], path: Path, time: float
) -> tuple[str, str, int, float, float, float, float]:
    """(id, edge, lane index, x, y, angle, speed) of one FCD vehicle record, or a SumoError naming what is wrong."""
    missing = [key for key in FCD_FIELDS if key not in record]
    if missing:
        raise SumoError(
            f"{path}: a vehicle record at t = {time:g} s lacks {', '.join(missing)} (a replay needs "
            f"{', '.join(FCD_FIELDS)}; `marl-hss-sumo evaluate RUN --fcd K` writes them)"
        )
    edge, _, index = record["lane"].rpartition("_")
    try:
        return (
            record["id"], edge, int(index), float(record["x"]), float(record["y"]), float(record["angle"]),
            float(record["speed"]),
        )  # fmt: skip
    except ValueError:
        shown = {key: record[key] for key in FCD_FIELDS[1:]}
        raise SumoError(
            f"{path}: the record of vehicle {record['id']!r} at t = {time:g} s has a value that is not a number "
            f"or a lane id: {shown}"
        ) from None


def native_replay_command(
    fcd: Path, scenario: Scenario, *, gui: bool = True, install: SumoInstall | None = None
):
    install = install or find_sumo()
    if not install.native_fcd_replay:
        raise SumoError(f"SUMO {install.version_string} has no native FCD replay (needs ≥ 1.20); use --exact")
    net = road.build_network(install=install).net_file
    binary = install.binary("sumo-gui" if gui else "sumo")
    return [str(binary), "-n", str(net), "-a", str(_routes_file(scenario)), "--device.fcd-replay.files", str(fcd),
            "--step-length", repr(scenario.simulation.step_length), "--no-step-log", "true"]  # fmt: skip


def replay_exact(
    fcd: Path, scenario: Scenario, *, gui: bool = True, install: SumoInstall | None = None
) -> int:
    """Drive sumo(-gui) through traci, placing each recorded vehicle with moveToXY; returns frames replayed."""
    install = install or find_sumo()
    traci = import_backend("traci")
    net = road.build_network(install=install).net_file
    binary = install.binary("sumo-gui" if gui else "sumo")
    cmd = [str(binary), "-n", str(net), "-r", str(_routes_file(scenario)), "--step-length",
           repr(scenario.simulation.step_length), "--no-step-log", "true", "--collision.action", "none",
           "--no-warnings", "true"]  # fmt: skip
    if gui:
        cmd += ["--start", "--quit-on-end"]
    label = f"replay-{id(cmd):x}"
    traci.start(cmd, label=label)
    conn = traci.getConnection(label)
    frames = 0
    try:
        known: set[str] = set()
        for time, vehicles in read_fcd(fcd):
            present = set()
            for record in vehicles:
                vid, edge, lane, x, y, angle, speed = parse_vehicle(record, fcd, time)
                present.add(vid)
                if vid not in known:
                    conn.vehicle.add(vid, next(iter(ROUTES)), typeID=VTYPE_ID, depart="now")
                    conn.vehicle.setSpeedMode(vid, 0)
                    conn.vehicle.setLaneChangeMode(vid, 0)
                    known.add(vid)
                conn.vehicle.moveToXY(vid, edge, lane, x, y, angle, keepRoute=2)
                conn.vehicle.setSpeed(vid, speed)
            for gone in known - present:
                if gone in conn.vehicle.getIDList():
                    conn.vehicle.remove(gone)
            known &= present
            conn.simulationStep()
            frames += 1
    finally:
        conn.close()
    return frames


def launch_native(fcd: Path, scenario: Scenario, *, gui: bool = True) -> int:
    return subprocess.run(native_replay_command(fcd, scenario, gui=gui), check=False).returncode
