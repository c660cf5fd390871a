"""A run directory: everything one training run writes, and the one place that knows its layout::

    RUN/.lock                    held by the train or resume writing here (pid and host inside)
    RUN/config.json              {"learner": NAME, NAME: its config, "train": TrainConfig, "run": the caller's dict}
    RUN/manifest.json            git commit, Python, packages, seeds, workers, caller's extras, resume history,
                                 and the last status ("completed" or "interrupted")
    RUN/metrics/episodes.csv     one row per training episode
    RUN/metrics/evaluations.csv  one row per evaluation
    RUN/tb/                      TensorBoard events (train/*, eval/*, loss/*, perf/*), step = training episodes
    RUN/checkpoints/last.pt      after every update (see :mod:`.checkpoints`)
    RUN/checkpoints/best.pt      the best evaluation so far

Every file is written through :mod:`marl_hss_sumo.atomic` (whole or not at all), except the CSV logs, which
append whole rows and are cut back to the checkpoint on resume. No torch here.
"""

from __future__ import annotations

import csv
import io
import json
import os
import platform
import re
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import IO, Any

from marl_hss_sumo import atomic

LOCK_NAME = ".lock"
RUN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")  # a run directory's name: one folder, never a path


class RunDirectoryLocked(FileExistsError):
    """Another train or resume holds this run directory."""


class RunDirectory:
    """One run's folder. ``lock()`` before writing; ``create`` for a new run, ``note_resume`` for a resumed one."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.config_file = self.path / "config.json"
        self.manifest_file = self.path / "manifest.json"
        self.episodes_csv = self.path / "metrics" / "episodes.csv"
        self.evaluations_csv = self.path / "metrics" / "evaluations.csv"
        self.checkpoints = self.path / "checkpoints"
        self.last_checkpoint = self.checkpoints / "last.pt"
        self.best_checkpoint = self.checkpoints / "best.pt"
        self.tensorboard = self.path / "tb"
        self._lock: IO[str] | None = None

    # --- the lock ---------------------------------------------------------------------------------------------
    def lock(self) -> None:
        """An exclusive lock on RUN/.lock until ``unlock()`` (or until the process dies); RunDirectoryLocked
        naming the holder when another process has it."""
        import fcntl

        self.path.mkdir(parents=True, exist_ok=True)
        handle = open(self.path / LOCK_NAME, "a+")  # noqa: SIM115 - held open on purpose: the lock lives with it
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "another process"
            handle.close()
            raise RunDirectoryLocked(
                f"run directory {self.path} is in use by {holder}: wait for it to finish, or stop it and resume"
            ) from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"pid {os.getpid()} on {platform.node()}\n")
        handle.flush()
        self._lock = handle

    def unlock(self) -> None:
        if self._lock is not None:
            self._lock.close()  # releases the lock
            self._lock = None

    # --- config.json and manifest.json ---------------------------------------------------------------------------
    def create(self, config: Mapping[str, Any], manifest: Mapping[str, Any]) -> None:
        """A new run: the folders, ``config.json`` and ``manifest.json`` (what made it, then ``manifest``'s
        entries); FileExistsError when the folder holds anything but the lock."""
        if self.path.exists() and any(p.name != LOCK_NAME for p in self.path.iterdir()):
            raise FileExistsError(
                f"run directory {self.path} exists and is not empty; use resume() or another --out"
            )
        for folder in (self.episodes_csv.parent, self.tensorboard, self.checkpoints):
            folder.mkdir(parents=True, exist_ok=True)
        self.write_config(config)
        made_by = {
            "created": _now(),
            "git": git_info(),
            "python": sys.version,
            "platform": platform.platform(),
            "packages": package_versions(),
        }
        atomic.write_json(self.manifest_file, {**made_by, **manifest, "resumes": []})

    def write_config(self, config: Mapping[str, Any]) -> None:
        atomic.write_json(self.config_file, dict(config))

    def read_config(self) -> dict[str, Any]:
        return read_run_config(self.path)

    def note_resume(self, episodes_done: int, workers: int, copies: int, extra: Mapping[str, Any]) -> None:
        """One entry of the manifest's resume history."""
        manifest = json.loads(self.manifest_file.read_text()) if self.manifest_file.exists() else {}
        manifest.setdefault("resumes", []).append(
            {
                "at": _now(),
                "episodes_done": episodes_done,
                "workers": workers,
                "copies": copies,
                "git": git_info(),
                "extra": dict(extra),
            }
        )
        atomic.write_json(self.manifest_file, manifest)

    def note_status(self, status: str, episodes_done: int) -> None:
        """``status`` ("completed" or "interrupted") and the episodes done, in the manifest: what a scheduler reads."""
        if self.manifest_file.exists():
            manifest = json.loads(self.manifest_file.read_text())
            manifest["status"] = {"status": status, "episodes_done": episodes_done, "at": _now()}
            atomic.write_json(self.manifest_file, manifest)

    # --- the logs ---------------------------------------------------------------------------------------------------
    def open_logs(self, resumed_at: int | None = None) -> RunLogs:
        """The metrics logs, for a new run or one resumed from its checkpoint at ``resumed_at`` episodes."""
        return RunLogs(self, resumed_at)


