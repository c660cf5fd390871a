"""Reset time per episode and SUMO step time for 8 CAVs, with whichever SUMO this interpreter finds.

    python scripts/bench.py sim [--episodes 31] [--steps 300]

Run it once in the PyPI-wheel venv (SUMO 1.28) and once in the Debian venv (SUMO 1.15) to compare builds.
Reports medians (and minima: the better estimate on a loaded machine) of:
  reset        remove the previous cars, add 8 new ones, insertion step (no new process)
  bare step    simulationStep() alone, 8 cars driving
  sim step     one step as the environment drives SUMO: snapshot (7 getters per car) + setSpeed + step
               + collision / lane-end checks
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from marl_hss_sumo.scenario import Spawn, load_scenario
from marl_hss_sumo.sumo.simulation import Simulation

EIGHT_CARS = [Spawn(False, x, 25.0) for x in (10.0, 60.0, 110.0, 160.0)] + [
    Spawn(True, x, 25.0) for x in (5.0, 55.0, 105.0, 155.0)
]


def run(episodes: int = 31, steps: int = 300) -> None:
    scenario = load_scenario("moderate")
    sim = Simulation(scenario)
    cars = [(f"cav_{i}", s) for i, s in enumerate(EIGHT_CARS)]
    resets, bare, full = [], [], []
    for episode in range(episodes):
        t0 = time.perf_counter()
        sim.reset(cars, seed=episode)
        resets.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        for _ in range(steps):
            snap = sim.snapshot()
            sim.set_speeds(snap.names, np.full(len(snap), 25.0))
            sim.step(snap)
        full.append((time.perf_counter() - t0) / steps)
        sim.reset(cars, seed=episode)
        t0 = time.perf_counter()
        for _ in range(steps):
            sim.api.simulationStep()
        bare.append((time.perf_counter() - t0) / steps)
    version = sim.install.version_string
    sim.close()

    def row(label: str, values: list[float]) -> str:
        return (
            f"{label:<11} median {statistics.median(values) * 1e6:8.1f} µs   min {min(values) * 1e6:8.1f} µs"
        )

    print(f"SUMO {version} ({sim.install.source}), backend {sim.backend_name}, 8 CAVs, {episodes} episodes")
    print(row("reset", resets))
    print(row("bare step", bare))
    print(row("sim step", full))
    print(f"sim steps/s (median): {1 / statistics.median(full):,.0f}")
