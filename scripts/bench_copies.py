"""What SUMO's step costs per episode when K copies of the on-ramp share one simulation (issue 12's "several
episodes in one SUMO").

    python scripts/bench_copies.py [--copies 1,4,8,16] [--cars 8] [--steps 300] [--gap 100]

Builds K copies of networks/onramp.*.xml side by side (``--gap`` m apart, default 100; 0 puts them on the same
coordinates, each on edges and junctions of its own; ids prefixed) with netconvert, puts ``--cars``
cars on each copy's main road at 25 m/s (speed mode 0, lane-change mode 0, as the env does), and times
``simulationStep`` with one ``setSpeed`` per car per step, and apart from it the env's four getters per car.
Each row also gives how many vehicles SUMO still held after the last step (cars × copies: no copy lost one).
Reported per copy-step (one episode's SUMO step), so K = 1 is today's cost and the others what sharing would cost.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import tempfile
import time
from pathlib import Path

from marl_hss_sumo.sumo.locate import find_sumo, import_backend
from marl_hss_sumo.sumo.network import NETCONVERT_OPTIONS, network_inputs

GAP_Y = 100.0  # m between copies: far beyond any car's perception


def build_copies(k: int, folder: Path, gap: float = GAP_Y) -> tuple[Path, Path]:
    """(net.xml, rou.xml) of ``k`` copies of the on-ramp, ids prefixed ``c<i>_``, copy i shifted by ``gap``·i m
    sideways (0: all copies on the same coordinates, separate edges and junctions)."""
    parts = {}
    for path in network_inputs():
        kind = path.name.split(".")[1]
        text = re.sub(r"<!--.*?-->", "", path.read_text(), flags=re.S)
        tag, inner = re.search(r"<(nodes|edges|connections)>(.*)</\1>", text, re.S).groups()
        copies = []
        for i in range(k):
            dy = -gap * i
            s = re.sub(r'\b(id|from|to)="([a-z_]+)"', lambda m, i=i: f'{m[1]}="c{i}_{m[2]}"', inner)
            s = re.sub(
                r'shape="([^"]+)"',
                lambda m, dy=dy: (
                    'shape="'
                    + " ".join(f"{p.split(',')[0]},{float(p.split(',')[1]) + dy:.4f}" for p in m[1].split())
                    + '"'
                ),
                s,
            )
            copies.append(re.sub(r'\by="([-0-9.]+)"', lambda m, dy=dy: f'y="{float(m[1]) + dy}"', s))
        parts[kind] = folder / f"copies{k}-{gap:g}.{kind}.xml"
        parts[kind].write_text(f"<{tag}>{''.join(copies)}</{tag}>")
    net = folder / f"copies{k}-{gap:g}.net.xml"
    netconvert = str(find_sumo().binary("netconvert"))
    cmd = [
        netconvert,
        "-n",
        parts["nod"],
        "-e",
        parts["edg"],
        "-x",
        parts["con"],
        "-o",
        net,
        *NETCONVERT_OPTIONS,
    ]
    subprocess.run([str(c) for c in cmd], check=True, capture_output=True)
    routes = "".join(
        f'<route id="c{i}_main" edges="c{i}_main_in c{i}_merge c{i}_main_out"/>' for i in range(k)
    )
    rou = folder / f"copies{k}-{gap:g}.rou.xml"
    rou.write_text(
        '<routes><vType id="cav" length="5" width="2" minGap="2.5" maxSpeed="40" accel="6" decel="12.5" '
        'emergencyDecel="12.5" sigma="0" latAlignment="center"/>' + routes + "</routes>"
    )
    return net, rou


def measure(k: int, cars: int, steps: int, folder: Path, gap: float = GAP_Y) -> tuple[float, float, int]:
    """(µs of SUMO per copy-step, µs of the four getters per copy-step, vehicles SUMO held after the last step:
    ``cars`` × ``k`` unless a copy lost cars)."""
    net, rou = build_copies(k, folder, gap)
    sumo = import_backend("libsumo")
    sumo.start(["sumo", "-n", str(net), "-r", str(rou), "--step-length", "0.067", "--lateral-resolution", "0.8",
                "--collision.mingap-factor", "0", "--collision.action", "remove", "--no-step-log", "true",
                "--no-warnings", "true", "--duration-log.disable", "true"])  # fmt: skip
    try:
        step = getattr(sumo, "_libsumo_step", None) or sumo.simulationStep
        ids = []
        for i in range(k):
            for j in range(cars):
                vid = f"c{i}_{j}"
                sumo.vehicle.add(vid, f"c{i}_main", typeID="cav", depart="now", departPos=str(15 + 30 * j),
                                 departSpeed="0")  # fmt: skip
                sumo.vehicle.setSpeedMode(vid, 0)
                sumo.vehicle.setLaneChangeMode(vid, 0)
                ids.append(vid)
        step()
        for vid in ids:
            sumo.vehicle.setPreviousSpeed(vid, 25.0)
        vehicle = sumo.vehicle
        t0 = time.perf_counter()
        for _ in range(steps):
            for vid in ids:
                vehicle.setSpeed(vid, 25.0)
            step()
        stepping = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(steps):
            for vid in ids:
                vehicle.getPosition(vid), vehicle.getLaneID(vid), vehicle.getSpeed(vid), vehicle.getAngle(vid)
        reading = time.perf_counter() - t0
        held = sumo.vehicle.getIDCount()
    finally:
        sumo.close()
    return stepping / steps / k * 1e6, reading / steps / k * 1e6, held


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--copies", default="1,4,8,16")
    parser.add_argument("--cars", type=int, default=8)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--gap", type=float, default=GAP_Y, help="m between copies (0: on top of each other)")
    args = parser.parse_args(argv)
    copies = [int(c) for c in args.copies.split(",")]
    with tempfile.TemporaryDirectory() as folder:
        rows = [(k, *measure(k, args.cars, args.steps, Path(folder), args.gap)) for k in copies]
    base = rows[0][1]
    print(f"{args.cars} cars per copy, copies {args.gap:g} m apart, {args.steps} steps; µs per copy-step (one "
          "episode's SUMO step)")  # fmt: skip
    print("| copies | vehicles in SUMO | SUMO step + setSpeed [µs] | × K = 1 | four getters per car [µs] |")
    print("|---|---|---|---|---|")
    for k, stepping, reading, held in rows:
        print(f"| {k} | {held} | {stepping:.1f} | {stepping / base:.2f} | {reading:.1f} |")


if __name__ == "__main__":
    main()
