"""Configuration of the Hybrid Safety Shield: one frozen, validated model.

It is also the scenario's ``shield:`` section (``marl_hss_sumo.scenario.Scenario.shield``), so every field, default
and range is defined here once and every field can be set from a scenario file or ``--set shield.<field>=...``.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from .barriers import registry

Barrier = Literal[registry.NAMES]  # type: ignore[valid-type]  # the registered barriers' names
Solver = Literal["closed_form", "cvxpy"]
CvxpyMode = Literal["compiled", "problem"]


class ShieldParams(BaseModel):
    """Every constant of the shield (defaults: the paper's values, docs/architecture.md §3).

    The step length ``dt`` is deliberately *not* a field: it is what the simulator reports, passed to every
    :meth:`HybridSafetyShield.certify` call. Invalid values raise ``pydantic.ValidationError`` (a ``ValueError``)
    naming the field and the allowed range.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    tau: float = Field(0.5, gt=0.0, le=10.0, description="time headway of the barrier x_safe = tau·v [s]")
    eta: float = Field(
        0.0325, gt=0.0, le=1.0,
        description="CBF decay rate of the paper barrier in h(t+1) + (eta - 1)·h(t) >= 0 (1 only asks h(t+1) >= 0)",
    )  # fmt: skip
    braking_eta: float = Field(
        1.0, gt=0.0, le=1.0,
        description="CBF decay rate of the braking barrier. Its worst-case leader enters every step, so a small "
        "rate is a large standing margin (TH ≈ tau + dt/eta: 2.6 s at 0.0325); 1.0 keeps it invariant at the paper "
        "barrier's steady-following gap (docs/shield.md §4)",
    )  # fmt: skip
    a_min: float = Field(
        -12.5, ge=-50.0, lt=0.0, description="ego braking limit, everyone's worst case [m/s²]"
    )
    a_max: float = Field(
        6.0, gt=0.0, le=50.0, description="ego acceleration limit, the target-rear car's worst case [m/s²]"
    )
    barrier: Barrier = Field(
        "paper",
        description="paper: Eq. 17-19; braking: adds the stopping distance (shield/barriers/registry.py)",
    )
    solver: Solver = Field(
        "closed_form", description="closed_form: the exact clip; cvxpy: the QP by Clarabel"
    )
    slack_weight: float = Field(
        100.0, ge=10.0, le=1e12,
        description="K_eps of the linear slack penalty (solver=cvxpy); exact above ≈ 3.5 at 15 Hz, larger only "
        "costs accuracy (docs/shield.md)",
    )  # fmt: skip
    buffer_margin: float = Field(0.1, ge=0.0, le=10.0, description="the paper's 0.1 in (a_max + 0.1)·dt·tau")
    tolerance: float = Field(
        1e-6, gt=0.0, le=1e-2,
        description="[m/s] or [m]: a command moved by more is an intervention, a barrier missed by more infeasible",
    )  # fmt: skip
    cvxpy_mode: CvxpyMode = Field(
        "compiled",
        description="solver=cvxpy: compiled = cvxpy's compiled data into Clarabel directly; problem = Problem.solve",
    )

    @property
    def decay(self) -> float:
        """The decay rate of the selected barrier: ``eta`` (paper) or ``braking_eta`` (braking)."""
        return registry.barrier(self.barrier).decay(self)

    @property
    def brake(self) -> float:
        """|a_min| [m/s²]."""
        return -self.a_min

    def x_buff(self, dt: float) -> float:
        """The paper's buffer (Eq. 19): (a_max + 0.1)·dt·tau [m]."""
        return (self.a_max + self.buffer_margin) * dt * self.tau
