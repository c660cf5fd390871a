"""The training loop around a learner (:mod:`.learner`, MAPPO by default).

One iteration = play ``episodes_per_update`` training episodes with the current policy (on the workers), one
update of the learner, an evaluation when ``eval_every`` training episodes have passed, then
``checkpoints/last.pt``. Nothing here knows about SUMO: the env comes from a picklable
``env_factory() -> pettingzoo.ParallelEnv``.

The rest of a run lives beside this loop, one concern per module:
- :mod:`.schedule`: ``TrainConfig`` and the seed schedule (which env seed and sampling seed each episode gets);
- :mod:`.run_dir`: the run directory's layout, its lock, config.json, manifest.json and the CSV logs;
- :mod:`.checkpoints`: what a checkpoint holds, its provenance, and the actor inside (``load_actor``);
- :mod:`.evaluation`: evaluations on fixed seeds, their summary, and ``evaluate_checkpoint``.

Interrupts: Ctrl-C (KeyboardInterrupt) stops the loop and returns ``TrainResult(status="interrupted")``. The
checkpoint on disk is the one written after the last completed update (a partial batch is dropped); ``resume``
continues from it exactly: same weights, optimiser moments, minibatch generator and episode counter, and the CSV
rows / TensorBoard events past that point are discarded, so nothing is duplicated.
"""

from __future__ import annotations

import contextlib
import math
import signal
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import pandas as pd
import torch

from . import checkpoints
from . import learner as registry
from .evaluation import evaluate, is_better, summarize
from .learner import Learner
from .rollout import EnvSpec
from .run_dir import RunDirectory, RunLogs
from .schedule import TrainConfig, eval_seeds, seed_notes, train_env_seed
from .workers import EnvFactory, EpisodeTask, RolloutWorkers

# isort: split
# Re-exported for the code outside this package that imported them from here before they had modules of their own
# (new code imports them from those): a run directory's checkpoint and actor, its evaluation, its config and name.
from .checkpoints import load_actor as load_actor
from .checkpoints import load_checkpoint as load_checkpoint
from .evaluation import evaluate_checkpoint as evaluate_checkpoint
from .run_dir import RunDirectoryLocked as RunDirectoryLocked
from .run_dir import read_run_config as read_run_config
from .run_dir import run_name as run_name
from .schedule import heldout_seeds as heldout_seeds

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


# ------------------------------------------------------------------------------------------------ non-finite values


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


# --------------------------------------------------------------------------------------------------------- trainer


