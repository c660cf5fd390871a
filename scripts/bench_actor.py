"""The rollout's actor forward: numpy's BLAS against a row-by-row compiled kernel, for a batched env (issue 12).

    python scripts/bench_actor.py [--rows 1 8 64] [--repeats 2000]

A batched env (K episodes in one SUMO, one policy forward for K × 8 agents) needs each row's log-probabilities to
be the same whatever the batch holds, or an episode would depend on K and on its neighbours. ``NumpyActor`` (the
rollout's actor today, numpy float32 matmuls) is checked for that, and so is ``rowwise_log_probs`` below: the
same MLP with one fixed order of the sums for every row (float32, each output's sum over the inputs in order),
which numba vectorises across the outputs. Both run on the real sizes (the moderate scenario's 30 inputs, the
default 2 × 128 actor) with random weights and inputs; times are the best of 5 rounds of ``--repeats`` calls.

The kernel is not the rollout's: adopting it changes every trajectory in the last bits (a version bump).
"""

from __future__ import annotations

import argparse
import time

import numba
import numpy as np

from marl_hss_sumo.marl.rollout import NumpyActor

OBS_DIM, HIDDEN, ACTIONS = 30, (128, 128), 5  # the moderate scenario's observation, the default actor


@numba.njit(cache=True, fastmath=True)
def _dense(x, w, b, relu):
    """x @ w + b (w: [in, out]) row by row, each output's sum over the inputs in index order. ``fastmath`` lets
    LLVM vectorise across the outputs and fuse multiply-adds; it cannot reorder a sum across rows, and every row
    runs the same machine code, so a row's result never depends on the others."""
    n_out = w.shape[1]
    out = np.empty((x.shape[0], n_out), np.float32)
    acc = np.empty(
        n_out, np.float32
    )  # one row's sums, apart from ``out``: no aliasing to stop the vectoriser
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


@numba.njit(cache=True)
def _log_softmax(h):
    out = np.empty_like(h)
    for r in range(h.shape[0]):
        top = h[r, 0]
        for j in range(1, h.shape[1]):
            top = max(top, h[r, j])
        total = np.float32(0.0)
        for j in range(h.shape[1]):
            total += np.exp(h[r, j] - top)
        for j in range(h.shape[1]):
            out[r, j] = h[r, j] - top - np.log(total)
    return out


def rowwise_log_probs(actor: NumpyActor, obs: np.ndarray) -> np.ndarray:
    h = obs
    for k, (w, b) in enumerate(actor.layers):
        h = _dense(h, w, b, k < len(actor.layers) - 1)
    return _log_softmax(h)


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


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--rows", type=int, nargs="+", default=[1, 8, 64], help="batch sizes (8 = one episode)"
    )
    parser.add_argument("--repeats", type=int, default=2000)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    dims = [OBS_DIM, *HIDDEN, ACTIONS]
    params = []
    for d_in, d_out in zip(dims[:-1], dims[1:], strict=True):
        params += [rng.standard_normal((d_out, d_in)).astype(np.float32) / np.sqrt(d_in),
                   rng.standard_normal(d_out).astype(np.float32) * 0.1]  # fmt: skip
    actor = NumpyActor(params)
    variants = {
        "NumpyActor (numpy BLAS)": lambda a, x: a.log_probs(x),
        "row-wise kernel (numba)": rowwise_log_probs,
    }
    print(
        f"actor {OBS_DIM}-{'-'.join(map(str, HIDDEN))}-{ACTIONS}, float32; µs per forward (best of 5 × {args.repeats})"
    )
    print("| forward | " + " | ".join(f"{n} rows" for n in args.rows) + " | rows independent of the batch |")
    print("|---|" + "---|" * (len(args.rows) + 1))
    outputs = {}
    obs = rng.standard_normal((max(args.rows), OBS_DIM)).astype(np.float32)
    for name, forward in variants.items():
        forward(actor, obs)  # compile / warm up
        cells = [
            f"{best_time(lambda f=forward, x=obs[:n]: f(actor, x), args.repeats) * 1e6:.1f}"
            for n in args.rows
        ]
        change = batch_dependence(forward, actor, obs)
        outputs[name] = forward(actor, obs)
        independent = "yes" if change == 0 else f"no: a row changes by up to {change:.1e}"
        print(f"| {name} | " + " | ".join(cells) + f" | {independent} |")
    a, b = outputs.values()
    print(f"largest difference between the two: {float(np.abs(a - b).max()):.1e} (log-probability)")


if __name__ == "__main__":
    main()
