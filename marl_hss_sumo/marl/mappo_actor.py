"""MAPPO's rollout actor: the shared categorical MLP (Linear-ReLU-...-Linear, logits) without torch.

For the few rows of a policy step the compiled copy is several times faster than torch (no dispatcher, no autograd
bookkeeping), it computes each row alone (so a batch of episodes gets the numbers each episode would get alone),
and worker processes skip importing torch altogether. The learner recomputes log-probabilities with torch; both
agree to ~1e-6.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from marl_hss_sumo.jit import jit


@jit
def _dense(x, w, b, relu):
    """x @ w + b (w: [in, out]), then ReLU if ``relu``; row by row, each output's sum over the inputs in index order
    and kept apart from ``out`` (so LLVM vectorises it across the outputs). Every row runs the same code on its own
    numbers: a row's result never depends on the other rows, as a BLAS product's may."""
    n_out = w.shape[1]
    out = np.empty((x.shape[0], n_out), np.float32)
    acc = np.empty(n_out, np.float32)
    for r in range(x.shape[0]):
        for j in range(n_out):
            acc[j] = b[j]
        for k in range(w.shape[0]):
            xk, wk = x[r, k], w[k]
            for j in range(n_out):
                acc[j] += xk * wk[j]
        for j in range(n_out):
            out[r, j] = max(acc[j], np.float32(0.0)) if relu else acc[j]
    return out


@jit
def _log_softmax(h):
    """Each row's log-probabilities, in float32, in place."""
    for r in range(h.shape[0]):
        top = h[r, 0]
        for j in range(1, h.shape[1]):
            top = max(top, h[r, j])
        total = np.float32(0.0)
        for j in range(h.shape[1]):
            h[r, j] -= top
            total += np.exp(h[r, j])
        log_total = np.log(total)
        for j in range(h.shape[1]):
            h[r, j] -= log_total
    return h


@jit
def _choose(logp, uniforms, deterministic):
    """Each row's action and its log-probability: the first most likely (``deterministic``), or by inverse-CDF
    sampling with the row's uniform in [0, 1)."""
    n, m = logp.shape
    actions, chosen = np.empty(n, np.int64), np.empty(n, np.float32)
    cdf = np.empty(m, np.float32)
    for r in range(n):
        a = 0
        if deterministic:
            for j in range(1, m):
                if logp[r, j] > logp[r, a]:
                    a = j
        else:
            total = np.float32(0.0)
            for j in range(m):
                total += np.exp(logp[r, j])
                cdf[j] = total
            u = uniforms[r] * np.float64(total)
            for j in range(m):
                a += np.float64(cdf[j]) < u
            a = min(a, m - 1)
        actions[r], chosen[r] = a, logp[r, a]
    return actions, chosen


class NumpyActor:
    """The actor MLP (Linear-ReLU-...-Linear, logits) without torch, compiled row by row (:func:`_dense`), so that
    one call can serve the rows of several episodes; built from ``MAPPO.actor_params()``."""

    def __init__(self, params: Sequence[np.ndarray]):
        # params = [W0, b0, W1, b1, ...] as in torch (W: [out, in]); keep W transposed for x @ W.
        self.layers = [
            (np.ascontiguousarray(params[k].T, dtype=np.float32), np.asarray(params[k + 1], np.float32))
            for k in range(0, len(params), 2)
        ]
        self._no_uniforms = np.zeros(0)

    @property
    def params(self) -> list[np.ndarray]:
        """The weights as given: [W0, b0, W1, b1, ...] in torch's layout (W: [out, in])."""
        return [a for w, b in self.layers for a in (np.ascontiguousarray(w.T), b)]

    def log_probs(self, obs: np.ndarray) -> np.ndarray:
        h = np.ascontiguousarray(obs, dtype=np.float32)
        for k, (w, b) in enumerate(self.layers):
            h = _dense(h, w, b, k < len(self.layers) - 1)
        return _log_softmax(h)

    def act(
        self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool
    ) -> tuple[np.ndarray, np.ndarray]:
        """Actions and their log-probabilities for a batch of observations ``[n, obs_dim]``."""
        return self.act_rows(obs, [obs.shape[0]], [rng], deterministic)

    def act_rows(
        self, obs: np.ndarray, counts: Sequence[int], rngs: Sequence[np.random.Generator], deterministic: bool
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`act` for several episodes in one call: episode e's ``counts[e]`` rows follow each other in
        ``obs`` and sample with ``rngs[e]`` (one uniform per agent, so the stream is fixed by each rng alone)."""
        if deterministic:
            uniforms = self._no_uniforms
        else:
            uniforms = np.concatenate([rng.random(n) for rng, n in zip(rngs, counts, strict=True)])
        return _choose(self.log_probs(obs), uniforms, deterministic)