class Trainer:
    """Plays one run in its run directory. Use ``train()`` / ``resume()``; this class is what they build."""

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
        self._provenance = checkpoints.provenance(self.run_config)
        self.manifest_extra = dict(manifest_extra or {})
        self.progress = progress
        self.resuming = resuming
        self.run_dir = Path(train_config.run_dir)
        self.dir = RunDirectory(self.run_dir)
        self.episodes_done = 0
        self.updates_done = 0
        self.train_time_s = 0.0  # training wall time summed over sessions (for the CSV's time_s)
        self.best: dict[str, float] | None = None
        self.last_eval: dict[str, float] | None = None
        self.last_batch: dict[str, float] | None = None

    # --- the run directory and checkpoints ---------------------------------------------------------------------
    def _config(self) -> dict[str, Any]:
        """RUN/config.json."""
        return {
            "learner": self.learner,
            self.learner: self.mcfg.to_dict(),
            "train": asdict(self.cfg),
            "run": self.run_config,
        }

    def _create(self, agent: Learner, spec: EnvSpec) -> None:
        self.dir.create(
            self._config(),
            {
                "seeds": seed_notes(self.cfg),
                "workers": self.cfg.workers,
                "copies": self.cfg.copies,
                "torch_threads": self.cfg.torch_threads,
                "env_spec": asdict(spec),
                "extra": self.manifest_extra,
            },
        )
        self._save(agent, best=False)  # episode 0: a run interrupted in its first batch can resume

    def _continue(self, agent: Learner, spec: EnvSpec) -> None:
        ckpt = checkpoints.load_checkpoint(self.dir.last_checkpoint)
        if checkpoints.env_spec(ckpt) != spec:
            raise ValueError(
                f"the env built for resuming differs from the run's: {spec} vs {ckpt['env_spec']}"
            )
        checkpoints.check_provenance(ckpt, self.run_config, self.dir.last_checkpoint)
        agent.load_state_dict(ckpt["agent"])
        torch.set_rng_state(ckpt["torch_rng"])
        self.episodes_done = int(ckpt["episodes_done"])
        self.updates_done = int(ckpt["updates_done"])
        self.train_time_s = float(ckpt["train_time_s"])
        self.best = ckpt["best"]
        self.last_eval = ckpt["last_eval"]
        self.dir.write_config(self._config())
        self.dir.note_resume(self.episodes_done, self.cfg.workers, self.cfg.copies, self.manifest_extra)

    def _save(self, agent: Learner, best: bool) -> None:
        ckpt = checkpoints.build(
            agent,
            learner=self.learner,
            learner_config=self.mcfg,
            train_config=self.cfg,
            episodes_done=self.episodes_done,
            updates_done=self.updates_done,
            train_time_s=self.train_time_s,
            best=self.best,
            last_eval=self.last_eval,
            provenance=self._provenance,
        )
        if best:  # best before last: an interrupt in between leaves a last.pt that redoes this evaluation
            checkpoints.save(self.dir.best_checkpoint, ckpt)
        checkpoints.save(self.dir.last_checkpoint, ckpt)

    # --- the loop -----------------------------------------------------------------------------------------------
    def run(self) -> TrainResult:
        torch.set_num_threads(self.cfg.torch_threads)
        cfg = self.cfg
        t_start = time.perf_counter()
        episodes_at_start = 0
        status = "interrupted"
        logs = None
        self.dir.lock()  # before anything is written: a second train on it is refused
        try:
            with RolloutWorkers(self.env_factory, cfg.workers, copies=cfg.copies) as pool:
                agent = registry.learner_class(self.learner)(pool.spec, self.mcfg, seed=cfg.seed)
                if self.resuming:
                    self._continue(agent, pool.spec)
                else:
                    self._create(agent, pool.spec)
                episodes_at_start = self.episodes_done
                logs = self.dir.open_logs(self.episodes_done if self.resuming else None)
                t_start = time.perf_counter()  # rates and ETA from here: worker start-up is a one-off
                self._loop(pool, agent, logs, t_start, episodes_at_start)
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
            if logs is not None:
                logs.close()
        try:
            with contextlib.suppress(KeyboardInterrupt):  # a second Ctrl-C while reporting must not raise
                self.dir.note_status(status, self.episodes_done)
                self._report("done" if status == "completed" else "interrupted", t_start, episodes_at_start)
        finally:
            self.dir.unlock()
        return TrainResult(status, self.run_dir, self.episodes_done, self.last_eval, self.best)

    def _loop(
        self, pool: RolloutWorkers, agent: Learner, logs: RunLogs, t_start: float, episodes_at_start: int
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
            batch = pd.DataFrame([m for _, m in results])
            means = {col: float(batch[col].mean()) for col in batch.columns}
            self.last_batch = {"reward_mean": means["reward"], "length_mean": means["length"], **stats}
            perf = {
                "rollout_s": t_rollout - t_batch,
                "update_s": t_update - t_rollout,
                "episodes_per_s": n / max(t_update - t_batch, 1e-9),
            }
            logs.batch(self.episodes_done, rows, means, stats, perf)

            is_best = evaluated = False
            due = (
                self.episodes_done // cfg.eval_every > last_eval_at // cfg.eval_every
                or self.episodes_done == cfg.episodes
            )
            if cfg.eval_episodes > 0 and due and last_eval_at != self.episodes_done:
                evaluated = True
                t_eval = time.perf_counter()
                df = evaluate(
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
                is_best = is_better(summary, self.best)
                if is_best:
                    self.best = dict(self.last_eval)
                row = {"episode": self.episodes_done, "time_s": round(self.train_time_s, 3), **summary}
                logs.evaluation(self.episodes_done, row, summary, time.perf_counter() - t_eval)
            self._save(agent, best=is_best)
            logs.flush()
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
    directory = RunDirectory(run_dir)
    last = directory.last_checkpoint
    if not last.exists():
        raise FileNotFoundError(
            f"{last} does not exist: {run_dir} is not a run directory, or it never reached its first checkpoint"
        )
    ckpt = checkpoints.load_checkpoint(last)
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
    run_config = directory.read_config().get("run", {}) if directory.config_file.exists() else {}
    trainer = Trainer(
        env_factory,
        checkpoints.checkpoint_learner_config(ckpt),
        tcfg,
        run_config=run_config,
        manifest_extra=manifest_extra,
        progress=progress,
        resuming=True,
    )
    return trainer.run()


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
