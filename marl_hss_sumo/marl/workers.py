"""Parallel rollouts: N worker processes, each holding ONE env built from a picklable ``env_factory``; with
``copies`` > 1 that env plays up to ``copies`` episodes side by side (``env_factory(copies=copies)``, an env with
:func:`~marl_hss_sumo.marl.rollout.run_batch`'s batch API).

Why processes: libsumo runs one simulation per process. Why 'spawn': a forked copy of a parent that has imported
torch (OpenMP threads) or opened SUMO is not safe; spawn starts clean interpreters. Workers never import torch
(the policy they play is a learner's torch-free ``rollout_policy()``), so they start in about a second.

Protocol, one ``Pipe`` per worker:
    parent -> worker  ("policy", RolloutPolicy)      once per batch, before its episodes
                      ("run", chunk_id, [EpisodeTask, ...])   episodes played side by side
                      ("close",)
    worker -> parent  ("ready", EnvSpec)            once, after building the env
                      ("result", chunk_id, [(trajectory | None, metrics), ...])
                      ("error", traceback_text, "ExceptionType: message")

Results do not depend on the number of workers or on ``copies``: every task carries its own env seed and sampling
seed, every task of a call to ``run`` uses the same policy, an episode played beside others is the one played
alone, and results come back in task order. Chunks of tasks are handed out dynamically (two in flight per worker)
because episodes differ in length (a crash ends one early).
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing as mp
import os
import pickle
import signal
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from typing import TYPE_CHECKING, Any

from .buffer import Trajectory
from .rollout import EnvSpec, run_batch, run_episode

if TYPE_CHECKING:
    from .learner import RolloutPolicy

EnvFactory = Callable[[], Any]
EpisodeResult = tuple[Trajectory | None, dict[str, float]]


class WorkerError(RuntimeError):
    """A rollout worker failed, died or hung; the message names the worker (and carries its traceback).
    ``summary``: one line, the worker and the exception's type and message (what a person needs first)."""

    def __init__(self, message: str, summary: str | None = None) -> None:
        super().__init__(message)
        self.summary = summary or message


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity, not the machine's count): what workers can use."""
    return max(1, len(os.sched_getaffinity(0)))


MAX_AUTO_COPIES = (
    16  # the most episodes a worker plays side by side unless told (measured in docs/results/speed/copies/)
)


