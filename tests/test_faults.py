"""Faults with real subprocesses: SIGTERM stops like Ctrl-C (checkpoint kept, status recorded, exit 143) and the
run resumes to the same result."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = [pytest.mark.sumo, pytest.mark.e2e]  # real trainings in real processes

TRAIN = [sys.executable, "-m", "marl_hss_sumo.cli", "train", "--scenario", "light", "--workers", "2"]


def _rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open() as handle:
        return list(csv.DictReader(handle))


def _train(run: Path, episodes: int) -> list[str]:
    return [*TRAIN, "--episodes", str(episodes), "--eval-every", "40", "--eval-episodes", "2",
            "--out", str(run.parent), "--name", run.name]  # fmt: skip


WAIT_S = 240  # for the episodes a fault waits for


def _wait_for_episodes(proc: subprocess.Popen, run: Path, after: int) -> None:
    """Until ``after`` episodes of ``run`` are logged; a run that ends first, or a deadline that passes first,
    fails the test saying so (and the run is stopped), so a fault is never fired at the wrong moment."""
    deadline = time.monotonic() + WAIT_S
    while (logged := len(_rows(run / "metrics" / "episodes.csv"))) < after:
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the run ended (exit {proc.returncode}) after {logged} of the {after} episodes the "
                        f"fault waits for:\n{out[-2000:]}{err[-2000:]}")  # fmt: skip
        if time.monotonic() > deadline:
            proc.terminate()  # SIGTERM: it stops as on Ctrl-C, its workers with it
            try:
                out, err = proc.communicate(timeout=120)
            except subprocess.TimeoutExpired:
                proc.kill()
                out, err = proc.communicate()
            pytest.fail(f"{logged} of the {after} episodes the fault waits for were logged in {WAIT_S} s; the run "
                        f"was stopped, no fault fired:\n{out[-2000:]}{err[-2000:]}")  # fmt: skip
        time.sleep(0.2)


def _train_then(run: Path, episodes: int, after: int, fault) -> subprocess.CompletedProcess:
    """Start a training run, wait until ``after`` episodes are logged, do ``fault(process)``, let it end."""
    proc = subprocess.Popen(_train(run, episodes), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for_episodes(proc, run, after)
    fault(proc)
    out, err = proc.communicate(timeout=120)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def _sigterm_after(run: Path, episodes: int, after: int) -> subprocess.CompletedProcess:
    return _train_then(run, episodes, after, lambda proc: proc.send_signal(signal.SIGTERM))


def test_sigterm_keeps_the_checkpoint_records_the_status_and_exits_143(tmp_path):
    run = tmp_path / "run"
    done = _sigterm_after(run, 200, after=40)
    assert done.returncode == 143, done.stderr
    assert "Traceback" not in done.stderr and "--resume" in done.stdout
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["status"]["status"] == "interrupted" and manifest["status"]["episodes_done"] >= 20
    assert (run / "checkpoints" / "last.pt").is_file()


def _resumes_to_the_uninterrupted_result(tmp_path: Path, stop) -> None:
    """Train 120 episodes straight, and again stopped by ``stop(run)`` then resumed: the same evaluations."""
    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    subprocess.run(_train(straight, 120), check=True, capture_output=True, timeout=600)
    stop(stopped)
    resumed = subprocess.run(
        [*TRAIN[:4], "--resume", str(stopped)], capture_output=True, text=True, timeout=600
    )
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads((stopped / "manifest.json").read_text())["status"]["status"] == "completed"

    def evaluations(run: Path) -> list[dict]:
        return [
            {k: v for k, v in r.items() if k != "time_s"} for r in _rows(run / "metrics" / "evaluations.csv")
        ]

    assert evaluations(stopped) and evaluations(stopped) == evaluations(straight)


@pytest.mark.slow
def test_a_run_stopped_by_sigterm_resumes_to_the_uninterrupted_result(tmp_path):
    def stop(run: Path) -> None:
        assert _sigterm_after(run, 120, after=50).returncode == 143

    _resumes_to_the_uninterrupted_result(tmp_path, stop)


def test_a_concurrent_resume_on_a_running_train_is_refused(tmp_path):
    run = tmp_path / "run"
    proc = subprocess.Popen(_train(run, 400), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_episodes(proc, run, 1)  # the run is under way: it holds its lock
        second = subprocess.run(
            [*TRAIN[:4], "--resume", str(run)], capture_output=True, text=True, timeout=120
        )
        assert second.returncode == 2 and "is in use by pid" in second.stderr, second.stderr
        assert "Traceback" not in second.stderr
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            proc.communicate(timeout=120)


def _children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(c) for c in path.read_text().split()] if path.exists() else []


def _sigkill_a_worker_after(run: Path, episodes: int, after: int) -> subprocess.CompletedProcess:
    def kill_worker(proc: subprocess.Popen) -> None:
        workers = [c for c in _children(proc.pid) if "spawn_main" in Path(f"/proc/{c}/cmdline").read_text()]
        assert len(workers) == 2, workers
        os.kill(workers[-1], signal.SIGKILL)

    return _train_then(run, episodes, after, kill_worker)


def test_a_killed_worker_is_one_line_naming_it_and_how_to_resume(tmp_path):
    run = tmp_path / "run"
    done = _sigkill_a_worker_after(run, 400, after=20)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "rollout worker 1 died" in done.stderr and f"--resume {run}" in done.stderr


@pytest.mark.slow
def test_after_a_killed_worker_resume_gives_the_uninterrupted_result(tmp_path):
    def stop(run: Path) -> None:
        assert _sigkill_a_worker_after(run, 120, after=50).returncode == 2

    _resumes_to_the_uninterrupted_result(tmp_path, stop)
