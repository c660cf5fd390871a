"""The rollout's actor forward: the compiled row-by-row ``NumpyActor`` against numpy's BLAS.

    python scripts/bench.py actor [--rows 1 8 80] [--repeats 2000]

Episodes played side by side share one policy forward, so each row's log-probabilities must be the same whatever
the batch holds, or an episode would depend on K and on its neighbours. Checked for ``NumpyActor.log_probs``
(``mappo_actor._dense``: each output's sum over the inputs in index order, every row the same code) and for a numpy
float32 matmul forward (BLAS, the rollout's actor up to version 0.2.0). Both run on the real sizes (the moderate
scenario's 30 inputs, the default 2 × 128 actor) with random weights and inputs; times are the best of 5 rounds of
``--repeats`` calls.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from marl_hss_sumo.marl.mappo_actor import NumpyActor

OBS_DIM, HIDDEN, ACTIONS = 30, (128, 128), 5  # the moderate scenario's observation, the default actor


def blas_log_probs(actor: NumpyActor, obs: np.ndarray) -> np.ndarray:
    """The same MLP with numpy's float32 matmul (BLAS), as the rollout computed it up to version 0.2.0."""
    h = obs
    for k, (w, b) in enumerate(actor.layers):
        h = h @ w + b
        if k < len(actor.layers) - 1:
            np.maximum(h, 0.0, out=h)
    h -= h.max(axis=1, keepdims=True)
    return h - np.log(np.exp(h).sum(axis=1, keepdims=True))


def best_time(call, repeats: int) -> float:
    best = float("inf")
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(repeats):
            call()
        best = min(best, (time.perf_counter() - start) / repeats)
    return best


def batch_dependence(forward, actor: NumpyActor, obs: np.ndarray) -> float:
    """The largest change of a row's output between the row alone and the row in the whole batch (0: none)."""
    alone = np.concatenate([forward(actor, obs[i : i + 1]) for i in range(len(obs))])
    return float(np.abs(alone - forward(actor, obs)).max())


def run(rows: Sequence[int] = (1, 8, 80), repeats: int = 2000) -> None:
    """``rows``: batch sizes (8 = one episode, 80 = 10 side by side)."""
    rng = np.random.default_rng(0)
    dims = [OBS_DIM, *HIDDEN, ACTIONS]
    params = []
    for d_in, d_out in zip(dims[:-1], dims[1:], strict=True):
        params += [rng.standard_normal((d_out, d_in)).astype(np.float32) / np.sqrt(d_in),
                   rng.standard_normal(d_out).astype(np.float32) * 0.1]  # fmt: skip
    actor = NumpyActor(params)
    variants = {
        "numpy BLAS (up to 0.2.0)": blas_log_probs,
        "NumpyActor, row by row (compiled)": lambda a, x: a.log_probs(x),
    }
    print(
        f"actor {OBS_DIM}-{'-'.join(map(str, HIDDEN))}-{ACTIONS}, float32; µs per forward (best of 5 × {repeats})"
    )
    print("| forward | " + " | ".join(f"{n} rows" for n in rows) + " | rows independent of the batch |")
    print("|---|" + "---|" * (len(rows) + 1))
    outputs = {}
    obs = rng.standard_normal((max(rows), OBS_DIM)).astype(np.float32)
    for name, forward in variants.items():
        forward(actor, obs)  # compile / warm up
        cells = [f"{best_time(lambda f=forward, x=obs[:n]: f(actor, x), repeats) * 1e6:.1f}" for n in rows]
        change = batch_dependence(forward, actor, obs)
        outputs[name] = forward(actor, obs)
        independent = "yes" if change == 0 else f"no: a row changes by up to {change:.1e}"
        print(f"| {name} | " + " | ".join(cells) + f" | {independent} |")
    a, b = outputs.values()
    print(f"largest difference between the two: {float(np.abs(a - b).max()):.1e} (log-probability)")