def default_copies(batch_episodes: int, workers: int) -> int:
    """Episodes each worker plays side by side by default: its share of a batch of ``batch_episodes``, at most
    MAX_AUTO_COPIES (at K = 10 and 16 a rollout step costs the same, docs/results.md)."""
    return max(1, min(MAX_AUTO_COPIES, -(-batch_episodes // workers)))


TASK_TIMEOUT_S = (
    300.0  # no result from any busy worker for this long: hung (a chunk of 16 episodes takes seconds)
)


@dataclass(frozen=True)
class EpisodeTask:
    """One episode to play: env seed, sampling seed, greedy or not, and options for ``env.reset``."""

    env_seed: int  # passed to env.reset(seed=...)
    rng_seed: tuple[int, ...]  # numpy SeedSequence entropy for the policy's sampling
    deterministic: bool = False  # greedy actions (argmax) instead of sampling
    options: dict[str, Any] | None = field(default=None)  # passed to env.reset(options=...), e.g. an FCD path
    keep_trajectory: bool = True  # evaluation episodes only need the metrics


def _play(
    env: Any, spec: EnvSpec, policy: RolloutPolicy, tasks: Sequence[EpisodeTask]
) -> list[EpisodeResult]:
    """A chunk (:func:`chunks`): several tasks side by side, or one alone."""
    if len(tasks) > 1:
        first = tasks[0]
        return run_batch(
            env, policy, [t.env_seed for t in tasks], deterministic=first.deterministic,
            episode_rng_seeds=[t.rng_seed for t in tasks], spec=spec, record=first.keep_trajectory,
        )  # fmt: skip
    (task,) = tasks
    traj, metrics = run_episode(
        env,
        policy,
        task.env_seed,
        deterministic=task.deterministic,
        episode_rng_seed=task.rng_seed,
        options=task.options,
        spec=spec,
        record=task.keep_trajectory,
    )
    return [(traj, metrics)]


def chunks(tasks: Sequence[EpisodeTask], workers: int, copies: int) -> list[list[int]]:
    """The tasks' indices in chunks of at most ``copies`` consecutive tasks alike (greedy or not, trajectory kept
    or not), as many chunks as the workers can share evenly; a task with ``options`` (an FCD file, a video) is
    played alone."""
    runs: list[tuple[tuple[bool, bool] | None, list[int]]] = []
    for i, task in enumerate(tasks):
        kind = None if task.options else (task.deterministic, task.keep_trajectory)
        if runs and kind is not None and kind == runs[-1][0]:
            runs[-1][1].append(i)
        else:
            runs.append((kind, [i]))
    out = []
    for _, run in runs:
        # the fewest pieces of at most ``copies`` tasks, a multiple of the workers
        pieces = workers * math.ceil(len(run) / (workers * copies))
        size, extra = divmod(len(run), pieces)
        start = 0
        for k in range(pieces):
            end = start + size + (k < extra)
            if end > start:
                out.append(run[start:end])
            start = end
    return out


def _build_env(env_factory: EnvFactory, copies: int) -> Any:
    if copies == 1:
        return env_factory()
    try:
        return env_factory(copies=copies)
    except TypeError as err:
        if "copies" not in str(err):
            raise
        raise TypeError(
            f"copies={copies} needs an env factory that takes copies= and builds an env with the batch API "
            f"(marl_hss_sumo.env.MergeEnv); this one does not ({err}): use copies=1"
        ) from None


def _worker_main(conn: Connection, env_factory: EnvFactory, copies: int = 1) -> None:
    # Ctrl-C (and a scheduler's SIGTERM) goes to the whole process group; only the parent handles it (it
    # checkpoints, then closes us, killing us if we do not stop).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    env = None
    try:
        env = _build_env(env_factory, copies)
        spec = EnvSpec.from_env(env)
        conn.send(("ready", spec))
        policy: RolloutPolicy | None = None
        while True:
            msg = conn.recv()
            if msg[0] == "close":
                break
            if msg[0] == "policy":
                policy = msg[1]
            elif msg[0] == "run":
                chunk_id, tasks = msg[1], msg[2]
                if policy is None:
                    raise RuntimeError("worker got an episode before any policy")
                conn.send(("result", chunk_id, _play(env, spec, policy, tasks)))
    except (EOFError, BrokenPipeError):
        pass  # the parent went away; nothing to report to
    except BaseException as err:
        message = f"{type(err).__name__}: {str(err).strip()}"
        with contextlib.suppress(OSError, BrokenPipeError):
            conn.send(("error", traceback.format_exc(), message))
    finally:
        if env is not None:
            with contextlib.suppress(Exception):
                env.close()
        conn.close()


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()  # signal.signal works only there


class RolloutWorkers:
    """Plays batches of episodes on ``n`` workers; ``n == 1`` plays them in this process (no subprocess).
    ``copies``: how many episodes each worker's env plays side by side (module docstring).

    Use as a context manager (or call ``close``). ``spec`` describes the env (read from worker 0).
    """

    def __init__(
        self,
        env_factory: EnvFactory,
        n: int = 1,
        *,
        copies: int = 1,
        start_method: str = "spawn",
        start_timeout: float = 120.0,
        task_timeout: float = TASK_TIMEOUT_S,
    ):
        if n < 1:
            raise ValueError(f"workers must be >= 1, got {n}")
        if copies < 1:
            raise ValueError(f"copies must be >= 1, got {copies}")
        self.n, self.copies = n, copies
        self.task_timeout = task_timeout
        self._local_env: Any = None
        self._procs: list[mp.process.BaseProcess] = []
        self._conns: list[Connection] = []
        if n == 1:
            self._local_env = _build_env(env_factory, copies)
            self.spec = EnvSpec.from_env(self._local_env)
            return
        ctx = mp.get_context(start_method)
        # Ignore SIGINT while starting the workers: an ignored signal stays ignored across exec and Python keeps it
        # so, hence a Ctrl-C during their (slow) imports cannot kill them with a traceback. Only for these few ms
        # does the parent not see Ctrl-C.
        old_handler = signal.signal(signal.SIGINT, signal.SIG_IGN) if _main_thread() else None
        try:
            for k in range(n):
                parent_conn, child_conn = ctx.Pipe()
                proc = ctx.Process(
                    target=_worker_main,
                    args=(child_conn, env_factory, copies),
                    name=f"rollout-{k}",
                    daemon=True,
                )
                try:
                    proc.start()
                except (pickle.PicklingError, AttributeError, TypeError) as e:
                    raise TypeError(
                        "env_factory must be picklable for worker processes: a top-level function, or "
                        f"functools.partial of one with picklable arguments ({e})"
                    ) from e
                child_conn.close()
                self._procs.append(proc)
                self._conns.append(parent_conn)
            if old_handler is not None:
                signal.signal(signal.SIGINT, old_handler)
                old_handler = None
            specs = [self._recv(k, timeout=start_timeout) for k in range(n)]
        except BaseException:
            self.close()
            raise
        finally:
            if old_handler is not None:
                signal.signal(signal.SIGINT, old_handler)
        for k, msg in enumerate(specs):
            if msg[0] != "ready":
                self.close()
                raise WorkerError(f"rollout worker {k} sent {msg[0]!r} instead of 'ready'")
            if msg[1] != specs[0][1]:
                self.close()
                raise WorkerError(
                    f"rollout worker {k} built an env unlike worker 0's: {msg[1]} vs {specs[0][1]}"
                )
        self.spec: EnvSpec = specs[0][1]

    def _recv(self, k: int, timeout: float | None = None) -> tuple:
        conn = self._conns[k]
        if timeout is not None and not conn.poll(timeout):
            raise WorkerError(f"rollout worker {k} did not answer within {timeout:.0f} s")
        try:
            msg = conn.recv()
        except (EOFError, ConnectionResetError, BrokenPipeError):  # which one depends on timing and platform
            self._procs[k].join(1.0)
            code = self._procs[k].exitcode
            raise WorkerError(f"rollout worker {k} died (exit code {code})") from None
        if msg[0] == "error":
            raise WorkerError(
                f"rollout worker {k} failed:\n{msg[1]}", summary=f"rollout worker {k} failed: {msg[2]}"
            )
        return msg

    def _send(self, k: int, message: tuple) -> None:
        try:
            self._conns[k].send(message)
        except (BrokenPipeError, ConnectionResetError, EOFError, OSError):
            raise WorkerError(
                f"rollout worker {k} died (exit code {self._procs[k].exitcode}) before it got its next task"
            ) from None

    def run(self, policy: RolloutPolicy, tasks: Sequence[EpisodeTask]) -> list[EpisodeResult]:
        """Play ``tasks`` with ``policy`` (a learner's ``rollout_policy()``, sent once to each worker); results in
        task order."""
        parts = chunks(tasks, self.n, self.copies)
        results: list[EpisodeResult | None] = [None] * len(tasks)
        if self._local_env is not None:
            for part in parts:
                for i, result in zip(
                    part, _play(self._local_env, self.spec, policy, [tasks[i] for i in part]), strict=True
                ):
                    results[i] = result
            return results  # type: ignore[return-value]

        for k in range(self.n):
            self._send(k, ("policy", policy))
        next_chunk = 0
        in_flight = [0] * self.n

        def submit(k: int) -> None:
            nonlocal next_chunk
            self._send(k, ("run", next_chunk, [tasks[i] for i in parts[next_chunk]]))
            in_flight[k] += 1
            next_chunk += 1

        # Two chunks in flight per worker hide the round trip without hurting the balance at the batch's end.
        for _ in range(2):
            for k in range(self.n):
                if next_chunk < len(parts):
                    submit(k)
        remaining = len(parts)
        while remaining:
            ready = wait(
                [c for k, c in enumerate(self._conns) if in_flight[k]] + [p.sentinel for p in self._procs],
                timeout=self.task_timeout,
            )
            if not ready:
                busy = ", ".join(str(k) for k in range(self.n) if in_flight[k])
                raise WorkerError(
                    f"rollout worker(s) {busy} sent no result for {self.task_timeout:.0f} s (hung; "
                    f"{sum(len(parts[c]) for c in range(len(parts)) if results[parts[c][0]] is None)} of "
                    f"{len(tasks)} episodes of the batch outstanding)"
                )
            for k, conn in enumerate(self._conns):
                if conn in ready or (self._procs[k].sentinel in ready and conn.poll()):
                    msg = self._recv(k)
                    _, chunk_id, chunk_results = msg
                    for i, result in zip(parts[chunk_id], chunk_results, strict=True):
                        results[i] = result
                    in_flight[k] -= 1
                    remaining -= 1
                    if next_chunk < len(parts):
                        submit(k)
                elif self._procs[k].sentinel in ready:
                    raise WorkerError(f"rollout worker {k} died (exit code {self._procs[k].exitcode})")
        return results  # type: ignore[return-value]

    def close(self, timeout: float = 10.0) -> None:
        """Stop the workers (they close their envs); drains pending results so nobody blocks on a full pipe."""
        if self._local_env is not None:
            env, self._local_env = self._local_env, None
            env.close()
            return
        for conn in self._conns:
            with contextlib.suppress(OSError, BrokenPipeError):
                conn.send(("close",))
        deadline = time.monotonic() + timeout
        for proc, conn in zip(self._procs, self._conns, strict=True):
            while proc.is_alive() and time.monotonic() < deadline:
                try:
                    if conn.poll(0.05):
                        conn.recv()  # a result of an abandoned batch: discard
                except (EOFError, OSError):
                    proc.join(0.5)
                    break
            if proc.is_alive():
                proc.kill()  # it ignores SIGTERM
            proc.join(1.0)
            conn.close()
        self._procs, self._conns = [], []

    def __enter__(self) -> RolloutWorkers:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
