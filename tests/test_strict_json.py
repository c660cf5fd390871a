"""Every JSON the tool writes or prints is strict JSON (RFC 8259): ``null`` where a value is not finite, never
``NaN`` or ``Infinity``, which ``jq`` and JavaScript's ``JSON.parse`` reject. Each output is parsed by
a reader that refuses those constants; the commands run in this process on tiny inputs."""

from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from marl_hss_sumo import atomic, strict_json
from marl_hss_sumo import sweep as sw
from marl_hss_sumo.cli import app
from marl_hss_sumo.scenario import ScenarioError, load_scenario
from marl_hss_sumo.settings import resolve

runner = CliRunner()


def _refuse(constant: str):
    raise ValueError(f"not JSON: {constant}")


def strict(text: str):
    """``text`` parsed as JSON proper: NaN, Infinity and -Infinity are errors."""
    return json.loads(text, parse_constant=_refuse)


def invoke(*args: str):
    result = runner.invoke(app, list(args), catch_exceptions=False)
    return result


def test_the_strict_reader_refuses_what_pythons_json_writes():
    with pytest.raises(ValueError, match="NaN"):
        strict(json.dumps({"x": math.nan}))
    with pytest.raises(ValueError, match="Infinity"):
        strict(json.dumps([math.inf]))


def test_finite_or_null_reaches_every_nested_float_and_numpy_scalar():
    data = {
        "inf": math.inf,
        "nested": {"nan": np.float64("nan"), "ok": 1.5, "list": [np.float32("-inf"), 2, (3.0, math.nan)]},
        "count": np.int64(7),
        "text": "nan",
        "none": None,
    }
    assert strict_json.finite_or_null(data) == {
        "inf": None,
        "nested": {"nan": None, "ok": 1.5, "list": [None, 2, [3.0, None]]},
        "count": 7,
        "text": "nan",
        "none": None,
    }
    text = strict_json.dumps(data, indent=2)
    assert strict(text)["nested"]["list"][2] == [3.0, None]
    assert type(strict(text)["count"]) is int


def test_dumps_writes_finite_values_exactly_as_json_does():
    """The same bytes as ``json.dumps`` wherever every value is finite: files written before keep their form."""
    obj = {"a": [1, 2.5, "x"], "b": {"c": None, "d": True}, "e": 1e-300}
    for kwargs in ({}, {"indent": 2}, {"indent": 2, "sort_keys": True, "default": str}):
        assert strict_json.dumps(obj, **kwargs) == json.dumps(obj, **kwargs)


def test_a_training_setting_that_is_not_finite_is_refused():
    """config.json records the settings and is read back on --resume, so none may be inf or nan (null would not
    read back as the setting)."""
    for item in ("mappo.lr_actor=inf", "mappo.max_grad_norm=nan"):
        with pytest.raises(ScenarioError, match="expected a finite number"):
            resolve("moderate", [item])


def test_the_json_files_are_strict(tmp_path):
    from marl_hss_sumo import atomic

    path = tmp_path / "manifest.json"
    atomic.write_json(path, {"best": {"reward_mean": math.nan, "min_time_headway_min": math.inf}, "x": 1})
    assert strict(path.read_text()) == {"best": {"reward_mean": None, "min_time_headway_min": None}, "x": 1}


@pytest.mark.sumo
def test_doctor_json_is_strict():
    result = invoke("doctor", "--json")
    assert result.exit_code == 0, result.stderr
    report = strict(result.stdout)
    assert report["backends"]["libsumo"]["importable"] is True


@pytest.mark.sumo
def test_stress_json_is_strict():
    """One seeded episode whose first infeasible QP has no leader: its time headway and gap are inf and the
    leader's speed is nan (the issue's example), null here."""
    result = invoke("stress", "--episodes", "1", "--json")
    assert result.exit_code == 0, result.stderr
    report = strict(result.stdout)
    assert (
        report["unsafe_starts"] == 0 and report["unsafe_start_min_time_headway"] is None
    )  # inf: no such start
    moment = report["first_infeasible"]
    if moment is not None and moment["leader"] == "-":
        assert moment["leader_speed"] is None and moment["time_headway"] is None


@pytest.mark.sumo
def test_audit_json_and_summary_are_strict(tmp_path):
    out = tmp_path / "audit"
    result = invoke(
        "audit", "--episodes", "1", "--densities", "moderate", "--barriers", "braking", "--policies", "random",
        "--workers", "1", "--out", str(out), "--json",
    )  # fmt: skip
    assert result.exit_code == 0, result.stderr
    (case,) = strict(result.stdout)["cases"]
    (written,) = strict((out / "summary.json").read_text())
    assert written["case"] == case["case"] and written["episodes"] == 1


