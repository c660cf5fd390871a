"""The training loop around a learner (:mod:`.learner`, MAPPO by default): seed schedule, parallel rollouts,
evaluation, logging, checkpoints, resume.

One iteration = play ``episodes_per_update`` training episodes with the current policy (on the workers), one
update of the learner, an evaluation when ``eval_every`` training episodes have passed, then
``checkpoints/last.pt``. Nothing here knows about SUMO: the env comes from a picklable
``env_factory() -> pettingzoo.ParallelEnv``.

Seed schedule (fixed, so that results do not depend on the number of workers):
- training episode k (0-based, over the whole run) resets the env with seed ``seed·1,000,000 + k`` and samples
  actions from ``SeedSequence([seed, 0, k])``;
- intermediate evaluation i uses env seed ``2,000,000,000 + i`` (the same 20 scenarios at every evaluation and in
  every run) and ``SeedSequence([seed, 1, i])`` when it samples;
- ``evaluate_checkpoint`` defaults to env seeds ``2,100,000,000 + i``: unique and never seen in training or in
  intermediate evaluations (training seeds stay below 2·10⁹ because seed < 2000 and episodes ≤ 10⁶);
- initial weights and the minibatch order come from ``seed`` (torch), the order's generator is checkpointed.
What the number of workers does change: nothing in the numbers; only the wall time (and which process ran which
episode, which no result depends on). What it may change across machines: the learner's floating point (torch
threads are fixed by ``TrainConfig.torch_threads``, not by the machine, to keep this out of the picture).

Run directory::

    RUN/config.json              {"learner": NAME, NAME: its config, "train": TrainConfig, "run": the caller's dict}
    RUN/manifest.json            git commit, Python, packages, seeds, workers, caller's extras, resume history
    RUN/metrics/episodes.csv     one row per training episode
    RUN/metrics/evaluations.csv  one row per evaluation
    RUN/tb/                      TensorBoard events (train/*, eval/*, loss/*, perf/*), step = training episodes
    RUN/checkpoints/last.pt      after every update (marl_hss_sumo.atomic: whole or not at all)
    RUN/checkpoints/best.pt      the best evaluation so far: highest mean reward, ties broken by fewer crashes

Interrupts: Ctrl-C (KeyboardInterrupt) stops the loop and returns ``TrainResult(status="interrupted")``. The
checkpoint on disk is the one written after the last completed update (a partial batch is dropped); ``resume``
continues from it exactly: same weights, optimiser moments, minibatch generator and episode counter, and the CSV
rows / TensorBoard events past that point are discarded, so nothing is duplicated.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import math
import os
import platform
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, fields, replace
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import pandas as pd
import torch

from marl_hss_sumo import atomic

from . import learner as registry
from .learner import Learner, RolloutPolicy
from .rollout import EnvSpec, TrainedActor
from .workers import EnvFactory, EpisodeTask, RolloutWorkers

TRAIN_SEED_STRIDE = 1_000_000
EVAL_SEED_BASE = 2_000_000_000
HELDOUT_SEED_BASE = 2_100_000_000
CHECKPOINT_FORMAT = 1

# ------------------------------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class TrainConfig:
    """The training schedule. Paper values by default (20,000 episodes, 20 evaluation episodes every 200)."""

    # training episodes in the run (paper: 20,000)
    episodes: int = 20_000
    # episodes per batch: one learner update per batch, all its episodes on the same weights (20 divides 200)
    episodes_per_update: int = 20
    # evaluate after every this many training episodes (paper: 200), and at the end
    eval_every: int = 200
    # episodes per evaluation, env seeds EVAL_SEED_BASE + i (paper: 20); 0 = no evaluation
    eval_episodes: int = 20
    # greedy (argmax) evaluation, the policy one would deploy; False samples like the paper's code
    eval_deterministic: bool = True
    # run seed: initial weights, policy sampling, minibatch order, training env seeds (0 ≤ seed < 2000)
    seed: int = 0
    # rollout worker processes, one env each; 1 = in this process. Results do not depend on it
    workers: int = 1
    # episodes each worker plays side by side in one SUMO (copies of the road; the env factory must take
    # copies=, as marl_hss_sumo.env.env_from_config does). Results do not depend on it
    copies: int = 1
    # threads of the learner's update (fixed, not from the machine, for reproducibility)
    torch_threads: int = 2
    # the run directory; everything this run writes goes here
    run_dir: str = "runs/run"

    def __post_init__(self) -> None:
        checks = {
            "episodes": 1 <= self.episodes <= TRAIN_SEED_STRIDE,
            "episodes_per_update": self.episodes_per_update >= 1,
            "eval_every": self.eval_every >= 1,
            "eval_episodes": 0 <= self.eval_episodes < HELDOUT_SEED_BASE - EVAL_SEED_BASE,
            "seed": 0 <= self.seed < EVAL_SEED_BASE // TRAIN_SEED_STRIDE,
            "workers": self.workers >= 1,
            "copies": self.copies >= 1,
            "torch_threads": self.torch_threads >= 1,
        }
        for key, ok in checks.items():
            if not ok:
                raise ValueError(f"TrainConfig.{key} is out of range: {getattr(self, key)!r}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainConfig:
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown TrainConfig key(s): {', '.join(sorted(unknown))}")
        return cls(**d)


def train_env_seed(seed: int, episode: int) -> int:
    """Env seed of training episode ``episode`` (0-based) of the run with seed ``seed``."""
    return seed * TRAIN_SEED_STRIDE + episode


def eval_seeds(n: int) -> list[int]:
    """Env seeds of the intermediate evaluations (identical for every evaluation and every run)."""
    return [EVAL_SEED_BASE + i for i in range(n)]


def heldout_seeds(n: int = 100) -> list[int]:
    """Default env seeds of ``evaluate_checkpoint``: unique, disjoint from training and intermediate evaluations."""
    return [HELDOUT_SEED_BASE + i for i in range(n)]


# ---------------------------------------------------------------------------------------------- results, progress


@dataclass(frozen=True)
class Progress:
    """What the progress callback receives once per batch and once at the end."""

    phase: (
        str  # "train" (a batch and its update), "eval" (… followed by an evaluation), "done", "interrupted"
    )
    episodes_done: int  # training episodes completed in the run (including before a resume)
    episodes_total: int  # TrainConfig.episodes
    elapsed_s: float  # wall time of this call of train()/resume() since the workers were ready
    episodes_per_s: float  # training episodes per second in this call (updates and evaluations included)
    eta_s: float | None  # remaining wall time at that rate
    last_eval: dict[str, float] | None  # summary of the latest evaluation (see ``summarize``), with "episode"
    last_batch: dict[str, float] | None  # mean reward / length of the latest batch and the update's losses


ProgressCallback = Callable[[Progress], None]


@dataclass(frozen=True)
class TrainResult:
    status: str  # "completed" | "interrupted"
    run_dir: Path
    episodes_done: int
    last_eval: dict[str, float] | None
    best_eval: dict[str, float] | None


# ------------------------------------------------------------------------------------------------------ evaluation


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


def _evaluate(
    pool: RolloutWorkers,
    policy: RolloutPolicy,
    seeds: Sequence[int],
    *,
    deterministic: bool,
    sampling_seed: int,
    options: Callable[[int, int], dict[str, Any] | None] | None = None,
) -> pd.DataFrame:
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


def _is_better(candidate: Mapping[str, float], best: Mapping[str, float] | None) -> bool:
    """Higher mean evaluation reward wins; on an exact tie, fewer crashed episodes."""
    if best is None:
        return True
    if candidate["reward_mean"] != best["reward_mean"]:
        return candidate["reward_mean"] > best["reward_mean"]
    return candidate["crash_count"] < best["crash_count"]


# --------------------------------------------------------------------------------------------------- file helpers

LOCK_NAME = ".lock"


class RunDirectoryLocked(FileExistsError):
    """Another train or resume holds this run directory."""


def _lock_run_dir(run_dir: Path):
    """An exclusive lock on RUN/.lock for this process's lifetime (released on close, or when the process dies)."""
    import fcntl

    run_dir.mkdir(parents=True, exist_ok=True)
    handle = open(run_dir / LOCK_NAME, "a+")  # noqa: SIM115 - held open on purpose: the lock lives with it
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        holder = handle.read().strip() or "another process"
        handle.close()
        raise RunDirectoryLocked(
            f"run directory {run_dir} is in use by {holder}: wait for it to finish, or stop it and resume"
        ) from None
    handle.seek(0)
    handle.truncate()
    handle.write(f"pid {os.getpid()} on {platform.node()}\n")
    handle.flush()
    return handle


