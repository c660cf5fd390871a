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
                yield float(element.get("time", "0")), [dict(v.attrib) for v in element.findall("vehicle")]
                element.clear()
    except ET.ParseError as err:
        raise SumoError(f"{path} is not a complete FCD XML file ({err})") from None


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
        for _, vehicles in read_fcd(fcd):
            present = set()
            for v in vehicles:
                vid = v["id"]
                present.add(vid)
                if vid not in known:
                    conn.vehicle.add(vid, next(iter(ROUTES)), typeID=VTYPE_ID, depart="now")
                    conn.vehicle.setSpeedMode(vid, 0)
                    conn.vehicle.setLaneChangeMode(vid, 0)
                    known.add(vid)
                edge = v.get("lane", "").rsplit("_", 1)[0]
                lane = int(v.get("lane", "_0").rsplit("_", 1)[1])
                conn.vehicle.moveToXY(
                    vid, edge, lane, float(v["x"]), float(v["y"]), float(v["angle"]), keepRoute=2
                )
                conn.vehicle.setSpeed(vid, float(v["speed"]))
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
