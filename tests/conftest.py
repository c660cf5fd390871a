"""Shared fixtures. Tests that need a real SUMO are marked ``sumo`` and skipped with a reason when it is missing.

- ``make``: MergeEnvs that are closed after the test (libsumo runs one simulation per process);
- ``invoke``: the CLI in this process (``cli.run()``, its error net included), for ``--help`` and bad input;
- ``tiny_run``: one tiny training run, trained once per session, for every test that needs *a* run directory
  (copy it with ``tiny_run_copy`` to change it);
- Hypothesis profiles: ``ci`` (derandomised, 60 examples: the default) and ``slow`` (600 random examples), chosen
  by ``HYPOTHESIS_PROFILE``; under ``slow`` the property tests also belong to the ``slow`` tier.
"""

from __future__ import annotations

import os

# Idle OpenMP threads sleep instead of spinning: beside the other test worker (and whatever else runs), torch's
# spinning threads made a toy training 5x slower (7.8 s against 1.1 s). It changes no number, only the waiting.
# Set before anything imports torch; subprocesses and spawned workers inherit it.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import is_hypothesis_test, settings

from marl_hss_sumo.scenario import load_scenario

settings.register_profile("ci", derandomize=True, max_examples=60, deadline=None, print_blob=True)
settings.register_profile("slow", max_examples=600, deadline=None, print_blob=True)
HYPOTHESIS_PROFILE = os.environ.get("HYPOTHESIS_PROFILE", "ci")
settings.load_profile(HYPOTHESIS_PROFILE)


def _sumo_problem() -> str | None:
    from marl_hss_sumo.sumo.locate import SumoError, find_sumo, import_backend, import_sumolib

    try:
        find_sumo().binary("sumo")
        import_backend("libsumo")
        import_sumolib()
    except SumoError as err:
        return str(err)
    return None


@pytest.hookimpl(tryfirst=True)  # before `-m` deselects: the marks added here count
def pytest_collection_modifyitems(config, items):
    problem = None
    checked = False
    for item in items:
        if HYPOTHESIS_PROFILE == "slow" and is_hypothesis_test(getattr(item, "obj", None)):
            item.add_marker(pytest.mark.slow)  # the property tests, with 10x the examples, join `-m slow`
        if "sumo" in item.keywords:
            if not checked:
                problem, checked = _sumo_problem(), True
            if problem:
                item.add_marker(pytest.mark.skip(reason=f"no SUMO: {problem}"))


@pytest.fixture(scope="session")
def moderate():
    return load_scenario("moderate")


@pytest.fixture(scope="session")
def light():
    return load_scenario("light")


@dataclass
class Invoked:
    """What a CLI command returned and printed (as ``subprocess.CompletedProcess`` has it)."""

    returncode: int
    stdout: str
    stderr: str


def _invoke(capsys, *args: str) -> Invoked:
    from marl_hss_sumo import cli

    argv = sys.argv
    capsys.readouterr()
    sys.argv = ["marl-hss-sumo", *map(str, args)]
    try:
        cli.run()
        code = 0
    except SystemExit as done:  # click exits with the command's code; the error net with its own
        code = done.code if isinstance(done.code, int) else (0 if done.code is None else 1)
    finally:
        sys.argv = argv
    out = capsys.readouterr()
    return Invoked(code, out.out, out.err)


@pytest.fixture
def invoke(capsys, monkeypatch):
    """``invoke("stress", "--help")``: the command run in this process, as the console script runs it."""
    monkeypatch.setenv("COLUMNS", "200")
    return lambda *args: _invoke(capsys, *args)


TINY_TRAIN = ["--scenario", "light", "--episodes", "8", "--episodes-per-update", "4", "--eval-every", "4",
              "--eval-episodes", "2", "--workers", "1"]  # fmt: skip


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory, worker_id) -> Path:
    """A run of 8 training episodes on light (two updates, two evaluations, best and last checkpoints), trained
    once per session in a subprocess of the real entry point, and shared by every pytest-xdist worker (the first
    one trains it, the others wait for it). Read it; to change it, use ``tiny_run_copy``."""
    import fcntl
    import subprocess

    if problem := _sumo_problem():
        pytest.skip(f"no SUMO: {problem}")
    # the session's folder: pytest-xdist's workers each have a folder in it; without xdist it is the base itself
    shared = tmp_path_factory.getbasetemp()
    if worker_id != "master":
        shared = shared.parent
    done = shared / "tiny-run" / "run"
    with open(shared / "tiny-run.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.is_dir():
            out = Path(tempfile.mkdtemp(prefix="tiny-run-", dir=shared))
            command = [sys.executable, "-m", "marl_hss_sumo.cli", "train", *TINY_TRAIN, "--out", str(out),
                       "--name", "run"]  # fmt: skip
            proc = subprocess.run(command, capture_output=True, text=True, timeout=600, check=False)
            assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
            # whole, or not at all: a failed training leaves no half run behind for the next worker
            out.rename(shared / "tiny-run")
    return done


@pytest.fixture
def tiny_run_copy(tiny_run, tmp_path) -> Path:
    """A private copy of ``tiny_run`` that a test may change."""
    return Path(shutil.copytree(tiny_run, tmp_path / "run"))


@pytest.fixture
def make():
    """``make(scenario="moderate", shield="hss", overrides=(), **MergeEnv_kwargs)``: a MergeEnv closed after the
    test; ``scenario`` a name (loaded with ``overrides``) or a Scenario."""
    from marl_hss_sumo.env import MergeEnv

    envs = []

    def build(scenario="moderate", shield="hss", overrides=(), **kwargs):
        config = load_scenario(scenario, list(overrides)) if isinstance(scenario, str) else scenario
        env = MergeEnv(config, shield=shield, **kwargs)
        envs.append(env)
        return env

    yield build
    for env in envs:
        env.close()