def _atomic_torch_save(path: Path, obj: Any) -> None:
    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic.write_bytes(path, buf.getvalue())


class _CsvLog:
    """Append-only CSV whose header is fixed by the first rows; each append is one write + flush.

    One ``write`` call per batch of rows means an interrupt leaves whole rows only; a resume still drops any row
    past the checkpoint (``truncate``).
    """

    def __init__(self, path: Path):
        self.path = path
        self.columns: list[str] | None = None
        if path.exists() and path.stat().st_size > 0:
            with open(path, newline="") as f:
                self.columns = next(csv.reader(f), None)

    def append(self, rows: list[dict[str, Any]]) -> None:
        if not rows:
            return
        write_header = self.columns is None
        if self.columns is None:
            self.columns = list(rows[0].keys())
        added = [k for k in dict.fromkeys(k for row in rows for k in row) if k not in self.columns]
        if added and not write_header:  # newer code logs more: widen the header, keep every column
            with open(self.path, newline="") as f:
                old_rows = list(csv.DictReader(f))
            self.columns = self.columns + added
            self._rewrite(old_rows)
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=self.columns, extrasaction="ignore", restval="")
        if write_header:
            writer.writeheader()
        writer.writerows(rows)
        with open(self.path, "a", newline="") as f:
            f.write(buf.getvalue())
            f.flush()

    def truncate(self, keep: Callable[[int], bool]) -> None:
        """Keep the rows whose ``episode`` passes ``keep`` (and are complete); rewrite atomically."""
        if self.columns is None:
            return
        with open(self.path, newline="") as f:
            rows = list(csv.DictReader(f))
        good = [
            r
            for r in rows
            if None not in r.values()
            and None not in r
            and r.get("episode", "").isdigit()
            and keep(int(r["episode"]))
        ]
        self._rewrite(good)

    def _rewrite(self, rows: list[dict[str, Any]]) -> None:
        """The whole file, atomically, with the current header (missing values empty)."""
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=self.columns, extrasaction="ignore", restval="")
        writer.writeheader()
        writer.writerows(rows)
        atomic.write_bytes(self.path, buf.getvalue().encode())


