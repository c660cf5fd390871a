"""Sweeps: a grid of training runs, each trained and then evaluated on the held-out seeds, on Ray or here.

A **cell** is one run: a scenario, a shield mode, a seed and its ``--set`` keys (the barrier among them). Its
identity is a hash of its resolved settings (the scenario after every ``--set``, the shield, the learner's and
the schedule's settings, the held-out episode count) and of the code's version, so a sweep started again skips the
cells it finished and resumes an interrupted one from its checkpoint; a changed setting or a new code version is a
new cell. The worker count is not part of it: it changes nothing but the wall time.

Each cell runs the commands a user would, in a subprocess (``train`` or ``train --resume``, then ``evaluate``
on the best checkpoint), so its run directory is an ordinary one. On Ray each cell is one task that asks for
``cpus`` CPUs (its rollout workers); the sweep directory must be visible to every node (one machine, or a shared
file system).

Layout::

    SWEEP/sweep.json          the grid, the cells, where they ran (Ray's resources), when
    SWEEP/runs/<cell>/        the run directory of one cell (see ``train``), plus
    SWEEP/runs/<cell>/cell.json   its resolved settings, hash, status, wall times and held-out summary
    SWEEP/logs/<cell>.log     what its commands printed
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import itertools
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from marl_hss_sumo import __version__, atomic
from marl_hss_sumo.marl.run_dir import RunDirectory
from marl_hss_sumo.marl.workers import usable_cpus
from marl_hss_sumo.scenario import ScenarioError

CELL_FILE = "cell.json"
SWEEP_FILE = "sweep.json"
RUNS = "runs"
LOGS = "logs"
HELDOUT_EPISODES = 100


class SweepError(RuntimeError):
    """A sweep cannot start (no Ray, a bad grid) or a cell failed; the message says which and how to go on."""


@dataclass(frozen=True)
class Cell:
    scenario: str  # a scenario name or path, as given
    shield: str  # "hss" | "none"
    seed: int
    overrides: tuple[str, ...]  # --set items, sorted; the barrier is one of them
    heldout_episodes: int = HELDOUT_EPISODES

    def settings(self) -> dict[str, Any]:
        """The resolved settings this cell computes with (ScenarioError for a bad key or value); resolved once."""
        return self._settings

    @functools.cached_property
    def _settings(self) -> dict[str, Any]:
        from marl_hss_sumo.marl.schedule import TrainConfig
        from marl_hss_sumo.settings import checked, resolve

        resolved = resolve(self.scenario, self.overrides)
        train = asdict(checked(TrainConfig, {**resolved.train, "seed": self.seed}, "train"))
        for key in ("workers", "copies", "run_dir"):  # where and how fast, never what
            train.pop(key)
        return {
            "scenario": resolved.scenario.to_dict(),
            "shield": self.shield,
            resolved.learner: asdict(resolved.learner_config),  # "mappo": {...} for the default learner
            "train": train,
            "heldout_episodes": self.heldout_episodes,
        }

    def key(self) -> str:
        blob = json.dumps({"settings": self.settings(), "version": __version__}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:10]

    def name(self) -> str:
        settings = self.settings()
        method = "none" if self.shield == "none" else f"hss-{settings['scenario']['shield']['barrier']}"
        return f"{settings['scenario']['name']}-{method}-seed{self.seed}-{self.key()}"


def parse_grid(items: Sequence[str]) -> dict[str, list[str]]:
    """``--grid KEY=v1,v2`` items -> {KEY: [v1, v2]}; commas inside brackets stay (``[64,64],[128,128]``)."""
    grid: dict[str, list[str]] = {}
    for item in items:
        if "=" not in item:
            raise SweepError(
                f"--grid {item!r}: expected KEY=V1,V2,..., e.g. --grid shield.barrier=paper,braking"
            )
        key, text = (part.strip() for part in item.split("=", 1))
        values, depth, current = [], 0, ""
        for char in text:
            depth += (char in "[{") - (char in "]}")
            if char == "," and depth == 0:
                values.append(current.strip())
                current = ""
            else:
                current += char
        values.append(current.strip())
        if key in grid or not all(values):
            raise SweepError(f"--grid {item!r}: give each key once, with non-empty values")
        grid[key] = values
    return grid


def expand(
    scenarios: Sequence[str],
    shields: Sequence[str],
    seeds: Sequence[int],
    grid: Mapping[str, Sequence[str]],
    overrides: Sequence[str] = (),
    heldout_episodes: int = HELDOUT_EPISODES,
) -> list[Cell]:
    """Every combination as a cell, in a stable order. The unshielded baseline takes no shield.* key of the grid
    (it never calls the shield), so it is one cell per scenario, seed and remaining keys, not one per barrier."""
    if "train.seed" in grid or any(item.split("=", 1)[0].strip() == "train.seed" for item in overrides):
        raise SweepError("give the seeds with --seeds, not as train.seed")
    cells: dict[str, Cell] = {}
    keys = list(grid)
    for scenario, shield, combo, seed in itertools.product(
        scenarios, shields, itertools.product(*(grid[k] for k in keys)), seeds
    ):
        chosen = [f"{k}={v}" for k, v in zip(keys, combo, strict=True)]
        if shield == "none":
            chosen = [item for item in chosen if not item.startswith("shield.")]
        cell = Cell(scenario, shield, int(seed), tuple(sorted([*overrides, *chosen])), heldout_episodes)
        try:
            cells.setdefault(cell.key(), cell)
        except (ScenarioError, FileNotFoundError) as err:
            raise SweepError(
                f"cell {scenario} / {shield} / seed {seed} / {' '.join(chosen)}: {err}"
            ) from None
    return list(cells.values())


# ------------------------------------------------------------------------------------------------- one cell


def cell_record(run_dir: Path) -> dict[str, Any] | None:
    path = run_dir / CELL_FILE
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None


def finished_record(run_dir: Path, key: str) -> dict[str, Any] | None:
    """The cell.json of a cell that finished with these settings (``key``), else None."""
    record = cell_record(run_dir)
    return record if record and record.get("status") == "done" and record.get("key") == key else None


def run_cell(
    cell: dict[str, Any], run_dir: str, cpus: int, cli: Sequence[str] | None = None
) -> dict[str, Any]:
    """Train (or resume) one cell and evaluate its best checkpoint; return its record (also in cell.json).

    ``cell`` is ``asdict(Cell)`` plus its ``key``, ``name`` and resolved ``settings``. Runs the CLI in
    subprocesses; a KeyboardInterrupt (Ctrl-C, or Ray cancelling the task) stops the training with SIGTERM, which
    keeps its last checkpoint.
    """
    run = Path(run_dir)
    done = finished_record(run, cell["key"])
    if done:
        return done
    cli = list(cli or [sys.executable, "-m", "marl_hss_sumo.cli"])
    run.parent.mkdir(parents=True, exist_ok=True)
    resumed = RunDirectory(run).last_checkpoint.is_file()
    if run.exists() and not resumed:  # died before its first checkpoint: nothing to keep
        shutil.rmtree(run)
    if resumed:
        train = [*cli, "train", "--resume", str(run), "--workers", str(cpus)]
    else:
        train = [*cli, "train", "--scenario", cell["scenario"], "--shield", cell["shield"], "--seed",
                 str(cell["seed"]), "--workers", str(cpus), "--out", str(run.parent), "--name", run.name]  # fmt: skip
        train += [arg for item in cell["overrides"] for arg in ("--set", item)]
    evaluate = [
        *cli,
        "evaluate",
        str(run),
        "--episodes",
        str(cell["heldout_episodes"]),
        "--workers",
        str(cpus),
    ]
    # the best checkpoint is the paper's protocol; the last one shows what the best-checkpoint rule picked over
    evaluations = {
        "best": [*evaluate, "--checkpoint", "best", "--fcd", "1", "--json"],
        "last": [*evaluate, "--checkpoint", "last", "--fcd", "0", "--json"],
    }
    log = run.parent.parent / LOGS / f"{run.name}.log"
    log.parent.mkdir(exist_ok=True)
    started = time.time()
    with open(log, "a") as out:
        out.write(f"\n# {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(train)}\n")
        out.flush()
        _run(train, out, f"cell {cell['name']}: training")
        trained = time.time()
        for label, command in evaluations.items():
            out.write(f"# {' '.join(command)}\n")
            out.flush()
            _run(command, out, f"cell {cell['name']}: evaluation of the {label} checkpoint")
    sweep_dir = run.parent.parent
    heldout = {label: _relative_paths(json.loads((run / "evaluation" / label / "summary.json").read_text()),
                                      sweep_dir) for label in evaluations}  # fmt: skip
    record = {
        **cell,
        "status": "done",
        "version": __version__,
        "resumed": resumed,
        # this session's `train` command: a resumed cell's earlier sessions are not in it (``resumed`` says so)
        "train_wall_s": round(trained - started, 1),
        "evaluate_wall_s": round(time.time() - trained, 1),
        "cpus": cpus,
        "heldout": heldout["best"],
        "heldout_last": heldout["last"],
    }
    atomic.write_json(run / CELL_FILE, record)
    return record


def _relative_paths(summary: dict[str, Any], sweep_dir: Path) -> dict[str, Any]:
    """A summary whose paths inside the sweep directory are relative to it: a committed cell stays valid in a
    clone elsewhere (the sweep directory is the root its readers resolve them against)."""
    root = sweep_dir.resolve()

    def relative(value: Any) -> Any:
        if isinstance(value, str) and os.path.isabs(value):
            with contextlib.suppress(ValueError):
                return Path(value).resolve().relative_to(root).as_posix()
        return value

    return {key: relative(value) for key, value in summary.items()}


_RUNNING: set[subprocess.Popen] = (
    set()
)  # this process's cell commands (the local executor stops them on Ctrl-C)
_RUNNING_LOCK = threading.Lock()
_STOPPING = threading.Event()  # set on Ctrl-C: no cell command starts after it


def _run(cmd: list[str], out, what: str) -> None:
    # a session of its own: a terminal's Ctrl-C reaches the sweep, which stops its cells in order
    with _RUNNING_LOCK:
        if _STOPPING.is_set():
            raise SweepError(f"{what}: not started, the sweep was interrupted")
        proc = subprocess.Popen(
            cmd, stdout=out, stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=_die_with_parent
        )
        _RUNNING.add(proc)
    try:
        # Polled, not one blocking wait: Ray cancels a running task with an asynchronous KeyboardInterrupt, which
        # Python delivers between bytecodes only, never inside a blocking waitpid.
        while (code := proc.poll()) is None:
            time.sleep(0.5)
    except BaseException:  # a cancelled Ray task: let the trainer write its checkpoint, then go
        _stop(proc)
        raise
    finally:
        with _RUNNING_LOCK:
            _RUNNING.discard(proc)
    if code != 0:
        raise SweepError(f"{what} failed (exit code {code}); see {out.name}")


def _die_with_parent() -> None:
    """In the child, before exec (Linux): SIGTERM when the process that started it dies, so a killed Ray worker or
    sweep never leaves a training running on its own (SIGTERM makes it checkpoint and stop)."""
    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_pdeathsig = 1
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM)


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM: ``train`` writes its checkpoint and exits; SIGKILL if it has not after 120 s."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(120)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)


# ---------------------------------------------------------------------------------------------- the sweep

CellDone = Callable[[dict[str, Any], int, int], None]  # (record or {"name", "error"}, finished, total)


def run_sweep(
    cells: Sequence[Cell],
    out: Path,
    *,
    cpus: int,
    executor: str = "ray",
    address: str | None = None,
    on_done: CellDone | None = None,
    command: Sequence[str] = (),
    allow_unauthenticated_ray: bool = False,
) -> list[dict[str, Any]]:
    """Run the cells not finished yet; returns every cell's record (failed ones as {"name", "error"}). On
    Ray, a cluster without token authentication is refused unless ``allow_unauthenticated_ray``
    (:func:`init_ray`)."""
    out.mkdir(parents=True, exist_ok=True)
    jobs = [
        {
            **asdict(c),
            "overrides": list(c.overrides),
            "key": c.key(),
            "name": c.name(),
            "settings": c.settings(),
        }
        for c in cells
    ]
    records: dict[str, dict[str, Any]] = {}
    for job in jobs:
        if record := finished_record(out / RUNS / job["name"], job["key"]):
            records[job["name"]] = record
    pending = [job for job in jobs if job["name"] not in records]
    meta = {
        "command": list(command), "version": __version__, "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "executor": executor, "cpus_per_cell": cpus, "cells": [job["name"] for job in jobs],
        "already_done": len(jobs) - len(pending),
    }  # fmt: skip
    finished = len(records)

    def collect(job: dict[str, Any], record: dict[str, Any]) -> None:
        nonlocal finished
        finished += 1
        records[job["name"]] = record
        if on_done:
            on_done(record, finished, len(jobs))

    if executor == "ray":
        meta["resources"] = _run_on_ray(
            pending, out, cpus, address, collect, meta, out / SWEEP_FILE, allow_unauthenticated_ray
        )
    elif executor == "local":
        meta["resources"] = {"CPU": float(usable_cpus())}
        atomic.write_json(out / SWEEP_FILE, meta)
        parallel = max(1, usable_cpus() // cpus)
        pool = ThreadPoolExecutor(parallel)
        futures = {pool.submit(run_cell, job, str(out / RUNS / job["name"]), cpus): job for job in pending}
        try:
            for future, job in futures.items():
                try:
                    collect(job, future.result())
                except SweepError as err:
                    collect(job, {"name": job["name"], "error": str(err)})
        except KeyboardInterrupt:  # stop the running cells (they checkpoint), start no other
            for future in futures:
                future.cancel()
            with _RUNNING_LOCK:
                _STOPPING.set()
                running = list(_RUNNING)
            for proc in running:
                _stop(proc)
            raise
        finally:
            pool.shutdown(wait=True)
            _STOPPING.clear()
    else:
        raise SweepError(f"unknown executor {executor!r}: use ray or local")
    meta["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    atomic.write_json(out / SWEEP_FILE, meta)
    return [records[job["name"]] for job in jobs]


# Ray from which token authentication is on by default for every cluster (docs/reliability.md, Security)
RAY_MIN_VERSION = (2, 61)
SECURITY_DOC = "docs/reliability.md, Security"
# Ray's switch for clusters of more than one machine: off, a node takes the loopback address and its servers
# listen there only, and no other node can join (Ray's default on Windows and macOS)
_SINGLE_MACHINE = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
_saved_single_machine: list[str | None] = []


def init_ray(address: str | None, *, allow_unauthenticated: bool = False):
    """Ray, connected to the cluster at ``address``, or to a new one on this machine that listens on the
    loopback address only. Either must authenticate with Ray's token (``RAY_AUTH_MODE=token``, Ray's default
    from 2.61): ``RAY_AUTH_MODE=disabled`` here, or a cluster that refuses this machine's token, is a
    SweepError naming the setting, unless ``allow_unauthenticated`` (``--allow-unauthenticated-ray``). Undo
    with :func:`shutdown_ray`."""
    mode = os.environ.get("RAY_AUTH_MODE", "token").strip()
    if mode not in ("token", "disabled"):
        raise SweepError(f"RAY_AUTH_MODE={mode!r}: Ray knows token (its default) and disabled")
    if mode == "disabled" and not allow_unauthenticated:
        what = f"join the Ray cluster at {address}" if address else "start a Ray cluster"
        raise SweepError(
            f"RAY_AUTH_MODE=disabled: the sweep would {what} without token authentication, on which "
            "anyone who can reach its ports runs any code; unset RAY_AUTH_MODE (Ray authenticates by default "
            f"from 2.61), or pass --allow-unauthenticated-ray on a trusted private network ({SECURITY_DOC})"
        )
    if address:
        _check_reachable(address)
    else:  # before Ray is imported: its constants are read then, and its processes inherit it
        _saved_single_machine.append(os.environ.get(_SINGLE_MACHINE))
        os.environ[_SINGLE_MACHINE] = "0"
    try:
        import ray
    except ImportError:
        _restore_single_machine()
        raise SweepError(
            "the sweep runs its cells on Ray, which is not installed: pip install -e '.[ray]' "
            "(or run them here with --executor local)"
        ) from None
    version = tuple(int(part) for part in re.findall(r"\d+", ray.__version__)[:2])
    if version < RAY_MIN_VERSION:
        _restore_single_machine()
        raise SweepError(
            f"Ray {ray.__version__} does not authenticate its clusters by default (Ray 2.61 does): "
            "pip install 'ray>=2.61' (pip install -e '.[ray]'), or run the cells here with --executor local"
        )
    quiet = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
    if address:
        try:
            ray.init(address=address, **quiet)
        except ray.exceptions.AuthenticationError:
            raise SweepError(
                f"--address {address}: the Ray cluster refused this machine's token; either it runs without "
                "token authentication (RAY_AUTH_MODE=disabled), which the sweep joins only with "
                "RAY_AUTH_MODE=disabled here too and --allow-unauthenticated-ray, or its token is not here: "
                "run `ray get-auth-token` on its head node and put the token in ~/.ray/auth_token or in the "
                f"file RAY_AUTH_TOKEN_PATH names ({SECURITY_DOC})"
            ) from None
        except ConnectionError as err:  # nothing there, or not Ray
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise SweepError(f"--address {address}: no Ray cluster to join ({first})") from None
        return ray
    try:  # a new cluster, never a running one
        context = ray.init(address="local", num_cpus=usable_cpus(), **quiet)
    except BaseException:
        _restore_single_machine()
        raise
    node = context.address_info.get("node_ip_address")
    if node not in ("127.0.0.1", "::1"):
        shutdown_ray()
        raise SweepError(
            f"the sweep's Ray cluster took the address {node}, not the loopback address "
            f"({_SINGLE_MACHINE}=0 did not keep Ray {ray.__version__} there): run the cells here with "
            f"--executor local, or start a cluster as you need it and give its --address ({SECURITY_DOC})"
        )
    return ray


def _check_reachable(address: str) -> None:
    """A HOST:PORT where nothing listens is a SweepError at once (Ray itself retries it for minutes)."""
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit() or "://" in address:  # auto, ray://…: Ray's own forms
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=10).close()
    except OSError as err:
        raise SweepError(
            f"--address {address}: nothing answers there ({err.strerror or err}); give the head node's "
            "HOST:PORT (its GCS port, 6379 by default) or auto"
        ) from None


def shutdown_ray() -> None:
    """Disconnect from Ray (and stop the cluster :func:`init_ray` started); its environment is put back."""
    import ray

    try:
        ray.shutdown()
    finally:
        _restore_single_machine()


def _restore_single_machine() -> None:
    while _saved_single_machine:
        previous = _saved_single_machine.pop()
        if previous is None:
            os.environ.pop(_SINGLE_MACHINE, None)
        else:
            os.environ[_SINGLE_MACHINE] = previous


def _run_on_ray(
    pending, out, cpus, address, collect, meta, meta_path, allow_unauthenticated=False
) -> dict[str, float]:
    ray = init_ray(address, allow_unauthenticated=allow_unauthenticated)
    try:
        resources = {k: float(v) for k, v in ray.cluster_resources().items() if k in ("CPU", "memory")}
        resources["nodes"] = float(len([n for n in ray.nodes() if n.get("Alive")]))
        if resources.get("CPU", 0.0) < cpus:
            raise SweepError(
                f"each cell asks for {cpus} CPUs, the Ray cluster has {resources.get('CPU', 0):g}: "
                "lower --cpus-per-cell"
            )
        meta["resources"] = resources
        atomic.write_json(meta_path, meta)
        task = ray.remote(run_cell).options(num_cpus=cpus, max_retries=0)
        refs = {task.remote(job, str(out / RUNS / job["name"]), cpus): job for job in pending}
        try:
            while refs:
                # with a timeout: a blocking ray.wait never returns to Python, where Ctrl-C is handled
                ready, _ = ray.wait(list(refs), num_returns=1, timeout=1.0)
                if not ready:
                    continue
                job = refs.pop(ready[0])
                try:
                    collect(job, ray.get(ready[0]))
                except ray.exceptions.RayTaskError as err:
                    cause = err.cause if isinstance(err.cause, Exception) else err
                    collect(job, {"name": job["name"], "error": str(cause).strip().splitlines()[0]})
        except KeyboardInterrupt:
            for ref in refs:
                ray.cancel(ref)  # raises KeyboardInterrupt in the task: its training checkpoints and stops
            with contextlib.suppress(Exception):
                ray.wait(list(refs), num_returns=len(refs), timeout=150)
            raise
        return resources
    finally:
        shutdown_ray()
