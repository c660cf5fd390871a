"""The `marl-hss-sumo` command as a user runs it: in this process (``invoke``: the entry function with its error
net), and once per command family as a real process of the installed console script."""

from __future__ import annotations

import json
import os
import subprocess
import sys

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


COMMANDS = ("doctor", "build-net", "stress", "audit", "train", "evaluate", "replay", "plot-episode", "plot",
            "sweep", "table")  # fmt: skip


def test_the_console_script_is_the_entry_point():
    """One real process: the installed entry point starts, and its errors are one line with exit code 2."""
    proc = run("--version")
    assert proc.stdout.startswith("marl-hss-sumo ")
    proc = run("stress", "--scenario", "heavy", check=False)
    assert (
        proc.returncode == 2 and "unknown scenario 'heavy'" in proc.stderr and "Traceback" not in proc.stderr
    )


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_explains_its_options(invoke, command):
    result = invoke(command, "--help")
    assert result.returncode == 0 and "Usage" in result.stdout and "--help" in result.stdout


@pytest.mark.parametrize(
    "args, message",
    [
        (
            ["stress", "--scenario", "heavy"],
            "unknown scenario 'heavy'; use one of [light, mixed-light, mixed-moderate, mixed-moderate-aggressive, moderate]",
        ),
        (
            ["stress", "--set", "traffic.ramp_spawn_x=[500.0]"],
            "ramp_spawn_x: every point must be in [0, 420)",
        ),
        (["replay", "{tmp}/missing.xml"], "does not exist"),
        (["stress", "--set", "shield.barier=braking"], "unknown key 'barier'"),
        (["stress", "--set", "shield.eta=7"], "shield.eta"),
        (["train", "--resume", "{tmp}"], "is not a run directory"),
        (["evaluate", "{tmp}"], "is not a run directory"),
        (["train", "--name", "../elsewhere", "--out", "{tmp}"], "--name '../elsewhere'"),
        (["stress", "--set", "traffic.spawn_noise=8.0"], "lower traffic.spawn_noise to <= 7.50 m"),
        (["stress", "--set", "reward.collision=inf"], "reward.collision: Input should be a finite number"),
    ],
)
def test_bad_input_is_a_clear_message_not_a_traceback(invoke, tmp_path, args, message):
    result = invoke(*(arg.format(tmp=tmp_path) for arg in args))
    assert result.returncode == 2
    assert message in result.stderr, result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.sumo
def test_stress_json_parses(invoke):
    result = invoke("stress", "--scenario", "light", "--episodes", "2", "--json")
    report = json.loads(result.stdout)
    assert report["episodes"] == 2 and report["collisions"] == 0 and report["shield"] == "hss"


@pytest.mark.sumo
def test_the_tiny_run_has_every_file_of_a_run_directory(tiny_run):
    for item in ("config.json", "manifest.json", "metrics/episodes.csv", "metrics/evaluations.csv",
                 "checkpoints/last.pt", "checkpoints/best.pt", "tb"):  # fmt: skip
        assert (tiny_run / item).exists(), item
    manifest = json.loads((tiny_run / "manifest.json").read_text())
    assert manifest["extra"]["sumo_version"] and manifest["workers"] == 1
    assert json.loads((tiny_run / "config.json").read_text())["run"]["scenario"]["name"] == "light"
    assert len(pd.read_csv(tiny_run / "metrics/episodes.csv")) == 8
    assert len(pd.read_csv(tiny_run / "metrics/evaluations.csv")) == 2  # episodes 4 and 8


@pytest.mark.sumo
def test_evaluate_writes_fcd_video_and_telemetry_that_plot_and_replay_read(invoke, tiny_run_copy, tmp_path):
    run_dir = tiny_run_copy
    result = invoke("evaluate", run_dir, "--episodes", "3", "--fcd", "1", "--video", "1", "--json")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["episodes"] == 3 and summary["crash_count"] == 0
    assert len(pd.read_csv(run_dir / "evaluation/best/episodes.csv")) == 3
    assert (run_dir / "evaluation/best/fcd/episode-0.xml").stat().st_size > 1000
    video = iio.imread(run_dir / "evaluation/best/video/episode-0.gif")
    telemetry = pd.read_csv(run_dir / "evaluation/best/telemetry/episode-0.csv")
    assert len(video) == telemetry["time"].nunique() == 101  # the reset's frame and one per policy step
    assert not (run_dir / "evaluation/best/video/episode-1.gif").exists()

    assert invoke("plot-episode", run_dir).returncode == 0
    assert (run_dir / "evaluation/best/telemetry/episode-0.png").stat().st_size > 10_000
    fcd = run_dir / "evaluation/best/fcd/episode-0.xml"
    assert invoke("plot-episode", fcd, "--out", tmp_path / "from-fcd").returncode == 0
    assert (tmp_path / "from-fcd.pdf").is_file()
    replay = invoke("replay", run_dir, "--exact", "--no-gui")
    assert (
        replay.returncode == 0 and "replayed 301 frames" in replay.stdout
    )  # 100 policy steps of 3 SUMO steps


@pytest.mark.sumo
def test_plot_draws_a_runs_curves_and_a_broken_checkpoint_is_one_line(invoke, tiny_run, tmp_path):
    assert invoke("plot", tiny_run, "--out", tmp_path / "fig.png").returncode == 0
    assert (tmp_path / "fig.png").stat().st_size > 10_000
    broken = tmp_path / "broken.pt"
    broken.write_bytes((tiny_run / "checkpoints/best.pt").read_bytes()[:1000])
    result = invoke("evaluate", tiny_run, "--checkpoint", broken)
    assert result.returncode == 2 and "is not a readable marl-hss-sumo checkpoint" in result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.sumo
def test_resume_continues_the_run_without_duplicating_a_row(invoke, tiny_run_copy):
    # in this process: the tiny run itself was trained by the real entry point
    result = invoke("train", "--resume", tiny_run_copy, "--episodes", "12", "--workers", "1")
    assert result.returncode == 0, result.stderr
    episodes = pd.read_csv(tiny_run_copy / "metrics/episodes.csv")
    assert list(episodes["episode"]) == list(range(12))  # continued, nothing duplicated
    manifest = json.loads((tiny_run_copy / "manifest.json").read_text())
    assert manifest["status"]["status"] == "completed"


@pytest.mark.sumo
def test_an_os_error_at_the_top_is_one_line(invoke, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    result = invoke(
        "audit", "--episodes", "1", "--densities", "moderate", "--barriers", "braking", "--policies", "random",
        "--workers", "1", "--out", blocker / "audit",
    )  # fmt: skip
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "a-file" in result.stderr and "run the command again" in result.stderr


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


def test_resuming_a_run_whose_config_was_edited_invalid_names_the_key(invoke, tmp_path, moderate):
    import copy

    scenario = copy.deepcopy(moderate.to_dict())
    scenario["shield"]["tau"] = -1.0
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.json").write_text(json.dumps({"run": {"scenario": scenario, "shield": "hss"}}))
    result = invoke("train", "--resume", run_dir, "--workers", "1")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert (
        "run.scenario" in result.stderr
        and "shield.tau" in result.stderr
        and "For further information" not in result.stderr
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
