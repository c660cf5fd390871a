"""Replaying an FCD file in sumo-gui (or headless sumo, to check the replay).

SUMO ≥ 1.20 replays natively (``--device.fcd-replay.files``, approximate: lane changes lag). For older SUMO
(Debian's 1.15) and for an exact replay, every frame's vehicles are placed with ``moveToXY`` through traci
(docs/architecture.md §4: position error 0.0000 m).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import time as clock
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


def playback_options(scenario: Scenario, speed: float) -> list[str]:
    """sumo-gui playing at once at ``speed`` × real time (a delay per step of step length / speed)."""
    if not speed > 0:
        raise SumoError(f"--speed must be > 0 (1 = real time), got {speed:g}")
    return ["--start", "--delay", f"{scenario.step_length * 1000.0 / speed:.0f}"]


def native_replay_command(
    fcd: Path, scenario: Scenario, *, gui: bool = True, install: SumoInstall | None = None, speed: float = 1.0
):
    install = install or find_sumo()
    if not install.native_fcd_replay:
        raise SumoError(f"SUMO {install.version_string} has no native FCD replay (needs ≥ 1.20); use --exact")
    net = road.build_network(install=install).net_file
    binary = install.binary("sumo-gui" if gui else "sumo")
    return [str(binary), "-n", str(net), "-a", str(_routes_file(scenario)), "--device.fcd-replay.files", str(fcd),
            "--step-length", repr(scenario.simulation.step_length), "--no-step-log", "true",
            *(playback_options(scenario, speed) if gui else [])]  # fmt: skip


VIEW = "View #0"
MERGE_AREA = (230.0, -22.0, 530.0, 8.0)  # world xmin, ymin, xmax, ymax a screenshot shows


def replay_exact(
    fcd: Path,
    scenario: Scenario,
    *,
    gui: bool = True,
    install: SumoInstall | None = None,
    speed: float = 1.0,
    keep_open: bool = True,
    screenshot: Path | None = None,
    at: float | None = None,
) -> int:
    """Drive sumo(-gui) through traci, placing each recorded vehicle with moveToXY; returns frames replayed.

    With ``gui``: plays at ``speed`` × real time and, with ``keep_open``, holds the last frame until the window is
    closed. ``screenshot``: save the view of the merge area at time ``at`` (default: the last frame) as a PNG,
    then stop."""
    install = install or find_sumo()
    traci = import_backend("traci")
    net = road.build_network(install=install).net_file
    binary = install.binary("sumo-gui" if gui or screenshot else "sumo")
    cmd = [str(binary), "-n", str(net), "-r", str(_routes_file(scenario)), "--step-length",
           repr(scenario.simulation.step_length), "--no-step-log", "true", "--collision.action", "none",
           "--no-warnings", "true"]  # fmt: skip
    if screenshot is not None:
        cmd += ["--start", "--quit-on-end", "--window-size", "1280,480"]
    elif gui:
        cmd += playback_options(scenario, speed)
    label = f"replay-{id(cmd):x}"
    traci.start(cmd, label=label)
    conn = traci.getConnection(label)
    frames = 0
    try:
        if screenshot is not None:
            conn.gui.setBoundary(VIEW, *MERGE_AREA)
        known: set[str] = set()
        for time, vehicles in read_fcd(fcd):  # streamed
            present = set()
            for record in vehicles:
                vid, edge, lane, x, y, angle, speed_now = parse_vehicle(record, fcd, time)
                present.add(vid)
                if vid not in known:
                    conn.vehicle.add(vid, next(iter(ROUTES)), typeID=VTYPE_ID, depart="now")
                    conn.vehicle.setSpeedMode(vid, 0)
                    conn.vehicle.setLaneChangeMode(vid, 0)
                    known.add(vid)
                conn.vehicle.moveToXY(vid, edge, lane, x, y, angle, keepRoute=2)
                conn.vehicle.setSpeed(vid, speed_now)
            for gone in known - present:
                if gone in conn.vehicle.getIDList():
                    conn.vehicle.remove(gone)
            known &= present
            conn.simulationStep()
            frames += 1
            if screenshot is not None and at is not None and time >= at - 1e-9:
                break
        if screenshot is not None:  # at ``at``, or at the last frame
            screenshot.parent.mkdir(parents=True, exist_ok=True)
            conn.gui.screenshot(VIEW, str(screenshot.resolve()))
            conn.simulationStep()  # sumo-gui takes the screenshot when it next draws
            return frames
        if gui and keep_open:  # the last frame stays until the window is closed
            for vid in conn.vehicle.getIDList():
                conn.vehicle.setSpeed(vid, 0.0)
            _hold(conn)
    finally:
        with contextlib.suppress(Exception):  # a closed window has closed the connection already
            conn.close()
    return frames


def _hold(conn) -> None:
    """Keep stepping (at the GUI's delay, with nothing moving) until the user closes sumo-gui."""
    traci = import_backend("traci")
    with contextlib.suppress(traci.exceptions.FatalTraCIError, ConnectionError):
        while True:
            conn.simulationStep()


def launch_native(fcd: Path, scenario: Scenario, *, gui: bool = True, speed: float = 1.0) -> int:
    return subprocess.run(native_replay_command(fcd, scenario, gui=gui, speed=speed), check=False).returncode


@contextlib.contextmanager
def display():
    """A display for sumo-gui: the current one (``DISPLAY``), else a private Xvfb for as long as the block runs."""
    if os.environ.get("DISPLAY"):
        yield os.environ["DISPLAY"]
        return
    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        raise SumoError("no display and no Xvfb: install it (apt-get install -y xvfb) or set DISPLAY")
    for number in range(99, 199):
        if not Path(f"/tmp/.X11-unix/X{number}").exists() and not Path(f"/tmp/.X{number}-lock").exists():
            break
    server = subprocess.Popen([xvfb, f":{number}", "-screen", "0", "1280x1024x24", "-nolisten", "tcp"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        for _ in range(100):  # up to 5 s for the server's socket
            if Path(f"/tmp/.X11-unix/X{number}").exists():
                break
            clock.sleep(0.05)
        os.environ["DISPLAY"] = f":{number}"
        yield f":{number}"
    finally:
        os.environ.pop("DISPLAY", None)
        server.terminate()
        server.wait(timeout=10)


def display_status() -> str:
    """For ``doctor``: which display sumo-gui would use."""
    if os.environ.get("DISPLAY"):
        return f"DISPLAY={os.environ['DISPLAY']}"
    return (
        "none; Xvfb available (screenshots work)"
        if shutil.which("Xvfb")
        else "none, and no Xvfb (apt-get install xvfb)"
    )