class RunLogs:
    """A training's metrics as it goes: metrics/episodes.csv, metrics/evaluations.csv and the TensorBoard events
    in tb/ (``train/*``, ``loss/*``, ``perf/*``, ``eval/*``), each at the step of the training episodes done."""

    def __init__(self, run: RunDirectory, resumed_at: int | None = None):
        self.episodes = CsvLog(run.episodes_csv)
        self.evaluations = CsvLog(run.evaluations_csv)
        if resumed_at is not None:  # drop what was logged after the checkpoint: it is played again
            self.episodes.truncate(lambda k: k < resumed_at)
            self.evaluations.truncate(lambda k: k <= resumed_at)
        # Lazy import: tensorboard is slow to import (and loads torch), and only a training writes events.
        from torch.utils.tensorboard import SummaryWriter

        self.events = SummaryWriter(str(run.tensorboard), purge_step=resumed_at)

    def batch(
        self,
        step: int,
        rows: list[dict[str, Any]],
        means: Mapping[str, float],
        losses: Mapping[str, float],
        perf: Mapping[str, float],
    ) -> None:
        """One batch: its episodes' rows, their mean metrics, the update's losses and the batch's timings."""
        self.episodes.append(rows)
        for group, values in (("train", means), ("loss", losses), ("perf", perf)):
            for key, value in values.items():
                self.events.add_scalar(f"{group}/{key}", value, step)

    def evaluation(
        self, step: int, row: dict[str, Any], summary: Mapping[str, float], seconds: float
    ) -> None:
        """One evaluation: its row of evaluations.csv, and its summary and wall time as events."""
        self.evaluations.append([row])
        for key, value in summary.items():
            self.events.add_scalar(f"eval/{key}", value, step)
        self.events.add_scalar("perf/eval_s", seconds, step)

    def flush(self) -> None:
        self.events.flush()

    def close(self) -> None:
        self.events.close()


class CsvLog:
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


def read_run_config(run_dir: str | Path) -> dict[str, Any]:
    """``config.json`` of a run: {"learner": ..., NAME: ..., "train": ..., "run": ...} (the CLI rebuilds its env
    factory from it; a run from before the registry has no "learner": its learner is ``learner.LEGACY``)."""
    return json.loads((Path(run_dir) / "config.json").read_text())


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


def git_info() -> dict[str, Any]:
    """The package's git commit and whether its tree is dirty (None, None outside a checkout)."""
    try:
        return {"commit": _git("rev-parse", "HEAD"), "dirty": bool(_git("status", "--porcelain"))}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


def _git(*args: str) -> str:
    root = Path(__file__).resolve().parents[2]
    return subprocess.run(
        ["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10, check=True
    ).stdout.strip()


def package_versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for name in ("marl-hss-sumo", "torch", "numpy", "pandas", "pettingzoo", "gymnasium", "tensorboard"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")
