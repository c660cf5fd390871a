"""Microseconds per shield step (all N vehicles of one simulation step), closed form vs cvxpy + Clarabel.

    python scripts/bench.py shield [--repeats 300] [--sizes 1 8 32]

Methods, each for both barriers:
- closed form: the exact clip, vectorised numpy (the training default); 20 % of the vehicles change lanes,
  "no LC": the same steps without lane changes (no lateral rule to evaluate);
- cvxpy compiled: the DPP problem built once per N, parameters applied through cvxpy's compiled parameter
  program straight into an in-place Clarabel update (``cvxpy_mode="compiled"``);
- cvxpy DPP solve: the same problem, ``Problem.solve`` each step (``cvxpy_mode="problem"``);
- cvxpy rebuild: a fresh problem built and solved each step (what a naive user would write).
Reference: the paper's code solves one cvxopt QP per vehicle, ≈ 0.3-0.45 ms per vehicle per step (measured
before this project), i.e. ≈ 3 ms for 8 vehicles.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np

from marl_hss_sumo.shield import HybridSafetyShield, NeighbourState, ShieldParams
from marl_hss_sumo.shield.barriers import leader_constraint
from marl_hss_sumo.shield.cvxpy_qp import LongitudinalProgram

DT = 0.067
REFERENCE_MS_PER_VEHICLE = (0.30, 0.45)


def scenario_states(n: int, count: int, seed: int) -> list[tuple[NeighbourState, np.ndarray]]:
    """Step snapshots that look like the on-ramp: followers near their barrier, free vehicles, lane changes."""
    rng = np.random.default_rng(seed)
    states = []
    for _ in range(count):
        v = rng.uniform(20, 30, n)
        lead_v = np.clip(v + rng.normal(0, 2, n), 0, None)
        lead_gap = np.where(rng.random(n) < 0.25, np.inf, 0.5 * v + rng.exponential(8.0, n))
        lane_change = rng.random(n) < 0.2
        state = NeighbourState(
            v=v,
            lead_gap=lead_gap,
            lead_v=lead_v,
            tl_gap=rng.uniform(5, 80, n),
            tl_v=np.clip(v + rng.normal(0, 2, n), 0, None),
            tr_gap=rng.uniform(5, 80, n),
            tr_v=np.clip(v + rng.normal(0, 2, n), 0, None),
            lane_change=lane_change,
            cos_heading=np.where(lane_change, np.cos(rng.uniform(0, 0.1, n)), 1.0),
        )
        states.append((state, v + rng.uniform(-3, 6, n) * DT))
    return states


def median_us(
    calls: dict[str, tuple[Callable[[NeighbourState, np.ndarray], object], list, int]], rounds: int = 10
) -> dict[str, float]:
    """Median µs per call of each method; methods take turns in ``rounds`` so background load hits all alike."""
    samples: dict[str, list[float]] = {name: [] for name in calls}
    for call, states, _ in calls.values():
        for state, v_ll in states[:5]:  # warm-up: compile, caches
            call(state, v_ll)
    for _ in range(rounds):
        for name, (call, states, repeats) in calls.items():
            for i in range(max(1, repeats // rounds)):
                state, v_ll = states[i % len(states)]
                start = time.perf_counter()
                call(state, v_ll)
                samples[name].append(time.perf_counter() - start)
    return {name: statistics.median(values) * 1e6 for name, values in samples.items()}


def rebuild_call(params: ShieldParams) -> Callable[[NeighbourState, np.ndarray], object]:
    """The naive user's step: build the cvxpy problem from scratch and solve it."""

    def call(state: NeighbourState, v_ll: np.ndarray, dt: float) -> object:
        v_min = np.maximum(state.v + params.a_min * dt, 0.0)
        v_max = state.v + params.a_max * dt
        constraint = leader_constraint(params, dt, state.lead_gap, state.v, state.lead_v, state.cos_heading)
        program = LongitudinalProgram(state.v.shape[0], params.slack_weight, constraint.barrier)
        return program.solve_problem(constraint, np.clip(v_ll, v_min, v_max), v_min, v_max, dt)

    return call


def run(repeats: int = 300, sizes: Sequence[int] = (1, 8, 32)) -> None:
    """``repeats``: timed steps per cell (median reported); ``sizes``: vehicles per step."""

    header = (
        f"{'barrier':8} {'N':>3} {'method':19} {'µs/step':>10} {'× closed':>9} {'speed-up vs ref':>16}  "
        "(reference: cvxopt, one QP per vehicle)"
    )
    print(header)
    print("-" * len(header))
    for barrier in ("paper", "braking"):
        for n in sizes:
            states = scenario_states(n, 64, seed=n)
            straight = [(replace(state, lane_change=None), v_ll) for state, v_ll in states]
            base = ShieldParams(barrier=barrier)
            methods: dict[str, Callable] = {
                "closed form": HybridSafetyShield(base).certify,
                "closed form, no LC": HybridSafetyShield(base).certify,
                "cvxpy compiled": HybridSafetyShield(
                    ShieldParams(barrier=barrier, solver="cvxpy", cvxpy_mode="compiled")
                ).certify,
                "cvxpy DPP solve": HybridSafetyShield(
                    ShieldParams(barrier=barrier, solver="cvxpy", cvxpy_mode="problem")
                ).certify,
                "cvxpy rebuild": rebuild_call(base),
            }
            calls = {
                name: (
                    lambda state, v_ll, c=certify: c(state, v_ll, DT),
                    straight if name.endswith("no LC") else states,
                    repeats if name != "cvxpy rebuild" else max(20, repeats // 10),
                )
                for name, certify in methods.items()
            }
            timings = median_us(calls)
            closed = timings["closed form"]
            reference_lo, reference_hi = (ms * n * 1e3 for ms in REFERENCE_MS_PER_VEHICLE)
            for name, us in timings.items():
                faster = f"{reference_lo / us:.1f}-{reference_hi / us:.1f}x"
                print(f"{barrier:8} {n:>3} {name:19} {us:>10.1f} {us / closed:>8.1f}x {faster:>16}")
        print()
