"""What SUMO's step costs per episode when K copies of the on-ramp share one simulation.

    python scripts/bench.py copies [--copies 1,4,8,16] [--cars 8] [--steps 300] [--gap 100]

Builds K copies of networks/onramp.*.xml with the package's network copier (``build_network(copies=K)``: each
copy on edges and junctions of its own, ids prefixed; copy i ``--gap``·i m to the right, default 100; 0 puts them
on the same coordinates, as the env does), starts SUMO with the env's own command line and routes, puts
``--cars`` cars on each copy's main road at 25 m/s (speed mode 0, lane-change mode 0, as the env does), and times
``simulationStep`` with one ``setSpeed`` per car per step, and apart from it the env's four getters per car.
Each row also gives how many vehicles SUMO still held after the last step (cars × copies: no copy lost one).
Reported per copy-step (one episode's SUMO step), so K = 1 is today's cost and the others what sharing would cost.
"""

from __future__ import annotations

import time

from benchlib.replay import copies_command
from marl_hss_sumo.scenario import load_scenario
from marl_hss_sumo.sumo.locate import import_backend
from marl_hss_sumo.sumo.network import copy_id
from marl_hss_sumo.sumo.simulation import VTYPE_ID

GAP_Y = 100.0  # m between copies by default: far beyond any car's perception


def measure(k: int, cars: int, steps: int, gap: float = GAP_Y) -> tuple[float, float, int]:
    """(µs of SUMO per copy-step, µs of the four getters per copy-step, vehicles SUMO held after the last step:
    ``cars`` × ``k`` unless a copy lost cars)."""
    _, command = copies_command(load_scenario("moderate"), k, gap)
    sumo = import_backend("libsumo")
    sumo.start(command)
    try:
        step = getattr(sumo, "_libsumo_step", None) or sumo.simulationStep
        ids = []
        for i in range(k):
            for j in range(cars):
                vid = f"c{i}_{j}"
                sumo.vehicle.add(vid, copy_id("r_main", i), typeID=VTYPE_ID, depart="now",
                                 departPos=str(15 + 30 * j), departSpeed="0")  # fmt: skip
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


def run(copies: str = "1,4,8,16", cars: int = 8, steps: int = 300, gap: float | None = None) -> None:
    """``copies``: comma-separated K; ``gap``: m between copies (default :data:`GAP_Y`; 0: on top of each other)."""
    gap = GAP_Y if gap is None else gap
    rows = [(k, *measure(k, cars, steps, gap)) for k in (int(c) for c in copies.split(","))]
    base = rows[0][1]
    print(f"{cars} cars per copy, copies {gap:g} m apart, {steps} steps; µs per copy-step (one "
          "episode's SUMO step)")  # fmt: skip
    print("| copies | vehicles in SUMO | SUMO step + setSpeed [µs] | × K = 1 | four getters per car [µs] |")
    print("|---|---|---|---|---|")
    for k, stepping, reading, held in rows:
        print(f"| {k} | {held} | {stepping:.1f} | {stepping / base:.2f} | {reading:.1f} |")