class NonFiniteError(ValueError):
    """A reward, loss or weight is not finite: the run stops before the bad update reaches a checkpoint."""


def _check_finite_rewards(results: Sequence[tuple[Any, Mapping[str, float]]], first: int) -> None:
    for k, (_, metrics) in enumerate(results):
        reward = metrics.get("reward")
        if reward is not None and not math.isfinite(reward):
            raise NonFiniteError(
                f"training episode {first + k} has a non-finite reward ({reward}); check the scenario's reward "
                "weights. Nothing was updated: the last checkpoint is the last good state"
            )


def _finite(state: Any) -> bool:
    """Every floating-point tensor in a (nested) state dict is finite."""
    if isinstance(state, torch.Tensor):
        return not state.is_floating_point() or bool(torch.isfinite(state).all())
    if isinstance(state, Mapping):
        return all(_finite(v) for v in state.values())
    if isinstance(state, list | tuple):
        return all(_finite(v) for v in state)
    return True


def _check_finite_update(agent: Learner, stats: Mapping[str, float], episodes: int) -> None:
    bad = [k for k, v in stats.items() if not math.isfinite(v)]
    if bad or not _finite(agent.state_dict()):
        raise NonFiniteError(
            f"the update after episode {episodes} gave non-finite {', '.join(bad) or 'weights'}; it was not "
            "saved: the last checkpoint is the last good state (lower the learning rates, or check the rewards)"
        )


