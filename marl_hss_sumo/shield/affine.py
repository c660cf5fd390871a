"""Affine control-barrier-function algebra of the paper (Eq. 9-12), in its general form.

The shield itself uses the specialised, vectorised formulas in :mod:`.barriers` (one speed per vehicle); this
module is the textbook statement they are derived from, and the tests check that both agree.

For a system s_{t+1} = f(s_t) + g(s_t)·u_t and an affine barrier h(s) = pᵀs + q, the discrete invariance
condition h(s_{t+1}) + (eta - 1)·h(s_t) >= 0 is one linear inequality on u (Eq. 11):

    -pᵀ g(s) u  <=  pᵀ f(s) + (eta - 1)·pᵀ s + eta·q

and k barriers stack into A·u <= b (Eq. 12).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class AffineBarrier:
    """h(s) = pᵀs + q."""

    p: np.ndarray
    q: float

    def value(self, s: np.ndarray) -> float:
        return float(self.p @ s + self.q)


def invariance_row(
    barrier: AffineBarrier, s: np.ndarray, f_s: np.ndarray, g_s: np.ndarray, eta: float
) -> tuple[np.ndarray, float]:
    """(A_i, b_i) with A_i·u <= b_i equivalent to h(f(s) + g(s)·u) + (eta - 1)·h(s) >= 0 (Eq. 11)."""
    p = barrier.p
    a_row = -(p @ g_s)
    b_value = float(p @ f_s + (eta - 1.0) * (p @ s) + eta * barrier.q)
    return a_row, b_value


def stack(rows: Sequence[tuple[np.ndarray, float]]) -> tuple[np.ndarray, np.ndarray]:
    """Stack k invariance rows into A (k × m) and b (k,) (Eq. 12)."""
    a_matrix = np.vstack([row for row, _ in rows])
    b_vector = np.array([value for _, value in rows], dtype=float)
    return a_matrix, b_vector


def longitudinal_system(
    gap: float, v_ego: float, cos_heading: float, tau: float, x_buff: float, dt: float
) -> tuple[AffineBarrier, np.ndarray, np.ndarray, np.ndarray]:
    """The paper's longitudinal pair (Eq. 14, 17-19) with Δt made explicit (docs/shield.md).

    State s = [x_e, x_o] (front of the ego, rear of the observed vehicle; only the difference matters, so the ego
    sits at 0), input u = [v_e, v_o], f(s) = s, g(s) = diag(cos(psi + beta)·dt, dt),
    h(s) = x_o - x_e - tau·v_e - x_buff, whose offset q = -tau·v_e - x_buff is evaluated now and held over the
    step (the reason x_buff exists).

    Returns (barrier, s, f(s), g(s)).
    """
    s = np.array([0.0, gap])
    barrier = AffineBarrier(p=np.array([-1.0, 1.0]), q=-tau * v_ego - x_buff)
    g_s = np.diag([cos_heading * dt, dt])
    return barrier, s, s.copy(), g_s
