"""Evaluation: a policy played on fixed env seeds by the rollout workers, the summary of those episodes, and
``evaluate_checkpoint``, a checkpoint's actor on the held-out seeds (:func:`.schedule.heldout_seeds`)."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from .checkpoints import load_actor
from .learner import RolloutPolicy
from .schedule import heldout_seeds
from .workers import EnvFactory, EpisodeTask, RolloutWorkers

Options = Callable[[int, int], dict[str, Any] | None]  # (episode i, env seed) -> env.reset options, or None


def evaluate(
    pool: RolloutWorkers,
    policy: RolloutPolicy,
    seeds: Sequence[int],
    *,
    deterministic: bool,
    sampling_seed: int,
    options: Options | None = None,
) -> pd.DataFrame:
    """One episode per env seed; episode i samples from ``SeedSequence([sampling_seed, 1, i])`` unless greedy.
    Columns: eval_episode, env_seed, then the episode's metrics."""
    tasks = [
        EpisodeTask(
            env_seed=int(s),
            rng_seed=(sampling_seed, 1, i),
            deterministic=deterministic,
            options=options(i, int(s)) if options else None,
            keep_trajectory=False,
        )
        for i, s in enumerate(seeds)
    ]
    results = pool.run(policy, tasks)
    return pd.DataFrame(
        [
            {"eval_episode": i, "env_seed": int(s), **m}
            for i, (s, (_, m)) in enumerate(zip(seeds, results, strict=True))
        ]
    )


def summarize(df: pd.DataFrame) -> dict[str, float]:
    """Summary of evaluation episodes: ``<metric>_mean`` for every metric column, and

    ``episodes``; ``reward_se`` (standard error, ddof = 1); ``crash_count`` (episodes with ``crashed`` > 0, 0 when
    the env reports no ``crashed``); ``min_time_headway_min`` (the minimum over episodes, when reported).
    """
    out: dict[str, float] = {"episodes": float(len(df))}
    metric_cols = [
        c
        for c in df.columns
        if c not in ("eval_episode", "env_seed") and pd.api.types.is_numeric_dtype(df[c])
    ]
    for c in metric_cols:
        out[f"{c}_mean"] = float(df[c].mean()) if len(df) else float("nan")
    out["reward_se"] = float(df["reward"].std(ddof=1) / math.sqrt(len(df))) if len(df) > 1 else float("nan")
    out["crash_count"] = float((df["crashed"] > 0).sum()) if "crashed" in df else 0.0
    if "min_time_headway" in df:
        out["min_time_headway_min"] = float(df["min_time_headway"].min())
    return out


def is_better(candidate: Mapping[str, float], best: Mapping[str, float] | None) -> bool:
    """Higher mean evaluation reward wins; on an exact tie, fewer crashed episodes."""
    if best is None:
        return True
    if candidate["reward_mean"] != best["reward_mean"]:
        return candidate["reward_mean"] > best["reward_mean"]
    return candidate["crash_count"] < best["crash_count"]


def evaluate_checkpoint(
    checkpoint_path: str | Path,
    env_factory: EnvFactory,
    seeds: Sequence[int] | None = None,
    workers: int = 1,
    *,
    copies: int = 1,
    deterministic: bool | None = None,
    options: Options | None = None,
    sampling_seed: int | None = None,
    run_config: Mapping[str, Any] | None = None,
    observation: Mapping[str, Any] | None = None,
) -> tuple[pd.DataFrame, dict[str, float]]:
    """Evaluate a checkpoint's actor: one episode per env seed; returns (per-episode DataFrame, ``summarize`` dict).

    ``seeds`` default ``heldout_seeds(100)``. ``deterministic`` default: the run's ``eval_deterministic``.
    ``options(i, seed)`` gives the ``env.reset`` options of episode ``i`` (e.g. ``{"fcd_file": ...}`` for the first
    K) or None. ``sampling_seed`` (default the run's seed) seeds stochastic evaluation: ``SeedSequence([s, 1, i])``.
    DataFrame columns: eval_episode, env_seed, reward, length, n_agents, then the env's ``episode_metrics()`` keys.
    ``run_config``: RUN/config.json's ``run`` part of the run the checkpoint belongs to; a checkpoint trained on
    another scenario, shield or barrier is refused. Only the actor plays: ``env_factory`` may build another
    scenario (more or fewer CAVs, another density or spawn grid) when its observation size and action count are
    the actor's, and ``observation`` (that scenario's ``observation`` section) has the training's feature scales.
    """
    actor = load_actor(checkpoint_path, run_config)
    seeds = list(heldout_seeds(100) if seeds is None else seeds)
    with RolloutWorkers(env_factory, workers, copies=copies) as pool:
        actor.check(pool.spec.obs_dim, pool.spec.n_actions, dict(observation) if observation else None)
        df = evaluate(
            pool,
            actor.policy,
            seeds,
            deterministic=actor.deterministic if deterministic is None else deterministic,
            sampling_seed=actor.seed if sampling_seed is None else sampling_seed,
            options=options,
        )
    summary = summarize(df)
    summary["checkpoint_episode"] = float(actor.episodes_done)
    return df, summary