def _git(*args: str) -> str:
    root = Path(__file__).resolve().parents[2]
    return subprocess.run(
        ["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10, check=True
    ).stdout.strip()


def _git_info() -> dict[str, Any]:
    try:
        return {"commit": _git("rev-parse", "HEAD"), "dirty": bool(_git("status", "--porcelain"))}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


def _package_versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for name in ("marl-hss-sumo", "torch", "numpy", "pandas", "pettingzoo", "gymnasium", "tensorboard"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


# --------------------------------------------------------------------------------------------------------- trainer


class Trainer:
    """Owns one run directory. Use ``train()`` / ``resume()``; this class is what they build."""

    def __init__(
        self,
        env_factory: EnvFactory,
        learner_config: Any,
        train_config: TrainConfig,
        *,
        run_config: Mapping[str, Any] | None = None,
        manifest_extra: Mapping[str, Any] | None = None,
        progress: ProgressCallback | None = None,
        resuming: bool = False,
    ):
        self.env_factory = env_factory
        self.learner = registry.learner_of(learner_config)  # the registered name of the config's learner
        self.mcfg = learner_config
        self.cfg = train_config
        self.run_config = dict(run_config or {})
        self._provenance = provenance(self.run_config)
        self.manifest_extra = dict(manifest_extra or {})
        self.progress = progress
        self.resuming = resuming
        self.run_dir = Path(train_config.run_dir)
        self.ckpt_dir = self.run_dir / "checkpoints"
        self.episodes_done = 0
        self.updates_done = 0
        self.train_time_s = 0.0  # training wall time summed over sessions (for the CSV's time_s)
        self.best: dict[str, float] | None = None
        self.last_eval: dict[str, float] | None = None
        self.last_batch: dict[str, float] | None = None

    # --- run directory ---------------------------------------------------------------------------------------
    def _create_run_dir(self, spec: EnvSpec) -> None:
        if self.run_dir.exists() and any(p.name != LOCK_NAME for p in self.run_dir.iterdir()):
            raise FileExistsError(
                f"run directory {self.run_dir} exists and is not empty; use resume() or another --out"
            )
        for sub in ("metrics", "tb", "checkpoints"):
            (self.run_dir / sub).mkdir(parents=True, exist_ok=True)
        self._write_config()
        manifest = {
            "created": _now(),
            "git": _git_info(),
            "python": sys.version,
            "platform": platform.platform(),
            "packages": _package_versions(),
            "seeds": {
                "seed": self.cfg.seed,
                "torch_seed": self.cfg.seed,
                "train_env_seeds": f"{train_env_seed(self.cfg.seed, 0)} + k for training episode k",
                "train_policy_sampling": f"numpy SeedSequence([{self.cfg.seed}, 0, k])",
                "eval_env_seeds": eval_seeds(self.cfg.eval_episodes),
                "eval_policy_sampling": f"numpy SeedSequence([{self.cfg.seed}, 1, i]) (unused when greedy)",
            },
            "workers": self.cfg.workers,
            "copies": self.cfg.copies,
            "torch_threads": self.cfg.torch_threads,
            "env_spec": asdict(spec),
            "extra": self.manifest_extra,
            "resumes": [],
        }
        atomic.write_json(self.run_dir / "manifest.json", manifest)

    def _write_config(self) -> None:
        config = {
            "learner": self.learner,
            self.learner: self.mcfg.to_dict(),
            "train": asdict(self.cfg),
            "run": self.run_config,
        }
        atomic.write_json(self.run_dir / "config.json", config)

    # --- checkpoints ----------------------------------------------------------------------------------------------
    def _checkpoint(self, agent: Learner) -> dict[str, Any]:
        return {
            "format": CHECKPOINT_FORMAT,
            "episodes_done": self.episodes_done,
            "updates_done": self.updates_done,
            "train_time_s": self.train_time_s,
            "learner": self.learner,
            f"{self.learner}_config": self.mcfg.to_dict(),
            "train_config": asdict(self.cfg),
            "env_spec": asdict(agent.spec),
            "agent": agent.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "best": self.best,
            "last_eval": self.last_eval,
            "provenance": self._provenance,
        }

    def _save(self, agent: Learner, best: bool) -> None:
        ckpt = self._checkpoint(agent)
        if best:  # best before last: an interrupt in between leaves a last.pt that redoes this evaluation
            _atomic_torch_save(self.ckpt_dir / "best.pt", ckpt)
        _atomic_torch_save(self.ckpt_dir / "last.pt", ckpt)

    def _restore(self, agent: Learner, ckpt: Mapping[str, Any]) -> None:
        agent.load_state_dict(ckpt["agent"])
        torch.set_rng_state(ckpt["torch_rng"])
        self.episodes_done = int(ckpt["episodes_done"])
        self.updates_done = int(ckpt["updates_done"])
        self.train_time_s = float(ckpt["train_time_s"])
        self.best = ckpt["best"]
        self.last_eval = ckpt["last_eval"]

    # --- the loop -----------------------------------------------------------------------------------------------
    def run(self) -> TrainResult:
        torch.set_num_threads(self.cfg.torch_threads)
        cfg = self.cfg
        t_start = time.perf_counter()
        episodes_at_start = 0
        status = "interrupted"
        writer = None
        lock = _lock_run_dir(self.run_dir)  # before anything is written: a second train on it is refused
        try:
            with RolloutWorkers(self.env_factory, cfg.workers, copies=cfg.copies) as pool:
                agent = registry.learner_class(self.learner)(pool.spec, self.mcfg, seed=cfg.seed)
                if self.resuming:
                    ckpt = load_checkpoint(self.ckpt_dir / "last.pt")
                    if (
                        EnvSpec(**{**ckpt["env_spec"], "agents": tuple(ckpt["env_spec"]["agents"])})
                        != pool.spec
                    ):
                        raise ValueError(
                            f"the env built for resuming differs from the run's: {pool.spec} vs {ckpt['env_spec']}"
                        )
                    check_provenance(ckpt, self.run_config, self.ckpt_dir / "last.pt")
                    self._restore(agent, ckpt)
                    self._write_config()
                    self._note_resume()
                else:
                    self._create_run_dir(pool.spec)
                    self._save(
                        agent, best=False
                    )  # episode 0: a run interrupted in its first batch can resume
                episodes_at_start = self.episodes_done
                episodes_log = _CsvLog(self.run_dir / "metrics" / "episodes.csv")
                evals_log = _CsvLog(self.run_dir / "metrics" / "evaluations.csv")
                if self.resuming:  # drop what was logged after the checkpoint: it is played again
                    episodes_log.truncate(lambda k: k < self.episodes_done)
                    evals_log.truncate(lambda k: k <= self.episodes_done)
                # Lazy import: tensorboard is slow to import and only the trainer needs it.
                from torch.utils.tensorboard import SummaryWriter

                writer = SummaryWriter(
                    str(self.run_dir / "tb"), purge_step=self.episodes_done if self.resuming else None
                )
                t_start = time.perf_counter()  # rates and ETA from here: worker start-up is a one-off
                self._loop(pool, agent, episodes_log, evals_log, writer, t_start, episodes_at_start)
                status = "completed"
        except KeyboardInterrupt:
            status = "interrupted"
        except SystemError as err:
            # Ctrl-C (or SIGTERM) inside a compiled env kernel: numba's dispatcher reports the KeyboardInterrupt
            # as its cause
            if not isinstance(err.__cause__, KeyboardInterrupt):
                raise
            status = "interrupted"
        finally:
            if writer is not None:
                writer.close()
        try:
            with contextlib.suppress(KeyboardInterrupt):  # a second Ctrl-C while reporting must not raise
                self._note_status(status)
                self._report("done" if status == "completed" else "interrupted", t_start, episodes_at_start)
        finally:
            lock.close()  # releases the lock
        return TrainResult(status, self.run_dir, self.episodes_done, self.last_eval, self.best)

    def _loop(
        self, pool, agent, episodes_log, evals_log, writer, t_start: float, episodes_at_start: int
    ) -> None:
        cfg = self.cfg
        last_eval_at = int(self.last_eval["episode"]) if self.last_eval else 0
        while self.episodes_done < cfg.episodes:
            t_batch = time.perf_counter()
            first = self.episodes_done
            n = min(cfg.episodes_per_update, cfg.episodes - first)
            tasks = [
                EpisodeTask(train_env_seed(cfg.seed, k), (cfg.seed, 0, k)) for k in range(first, first + n)
            ]
            results = pool.run(agent.rollout_policy(), tasks)
            t_rollout = time.perf_counter()
            _check_finite_rewards(results, first)
            stats = agent.update([traj for traj, _ in results])
            _check_finite_update(agent, stats, self.episodes_done + n)
            t_update = time.perf_counter()

            self.episodes_done += n
            self.updates_done += 1
            self.train_time_s += t_update - t_batch
            rows = [
                {
                    "episode": k,
                    "env_seed": task.env_seed,
                    "update": self.updates_done,
                    "time_s": round(self.train_time_s, 3),
                    **m,
                }
                for k, task, (_, m) in zip(range(first, first + n), tasks, results, strict=True)
            ]
            episodes_log.append(rows)
            batch = pd.DataFrame([m for _, m in results])
            self.last_batch = {
                "reward_mean": float(batch["reward"].mean()),
                "length_mean": float(batch["length"].mean()),
                **stats,
            }
            step = self.episodes_done
            for col in batch.columns:
                writer.add_scalar(f"train/{col}", float(batch[col].mean()), step)
            for key, value in stats.items():
                writer.add_scalar(f"loss/{key}", value, step)
            writer.add_scalar("perf/rollout_s", t_rollout - t_batch, step)
            writer.add_scalar("perf/update_s", t_update - t_rollout, step)
            writer.add_scalar("perf/episodes_per_s", n / max(t_update - t_batch, 1e-9), step)

            is_best = evaluated = False
            due = (
                self.episodes_done // cfg.eval_every > last_eval_at // cfg.eval_every
                or self.episodes_done == cfg.episodes
            )
            if cfg.eval_episodes > 0 and due and last_eval_at != self.episodes_done:
                evaluated = True
                t_eval = time.perf_counter()
                df = _evaluate(
                    pool,
                    agent.rollout_policy(),
                    eval_seeds(cfg.eval_episodes),
                    deterministic=cfg.eval_deterministic,
                    sampling_seed=cfg.seed,
                )
                summary = summarize(df)
                self.train_time_s += time.perf_counter() - t_eval
                last_eval_at = self.episodes_done
                self.last_eval = {"episode": float(self.episodes_done), **summary}
                is_best = _is_better(summary, self.best)
                if is_best:
                    self.best = dict(self.last_eval)
                evals_log.append(
                    [{"episode": self.episodes_done, "time_s": round(self.train_time_s, 3), **summary}]
                )
                for key, value in summary.items():
                    writer.add_scalar(f"eval/{key}", value, step)
                writer.add_scalar("perf/eval_s", time.perf_counter() - t_eval, step)
            self._save(agent, best=is_best)
            writer.flush()
            self._report("eval" if evaluated else "train", t_start, episodes_at_start)

    def _report(self, phase: str, t_start: float, episodes_at_start: int) -> None:
        if self.progress is None:
            return
        elapsed = time.perf_counter() - t_start
        done_here = self.episodes_done - episodes_at_start
        rate = done_here / elapsed if elapsed > 0 else 0.0
        remaining = self.cfg.episodes - self.episodes_done
        eta = remaining / rate if rate > 0 else None
        self.progress(
            Progress(
                phase,
                self.episodes_done,
                self.cfg.episodes,
                elapsed,
                rate,
                eta,
                self.last_eval,
                self.last_batch,
            )
        )

    def _note_status(self, status: str) -> None:
        """``status`` ("completed" or "interrupted") and the episodes done, in the manifest: what a scheduler reads."""
        path = self.run_dir / "manifest.json"
        if path.exists():
            manifest = json.loads(path.read_text())
            manifest["status"] = {"status": status, "episodes_done": self.episodes_done, "at": _now()}
            atomic.write_json(path, manifest)

    def _note_resume(self) -> None:
        path = self.run_dir / "manifest.json"
        manifest = json.loads(path.read_text()) if path.exists() else {}
        manifest.setdefault("resumes", []).append(
            {
                "at": _now(),
                "episodes_done": self.episodes_done,
                "workers": self.cfg.workers,
                "copies": self.cfg.copies,
                "git": _git_info(),
                "extra": self.manifest_extra,
            }
        )
        atomic.write_json(path, manifest)


# -------------------------------------------------------------------------------------------------- public API


def train(
    env_factory: EnvFactory,
    learner_config: Any = None,
    train_config: TrainConfig | None = None,
    *,
    run_config: Mapping[str, Any] | None = None,
    manifest_extra: Mapping[str, Any] | None = None,
    progress: ProgressCallback | None = None,
) -> TrainResult:
    """Train a new run in ``train_config.run_dir`` (must not exist or be empty).

    ``learner_config``: the config of a registered learner (:mod:`.learner`), which picks the learner; default
    the default learner's defaults.

    ``env_factory``: a picklable callable (a top-level function, or ``functools.partial`` of one with picklable
    arguments) returning a PettingZoo ``ParallelEnv``; called once per worker. ``run_config`` is written as is into
    ``config.json["run"]`` (the CLI puts the scenario there, so that it can rebuild the factory for ``resume``);
    ``manifest_extra`` goes into ``manifest.json["extra"]`` (e.g. the SUMO version).
    """
    trainer = Trainer(
        env_factory,
        learner_config if learner_config is not None else registry.config_class(registry.DEFAULT)(),
        train_config or TrainConfig(),
        run_config=run_config,
        manifest_extra=manifest_extra,
        progress=progress,
    )
    return trainer.run()


RUN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")  # a run directory's name: one folder, never a path


def run_name(label: str, seed: int, name: str | None = None) -> str:
    """The name of a new run directory: ``name`` when given (a slug, so that the run stays inside its parent
    folder; anything else is a ValueError), else ``LABEL-seedSEED-YYYYmmdd-HHMMSS`` in local time."""
    if name is None:
        return f"{label}-seed{seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    if not RUN_NAME.fullmatch(name):
        raise ValueError(
            f"--name {name!r}: use letters, digits, '.', '_' and '-' only (a folder inside --out)"
        )
    return name


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[list[int]]:
    """Inside, SIGTERM (Slurm, Ray, `docker stop`) stops a training as Ctrl-C does: the trainer keeps the last
    update's checkpoint and returns an interrupted result. Yields the list of the SIGTERMs received (empty when
    none came), so a caller can exit with 143 rather than 130; the previous handler is back afterwards."""
    received: list[int] = []

    def _terminate(signum, frame) -> None:
        received.append(signum)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        yield received
    finally:
        signal.signal(signal.SIGTERM, previous)


def read_run_config(run_dir: str | Path) -> dict[str, Any]:
    """``config.json`` of a run: {"learner": ..., NAME: ..., "train": ..., "run": ...} (the CLI rebuilds its env
    factory from it; a run from before the registry has no "learner": its learner is ``learner.LEGACY``)."""
    return json.loads((Path(run_dir) / "config.json").read_text())


def resume(
    run_dir: str | Path,
    env_factory: EnvFactory,
    *,
    workers: int | None = None,
    copies: int | None = None,
    episodes: int | None = None,
    manifest_extra: Mapping[str, Any] | None = None,
    progress: ProgressCallback | None = None,
) -> TrainResult:
    """Continue the run in ``run_dir`` from ``checkpoints/last.pt``, exactly where it stopped.

    ``workers`` and ``copies`` may differ from the original run (results do not depend on them); ``episodes`` may
    extend the run.
    The configs come from the checkpoint; ``run_dir`` is taken as given (the directory may have been moved).
    """
    run_dir = Path(run_dir)
    last = run_dir / "checkpoints" / "last.pt"
    if not last.exists():
        raise FileNotFoundError(
            f"{last} does not exist: {run_dir} is not a run directory, or it never reached its first checkpoint"
        )
    ckpt = load_checkpoint(last)
    tcfg = TrainConfig.from_dict(ckpt["train_config"])
    if episodes is not None and episodes < int(ckpt["episodes_done"]):
        raise ValueError(
            f"--episodes {episodes} is below the {ckpt['episodes_done']} episodes {run_dir} has already done"
        )
    overrides: dict[str, Any] = {"run_dir": str(run_dir)}
    if workers is not None:
        overrides["workers"] = workers
    if copies is not None:
        overrides["copies"] = copies
    if episodes is not None:
        overrides["episodes"] = episodes
    tcfg = replace(tcfg, **overrides)
    run_config = read_run_config(run_dir).get("run", {}) if (run_dir / "config.json").exists() else {}
    trainer = Trainer(
        env_factory,
        checkpoint_learner_config(ckpt),
        tcfg,
        run_config=run_config,
        manifest_extra=manifest_extra,
        progress=progress,
        resuming=True,
    )
    return trainer.run()


def provenance(run_config: Mapping[str, Any]) -> dict[str, Any]:
    """What a checkpoint records of where it came from: the resolved scenario's hash, the shield mode and barrier,
    and the code's commit. ``run_config`` is RUN/config.json's ``run`` part (``scenario`` and ``shield``)."""
    scenario = run_config.get("scenario")
    digest = (
        hashlib.sha256(json.dumps(scenario, sort_keys=True).encode()).hexdigest()[:16] if scenario else None
    )
    barrier = scenario.get("shield", {}).get("barrier") if isinstance(scenario, Mapping) else None
    return {
        "scenario": scenario.get("name") if isinstance(scenario, Mapping) else None,
        "scenario_sha256": digest,
        "shield": run_config.get("shield"),
        "barrier": barrier,
        "git_commit": _git_info()["commit"],
    }


_WARNED_CODE_CHANGE: set[str] = set()


def check_provenance(ckpt: Mapping[str, Any], run_config: Mapping[str, Any], path: str | Path) -> None:
    """Refuse a checkpoint whose scenario, shield or barrier differs from ``run_config``'s; warn once when the code
    changed since it was written. Checkpoints from before provenance was recorded pass unchecked."""
    stored = ckpt.get("provenance")
    if not stored or not stored.get("scenario_sha256"):
        return
    now = provenance(run_config)
    if now["scenario_sha256"] and now["scenario_sha256"] != stored["scenario_sha256"]:
        raise ValueError(
            f"{path} was trained on another scenario ({stored['scenario']}, hash {stored['scenario_sha256']}, "
            f"shield {stored['shield']}, barrier {stored['barrier']}) than this run's ({now['scenario']}, hash "
            f"{now['scenario_sha256']}, shield {now['shield']}, barrier {now['barrier']}): use the run it belongs to"
        )
    if now["shield"] and now["shield"] != stored["shield"]:
        raise ValueError(
            f"{path} was trained with shield {stored['shield']!r}, this run uses {now['shield']!r}"
        )
    commit, then = now["git_commit"], stored.get("git_commit")
    if commit and then and commit != then and str(path) not in _WARNED_CODE_CHANGE:
        _WARNED_CODE_CHANGE.add(str(path))
        print(
            f"warning: {path} was written by code at commit {then[:10]}, this is {commit[:10]}: results may differ",
            file=sys.stderr,
        )


def checkpoint_learner(ckpt: Mapping[str, Any]) -> str:
    """The name of the learner a checkpoint holds (one from before the registry: ``learner.LEGACY``)."""
    return str(ckpt.get("learner", registry.LEGACY))


def checkpoint_learner_config(ckpt: Mapping[str, Any]) -> Any:
    """The config of the learner a checkpoint holds; UnknownLearner when this code has no such learner."""
    name = checkpoint_learner(ckpt)
    return registry.config_class(name).from_dict(ckpt[f"{name}_config"])


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint as a dict (see ``Trainer._checkpoint`` for its keys); ValueError if it is not one."""
    try:
        ckpt = torch.load(Path(path), weights_only=True)
    except Exception as err:  # torch raises RuntimeError, UnpicklingError, EOFError ... for a bad file
        first_line = (str(err).strip().splitlines() or [""])[0][:160]
        raise ValueError(
            f"{path} is not a readable marl-hss-sumo checkpoint ({type(err).__name__}: {first_line})"
        ) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        found = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{path} has checkpoint format {found!r}, expected {CHECKPOINT_FORMAT}")
    return ckpt


def checkpoint_run(path: str | Path) -> tuple[Path, Path | None]:
    """``(checkpoint file, its run directory or None)`` for a run directory (its ``checkpoints/best.pt``) or a
    checkpoint file (its run: the folder above ``checkpoints/`` when that has a ``config.json``)."""
    path = Path(path)
    if path.is_dir():
        if not (path / "config.json").is_file():
            raise ValueError(
                f"{path} is not a run directory (no config.json); give the folder `train` created"
            )
        best = path / "checkpoints" / "best.pt"
        if not best.is_file():
            raise ValueError(f"{path} has no checkpoints/best.pt yet: it never finished an evaluation")
        return best, path
    if not path.is_file():
        raise ValueError(f"{path} is neither a run directory nor a checkpoint file")
    run = path.parent.parent
    return path, run if path.parent.name == "checkpoints" and (run / "config.json").is_file() else None


def load_actor(path: str | Path, run_config: Mapping[str, Any] | None = None) -> TrainedActor:
    """A checkpoint's actor (:class:`~marl_hss_sumo.marl.rollout.TrainedActor`): what ``evaluate``, ``stress
    --checkpoint``, ``audit --policies trained:RUN`` and the scripts play, and nothing of the critic.

    ``path``: a checkpoint file, or a run directory (its best checkpoint). ``run_config``: RUN/config.json's ``run``
    part of the run the checkpoint belongs to; by default the run directory's own, when the checkpoint lies in
    one (:func:`checkpoint_run`). A checkpoint trained on another scenario, shield or barrier than that run's is
    refused (:func:`check_provenance`), and the run scenario's ``observation`` section gives the actor's feature
    scales (None, unchecked, when no run is known)."""
    path, run = checkpoint_run(path)
    if run_config is None and run is not None:
        try:
            run_config = read_run_config(run).get("run", {})
        except (json.JSONDecodeError, UnicodeDecodeError, AttributeError) as err:
            raise ValueError(f"{run}/config.json is not a marl-hss-sumo run config ({err})") from None
    ckpt = load_checkpoint(path)
    if run_config is not None:
        check_provenance(ckpt, run_config, path)
    try:
        spec = EnvSpec(**{**ckpt["env_spec"], "agents": tuple(ckpt["env_spec"]["agents"])})
        tcfg = TrainConfig.from_dict(ckpt["train_config"])
        name, config = checkpoint_learner(ckpt), checkpoint_learner_config(ckpt)
        state, episodes_done = ckpt["agent"], int(ckpt["episodes_done"])
        policy = registry.learner_class(name).policy_from_state(spec, config, state)
    except (KeyError, ValueError, TypeError, AttributeError) as err:
        raise ValueError(f"{path} holds no actor this code can read ({type(err).__name__}: {err})") from None
    except RuntimeError as err:
        first_line = (str(err).strip().splitlines() or [""])[0][:160]
        raise ValueError(
            f"{path}: the actor's weights do not fit its env_spec ({spec.obs_dim} features, {spec.n_actions} "
            f"actions) and {name}_config: the file is damaged ({first_line})"
        ) from None
    scenario = (run_config or {}).get("scenario")
    observation = scenario.get("observation") if isinstance(scenario, Mapping) else None
    return TrainedActor(
        source=str(path), policy=policy, obs_dim=spec.obs_dim,
        n_actions=spec.n_actions, observation=dict(observation) if isinstance(observation, Mapping) else None,
        deterministic=tcfg.eval_deterministic, seed=tcfg.seed, episodes_done=episodes_done,
    )  # fmt: skip


def evaluate_checkpoint(
    checkpoint_path: str | Path,
    env_factory: EnvFactory,
    seeds: Sequence[int] | None = None,
    workers: int = 1,
    *,
    copies: int = 1,
    deterministic: bool | None = None,
    options: Callable[[int, int], dict[str, Any] | None] | None = None,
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
        df = _evaluate(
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