def _run_dir(tmp_path: Path) -> Path:
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "best.pt").write_bytes(b"")
    scenario = load_scenario("light").to_dict()
    (run / "config.json").write_text(json.dumps({"run": {"scenario": scenario, "shield": "hss"}}))
    return run


def test_evaluate_json_and_summary_are_strict(tmp_path, monkeypatch):
    """The evaluation itself is replaced by one whose summary has an infinite headway and an undefined mean."""
    from marl_hss_sumo.marl import evaluation

    def fake(*args, **kwargs):
        summary = {"avg_speed_mean": 27.5, "min_time_headway_min": math.inf, "reward_mean": math.nan}
        return pd.DataFrame([{"episode": 0, "avg_speed": 27.5}]), summary

    monkeypatch.setattr(evaluation, "evaluate_checkpoint", fake)
    run = _run_dir(tmp_path)
    result = invoke("evaluate", str(run), "--episodes", "1", "--fcd", "0", "--workers", "1", "--json")
    assert result.exit_code == 0, result.stderr
    printed = strict(result.stdout)
    written = strict((run / "evaluation" / "best" / "summary.json").read_text())
    assert printed == written
    assert written["min_time_headway_min"] is None and written["reward_mean"] is None
    assert written["avg_speed_mean"] == 27.5


def _job(seed: int = 0) -> dict:
    (cell,) = sw.expand(["light"], ["hss"], [seed], {}, ["train.episodes=2"], 1)
    return {**asdict(cell), "overrides": list(cell.overrides), "key": cell.key(), "name": cell.name(),
            "settings": cell.settings()}  # fmt: skip


FAKE_CLI = """
import json, math, sys
from pathlib import Path
args = sys.argv[1:]
if args[0] == "evaluate":  # what a writer of Python's JSON would leave: NaN and Infinity
    run, label = Path(args[1]), args[args.index("--checkpoint") + 1]
    (run / "evaluation" / label).mkdir(parents=True, exist_ok=True)
    summary = {"avg_speed_mean": 27.0, "crash_count": 0, "episodes": 1, "min_time_headway_min": math.inf,
               "shield_interventions_mean": math.nan, "merge_rate_mean": 1.0, "checkpoint_episode": 2}
    (run / "evaluation" / label / "summary.json").write_text(json.dumps(summary))
"""


def test_a_sweep_cell_json_is_strict(tmp_path):
    """A cell run with a stand-in for the CLI whose summaries hold NaN and Infinity: cell.json holds null."""
    fake = tmp_path / "fake_cli.py"
    fake.write_text(FAKE_CLI)
    job = _job()
    run = tmp_path / "sweep" / sw.RUNS / job["name"]
    record = sw.run_cell(job, str(run), 1, cli=[sys.executable, str(fake)])
    written = strict((run / sw.CELL_FILE).read_text())
    assert written["status"] == "done" and written["key"] == record["key"]
    assert written["heldout"]["min_time_headway_min"] is None
    assert written["heldout_last"]["shield_interventions_mean"] is None


def test_table_reads_cells_with_null_and_leaves_the_value_out(tmp_path):
    """Strict cell files hold null for a headway that is not finite; Table I reads it as a missing value."""
    sweep = tmp_path / "sweep"
    for seed, headway in ((0, None), (1, 0.61)):
        job = _job(seed)
        heldout = {"avg_speed_mean": 27.0 + seed, "crash_count": 0, "episodes": 1, "min_time_headway_min": headway,
                   "shield_interventions_mean": 3.0, "merge_rate_mean": 1.0, "checkpoint_episode": 2}  # fmt: skip
        (sweep / sw.RUNS / job["name"]).mkdir(parents=True)
        atomic.write_json(
            sweep / sw.RUNS / job["name"] / sw.CELL_FILE, {**job, "status": "done", "heldout": heldout}
        )
    result = invoke("table", str(sweep))
    assert result.exit_code == 0, result.stderr
    cells = pd.read_csv(sweep / "cells.csv").sort_values("seed")
    assert math.isnan(cells["min TH [s]"].iloc[0]) and cells["min TH [s]"].iloc[1] == 0.61
    assert list(cells["avg speed [m/s]"]) == [27.0, 28.0]
