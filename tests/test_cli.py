"""The real `marl-hss-sumo` command, as a user runs it (a subprocess of the installed console script)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import imageio.v3 as iio
import pandas as pd
import pytest

CLI = [sys.executable, "-m", "marl_hss_sumo.cli"]


def run(*args: str, check: bool = True, timeout: int = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "COLUMNS": "200"}
    proc = subprocess.run(
        [*CLI, *args], capture_output=True, text=True, timeout=timeout, env=env, check=False
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"{args} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


def test_every_command_explains_its_options():
    for command in ("doctor", "build-net", "stress", "train", "evaluate", "replay", "plot"):
        out = run(command, "--help").stdout
        assert "Usage" in out and "--help" in out


def test_bad_input_is_a_clear_message_not_a_traceback(tmp_path):
    for args, message in (
        (["stress", "--scenario", "heavy"], "unknown scenario 'heavy'; use one of [light, moderate]"),
        (
            ["stress", "--set", "traffic.ramp_spawn_x=[500.0]"],
            "ramp_spawn_x: every point must be in [0, 420)",
        ),
        (["replay", str(tmp_path / "missing.xml")], "does not exist"),
        (["stress", "--set", "shield.barier=braking"], "unknown key 'barier'"),
        (["stress", "--set", "shield.eta=7"], "shield.eta"),
        (["train", "--resume", str(tmp_path)], "is not a run directory"),
        (["evaluate", str(tmp_path)], "is not a run directory"),
        (["train", "--name", "../elsewhere", "--out", str(tmp_path)], "--name '../elsewhere'"),
        (["stress", "--set", "traffic.spawn_noise=8.0"], "lower traffic.spawn_noise to <= 7.50 m"),
        (["stress", "--set", "reward.collision=inf"], "reward.collision: Input should be a finite number"),
    ):
        proc = run(*args, check=False)
        assert proc.returncode != 0
        assert message in proc.stderr, proc.stderr
        assert "Traceback" not in proc.stderr


@pytest.mark.sumo
def test_stress_json_parses():
    report = json.loads(run("stress", "--scenario", "light", "--episodes", "2", "--json").stdout)
    assert report["episodes"] == 2 and report["collisions"] == 0 and report["shield"] == "hss"


@pytest.mark.sumo
def test_train_evaluate_resume_smoke(tmp_path: Path):
    out = tmp_path / "runs"
    common = ["--scenario", "light", "--workers", "2", "--out", str(out), "--name", "smoke"]
    run(
        "train",
        *common,
        "--episodes",
        "8",
        "--episodes-per-update",
        "4",
        "--eval-every",
        "4",
        "--eval-episodes",
        "2",
    )
    run_dir = out / "smoke"
    for item in ("config.json", "manifest.json", "metrics/episodes.csv", "metrics/evaluations.csv",
                 "checkpoints/last.pt", "checkpoints/best.pt", "tb"):  # fmt: skip
        assert (run_dir / item).exists(), item
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["extra"]["sumo_version"] and manifest["workers"] == 2
    assert json.loads((run_dir / "config.json").read_text())["run"]["scenario"]["name"] == "light"
    assert len(pd.read_csv(run_dir / "metrics/episodes.csv")) == 8

    summary = json.loads(
        run("evaluate", str(run_dir), "--episodes", "3", "--fcd", "1", "--video", "1", "--json").stdout
    )
    assert summary["episodes"] == 3 and summary["crash_count"] == 0
    assert (run_dir / "evaluation/best/fcd/episode-0.xml").stat().st_size > 1000
    video = iio.imread(run_dir / "evaluation/best/video/episode-0.gif")
    telemetry = pd.read_csv(run_dir / "evaluation/best/telemetry/episode-0.csv")
    assert len(video) == telemetry["time"].nunique() == 101  # the reset's frame and one per policy step
    assert not (run_dir / "evaluation/best/video/episode-1.gif").exists()
    written = run("plot-episode", str(run_dir)).stdout
    assert (run_dir / "evaluation/best/telemetry/episode-0.png").stat().st_size > 10_000, written
    run(
        "plot-episode",
        str(run_dir / "evaluation/best/fcd/episode-0.xml"),
        "--out",
        str(tmp_path / "from-fcd"),
    )
    assert (tmp_path / "from-fcd.pdf").is_file()
    assert len(pd.read_csv(run_dir / "evaluation/best/episodes.csv")) == 3

    run("train", "--resume", str(run_dir), "--episodes", "12", "--workers", "1")
    episodes = pd.read_csv(run_dir / "metrics/episodes.csv")
    assert list(episodes["episode"]) == list(range(12))  # continued, nothing duplicated

    replay = run("replay", str(run_dir), "--exact", "--no-gui").stdout
    assert "replayed 301 frames" in replay
    run("plot", str(run_dir), "--out", str(tmp_path / "fig.png"))

    broken = tmp_path / "broken.pt"
    broken.write_bytes((run_dir / "checkpoints/best.pt").read_bytes()[:1000])
    proc = run("evaluate", str(run_dir), "--checkpoint", str(broken), check=False)
    assert proc.returncode != 0 and "is not a readable marl-hss-sumo checkpoint" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert (tmp_path / "fig.png").stat().st_size > 10_000


@pytest.mark.sumo
def test_an_os_error_at_the_top_is_one_line(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    proc = run(
        "audit", "--episodes", "1", "--densities", "moderate", "--barriers", "braking", "--policies", "random",
        "--workers", "1", "--out", str(blocker / "audit"), check=False,
    )  # fmt: skip
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "a-file" in proc.stderr and "run the command again" in proc.stderr


def test_sumo_exceptions_reaching_the_top_are_one_line(monkeypatch, capsys):
    from marl_hss_sumo import cli

    class TraCIException(Exception):  # the name libsumo's and traci's exceptions carry
        pass

    def boom():
        raise TraCIException("Vehicle 'cav_0.3' is not known.\nmore detail")

    monkeypatch.setattr(cli, "app", boom)
    with pytest.raises(SystemExit) as exit_info:
        cli.run()
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert (
        "SUMO stopped: Vehicle 'cav_0.3' is not known." in err
        and "--resume" in err
        and "more detail" not in err
    )


def test_workers_are_capped_at_the_usable_cpus(capsys):
    import os

    from marl_hss_sumo import cli

    usable = len(os.sched_getaffinity(0))
    assert cli._workers(None) == usable and cli._workers(1) == 1
    assert cli._workers(usable + 5) == usable
    assert f"capped at {usable}" in capsys.readouterr().err


def test_resuming_a_run_whose_config_was_edited_invalid_names_the_key(tmp_path, moderate):
    import copy

    scenario = copy.deepcopy(moderate.to_dict())
    scenario["shield"]["tau"] = -1.0
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.json").write_text(json.dumps({"run": {"scenario": scenario, "shield": "hss"}}))
    proc = run("train", "--resume", str(run_dir), "--workers", "2", check=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert (
        "run.scenario" in proc.stderr
        and "shield.tau" in proc.stderr
        and "For further information" not in proc.stderr
    )


def test_a_validation_error_reaching_the_top_is_one_line(monkeypatch, capsys):
    from marl_hss_sumo import cli
    from marl_hss_sumo.scenario import Scenario

    def boom():
        Scenario.model_validate({"name": "x", "traffic": {"cav_count_draws": "many"}})

    monkeypatch.setattr(cli, "app", boom)
    with pytest.raises(SystemExit) as exit_info:
        cli.run()
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "traffic.cav_count_draws" in err and "For further information" not in err
