"""Configuration of the Hybrid Safety Shield: one frozen, validated dataclass."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

Barrier = Literal["paper", "braking"]
Solver = Literal["closed_form", "cvxpy"]
CvxpyMode = Literal["compiled", "problem"]

BARRIERS: tuple[str, ...] = ("paper", "braking")
SOLVERS: tuple[str, ...] = ("closed_form", "cvxpy")
CVXPY_MODES: tuple[str, ...] = ("compiled", "problem")


@dataclass(frozen=True, slots=True)
class ShieldParams:
    """Every constant of the shield (defaults: the paper's values, docs/architecture.md §3).

    The step length ``dt`` is deliberately *not* a field: it is what the simulator reports, passed to every
    :meth:`HybridSafetyShield.certify` call.
    """

    tau: float = 0.5
    """Time headway of the barrier x_safe = tau·v [s]."""
    eta: float = 0.0325
    """CBF decay rate of the ``paper`` barrier in h(t+1) + (eta - 1)·h(t) >= 0 (the paper's 0.0325); 1 only asks
    h(t+1) >= 0, small values are strict."""
    braking_eta: float = 1.0
    """CBF decay rate of the ``braking`` barrier. Its worst-case leader enters every step, so a small rate turns
    into a large standing margin (TH ≈ tau + dt/eta: 2.6 s at 0.0325); 1.0 keeps it invariant at the paper
    barrier's steady-following gap (docs/shield.md §4, chosen by the sweep in docs/results.md)."""
    a_min: float = -12.5
    """Braking limit of the ego, and every other vehicle's worst-case braking [m/s²]."""
    a_max: float = 6.0
    """Acceleration limit of the ego, and the target-rear vehicle's worst-case acceleration [m/s²]."""
    barrier: Barrier = "paper"
    """``paper``: Eq. 17-19 exactly. ``braking``: adds the stopping-distance term (our extension)."""
    solver: Solver = "closed_form"
    """``closed_form``: the exact clip, vectorised numpy. ``cvxpy``: the same program solved by Clarabel."""
    slack_weight: float = 100.0
    """K_eps of the linear slack penalty (per m/s of barrier shortfall/dt), used by ``solver="cvxpy"``. Exact
    (no slack whenever the barrier is feasible) above 2·((a_max - a_min)·dt + 0.5)/cos(psi + beta) ≈ 3.5 at
    15 Hz; larger values only cost accuracy (Clarabel's tolerances scale with it: 1e6 gives 1e-4 m/s errors,
    the reference's 1e18 fails). See docs/shield.md."""
    buffer_margin: float = 0.1
    """The paper's 0.1 m/s² in x_buff = (a_max + 0.1)·dt·tau."""
    tolerance: float = 1e-6
    """[m/s] or [m]: a command moved by more than this is an intervention; a barrier missed by more is
    infeasible."""
    cvxpy_mode: CvxpyMode = "compiled"
    """With ``solver="cvxpy"``: ``compiled`` re-applies parameters to cvxpy's compiled problem data and calls
    Clarabel directly (fast); ``problem`` calls ``Problem.solve`` on the DPP problem each step."""

    def __post_init__(self) -> None:
        _check_range("tau", self.tau, 0.0, 10.0, low_open=True)
        _check_range("eta", self.eta, 0.0, 1.0, low_open=True)
        _check_range("braking_eta", self.braking_eta, 0.0, 1.0, low_open=True)
        _check_range("a_min", self.a_min, -50.0, 0.0, high_open=True)
        _check_range("a_max", self.a_max, 0.0, 50.0, low_open=True)
        _check_range("slack_weight", self.slack_weight, 10.0, 1e12)
        _check_range("buffer_margin", self.buffer_margin, 0.0, 10.0)
        _check_range("tolerance", self.tolerance, 0.0, 1e-2, low_open=True)
        _check_choice("barrier", self.barrier, BARRIERS)
        _check_choice("solver", self.solver, SOLVERS)
        _check_choice("cvxpy_mode", self.cvxpy_mode, CVXPY_MODES)

    @property
    def decay(self) -> float:
        """The decay rate of the selected barrier: ``eta`` (paper) or ``braking_eta`` (braking)."""
        return self.eta if self.barrier == "paper" else self.braking_eta

    @property
    def brake(self) -> float:
        """|a_min| [m/s²]."""
        return -self.a_min

    def x_buff(self, dt: float) -> float:
        """The paper's buffer (Eq. 19): (a_max + 0.1)·dt·tau [m]."""
        return (self.a_max + self.buffer_margin) * dt * self.tau


def _check_range(
    name: str, value: float, low: float, high: float, *, low_open: bool = False, high_open: bool = False
) -> None:
    ok_type = isinstance(value, int | float) and not isinstance(value, bool)
    ok = ok_type and math.isfinite(value)
    if ok:
        ok = (value > low if low_open else value >= low) and (value < high if high_open else value <= high)
    if not ok:
        interval = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        raise ValueError(f"ShieldParams.{name} must be a number in {interval}, got {value!r}")


def _check_choice(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"ShieldParams.{name} must be one of {', '.join(map(repr, allowed))}, got {value!r}")
