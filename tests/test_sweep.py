"""Sweeps, --set for every setting, Table I and Figs. 5-6: the pieces, then the whole pipeline on a tiny schedule,
with Ray (a local cluster and one started by `ray start --head`) and without it."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from marl_hss_sumo import sweep as sw
from marl_hss_sumo.paper import PAPER_VALUES, ci95, table_i
from marl_hss_sumo.scenario import ScenarioError
from marl_hss_sumo.settings import resolve, split_overrides

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "marl_hss_sumo.cli"]
TINY = ["--set", "train.episodes=4", "--set", "train.episodes_per_update=2", "--set", "train.eval_every=2",
        "--set", "train.eval_episodes=1", "--heldout", "2", "--cpus-per-cell", "1"]  # fmt: skip


def cli(*args: str, env: dict | None = None, timeout: int = 900) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout, check=False,
                          env={**os.environ, "COLUMNS": "200", **(env or {})})  # fmt: skip


# ------------------------------------------------------------------------------------------------- --set


def test_set_reaches_mappo_and_the_schedule_with_types():
    scenario, sections = split_overrides(
        ["shield.barrier=braking", "mappo.lr_actor=3e-4", "mappo.actor_hidden=[64, 32]", "train.eval_every=100",
         "mappo.clip_value_loss=true"]
    )  # fmt: skip
    assert scenario == ["shield.barrier=braking"]
    assert sections["mappo"] == {"lr_actor": 3e-4, "actor_hidden": (64, 32), "clip_value_loss": True}
    assert sections["train"] == {"eval_every": 100}
    settings = resolve("light", ["mappo.epochs=3", "shield.barrier=braking"])
    assert (
        settings.learner == "mappo"
        and settings.learner_config.epochs == 3
        and settings.scenario.shield.barrier == "braking"
    )


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("mappo.lr=1", "unknown key 'lr'; known keys here: mappo.actor_hidden"),
        ("mappo.lr_actor=fast", "expected a number, got 'fast'"),
        ("mappo.epochs=2.5", "expected an integer, got 2.5"),
        ("mappo.epochs=0", "--set mappo.epochs is out of range: 0"),
        ("train.workers=4", "use --workers"),
        ("train.copies=4", "use --copies"),
        ("train.run_dir=x", "use --out and --name"),
        ("trian.episodes=4", "unknown key 'trian'; known keys here: name, description, traffic"),
        ("mappo.gamma", "expected KEY=VALUE"),
    ],
)
def test_a_bad_set_names_the_key_and_what_is_allowed(item, message):
    with pytest.raises(ScenarioError, match=None) as err:
        resolve("moderate", [item])
    assert message in str(err.value)


def test_train_records_its_set_values_and_refuses_a_contradiction(invoke, tmp_path):
    result = invoke("train", "--scenario", "light", "--episodes", "2", "--set", "mappo.epochs=1", "--set",
                    "train.episodes_per_update=2", "--set", "train.eval_episodes=0", "--workers", "1", "--out",
                    tmp_path, "--name", "run")  # fmt: skip
    assert result.returncode == 0, result.stderr
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["mappo"]["epochs"] == 1 and config["train"]["episodes_per_update"] == 2
    assert config["run"]["overrides"] == [
        "mappo.epochs=1",
        "train.episodes_per_update=2",
        "train.eval_episodes=0",
    ]
    result = invoke("train", "--episodes", "2", "--set", "train.episodes=3", "--out", tmp_path)
    assert result.returncode == 2 and "--episodes 2 and --set train.episodes=3 disagree" in result.stderr
    result = invoke("evaluate", tmp_path / "run", "--set", "mappo.epochs=2")
    assert result.returncode == 2 and "settings of training" in result.stderr


# ------------------------------------------------------------------------------------------------- cells


def test_the_grid_expands_once_per_distinct_computation():
    cells = sw.expand(
        ["light", "moderate"], ["hss", "none"], [0, 1], sw.parse_grid(["shield.barrier=paper,braking"])
    )
    # 2 scenarios x (2 barriers + 1 unshielded baseline, which has no barrier) x 2 seeds
    assert len(cells) == 12 and len({c.key() for c in cells}) == 12
    assert sum(c.shield == "none" for c in cells) == 4
    names = {c.name() for c in cells}
    assert "light-hss-braking-seed1-" in " ".join(names) and all(
        "none" not in n or "hss" not in n for n in names
    )


def test_a_cell_is_named_by_its_settings_and_the_code_version(monkeypatch):
    cell = sw.Cell("moderate", "hss", 0, ("shield.barrier=braking",))
    key = cell.key()
    assert sw.Cell("moderate", "hss", 0, ("shield.barrier=braking",)).key() == key
    assert sw.Cell("moderate", "hss", 1, cell.overrides).key() != key
    assert sw.Cell("moderate", "hss", 0, ("mappo.epochs=4", *cell.overrides)).key() != key
    # the scenario default spelled out is the same computation
    assert (
        sw.Cell("moderate", "hss", 0, ("shield.barrier=paper",)).key()
        == sw.Cell("moderate", "hss", 0, ()).key()
    )
    monkeypatch.setattr(sw, "__version__", "99.0")
    assert cell.key() != key


def test_parse_grid_keeps_bracketed_lists_and_rejects_repeats():
    assert sw.parse_grid(["mappo.actor_hidden=[64,64],[128,128]"]) == {
        "mappo.actor_hidden": ["[64,64]", "[128,128]"]
    }
    with pytest.raises(sw.SweepError, match="KEY=V1,V2"):
        sw.parse_grid(["shield.barrier"])
    with pytest.raises(sw.SweepError, match="give each key once"):
        sw.parse_grid(["seed=1", "seed=2"])
    with pytest.raises(sw.SweepError, match="--seeds"):
        sw.expand(["light"], ["hss"], [0], {"train.seed": ["1", "2"]})


# ------------------------------------------------------------------------------------------------- the table


def test_ci95_is_the_value_for_identical_seeds_and_undefined_for_one():
    low, high = ci95(np.array([2.0, 2.0, 2.0]))
    assert low == high == 2.0
    low, high = ci95(np.array([1.0]))
    assert np.isnan(low) and np.isnan(high)
    low, high = ci95(np.array([1.0, 2.0, 3.0, 4.0, 5.0]))
    assert 1.0 <= low < 3.0 < high <= 5.0
    lows, highs = ci95(np.array([[1.0, 5.0], [3.0, 5.0]]), axis=0)  # one interval per column
    assert lows[1] == highs[1] == 5.0 and lows[0] < highs[0]


def test_table_i_groups_seeds_and_sets_the_papers_values_beside():
    cells = pd.DataFrame(
        [{"scenario": "moderate", "method": "unsafe MARL", "paper_method": "unsafe MARL", "seed": s,
          "avg speed [m/s]": v, "crashed / 100": c, "min TH [s]": 0.1, "interventions / episode": 0.0,
          "merge rate": 1.0, "best checkpoint (episode)": 1000.0} for s, v, c in ((0, 27.0, 4.0), (1, 28.0, 6.0))]
    )  # fmt: skip
    table = table_i(cells).iloc[0]
    assert table["seeds"] == 2 and table["avg speed [m/s]"] == 27.5 and table["crashed / 100"] == 5.0
    assert 27.0 <= table["avg speed [m/s] CI low"] <= 27.5 <= table["avg speed [m/s] CI high"] <= 28.0
    assert (table["paper: avg speed [m/s]"], table["paper: crashed / 100"]) == PAPER_VALUES[
        ("moderate", "unsafe MARL")
    ]


def test_table_i_differences_each_method_to_unsafe_marl_and_shows_the_last_checkpoint():
    def row(method, seed, speed, crashes, last_speed):
        return {"scenario": "light", "method": method, "paper_method": method.split(" (")[0], "seed": seed,
                "avg speed [m/s]": speed, "crashed / 100": crashes, "min TH [s]": 0.5,
                "interventions / episode": 1.0, "merge rate": 1.0, "best checkpoint (episode)": 400.0,
                "last: avg speed [m/s]": last_speed, "last: crashed / 100": 0.0}  # fmt: skip

    cells = pd.DataFrame(
        [row("unsafe MARL", s, 28.0 + s, 5.0 + s, 28.0) for s in range(3)]
        + [row("MARL-HSS (braking barrier)", s, 27.0 + s, 0.0, 29.0 + s) for s in range(3)]
    )
    table = table_i(cells).set_index("method")
    hss = table.loc["MARL-HSS (braking barrier)"]
    assert hss["vs unsafe: crashed / 100"] == pytest.approx(-6.0)  # 0 against 5, 6, 7
    assert hss["vs unsafe: avg speed [m/s]"] == pytest.approx(-1.0)
    # resampling each group's three seeds: the difference of speeds lies within [-3, +1], and holds -1
    assert (
        -3.0
        <= hss["vs unsafe: avg speed [m/s] CI low"]
        < -1.0
        < hss["vs unsafe: avg speed [m/s] CI high"]
        <= 1.0
    )
    assert (
        -7.0
        <= hss["vs unsafe: crashed / 100 CI low"]
        < -6.0
        < hss["vs unsafe: crashed / 100 CI high"]
        <= -5.0
    )
    assert hss["last: avg speed [m/s]"] == pytest.approx(30.0)
    assert np.isnan(table.loc["unsafe MARL", "vs unsafe: crashed / 100"])  # nothing to difference with itself


def test_the_table_of_cells_without_a_last_evaluation_shows_a_dash():
    from marl_hss_sumo.paper import table_markdown

    cells = pd.DataFrame(
        [{"scenario": "light", "method": "unsafe MARL", "paper_method": "unsafe MARL", "seed": 0,
          "avg speed [m/s]": 27.0, "crashed / 100": 4.0, "min TH [s]": 0.1, "interventions / episode": 0.0,
          "merge rate": 1.0, "best checkpoint (episode)": 1000.0, "barrier": None, "train_episodes": 20000,
          "heldout_episodes": 100}]
    )  # fmt: skip
    markdown = table_markdown(table_i(cells), cells)
    row = next(line for line in markdown.splitlines() if line.startswith("| light"))
    assert "| unsafe MARL |" in row and "| 27.00 " in row and "| —" in row and "27.70 / 6.3" in row


# ------------------------------------------------------------------------------------------------- the pipeline


def _check_sweep(out: Path, cells: int) -> None:
    records = [json.loads(p.read_text()) for p in sorted((out / "runs").glob("*/cell.json"))]
    assert len(records) == cells and all(r["status"] == "done" for r in records)
    for record in records:
        run = out / "runs" / record["name"]
        assert (run / "evaluation" / "best" / "summary.json").is_file()
        assert record["heldout"]["episodes"] == 2 and record["settings"]["train"]["episodes"] == 4
        assert record["heldout_last"]["episodes"] == 2  # the last checkpoint, evaluated beside the best
        # portable: the checkpoint relative to the sweep directory, no host name
        assert record["heldout"]["checkpoint"] == f"runs/{record['name']}/checkpoints/best.pt"
        assert (out / record["heldout_last"]["checkpoint"]).is_file() and "host" not in record
    table = (out / "table.md").read_text()
    assert "95 % bootstrap CI" in table and "crash ends the episode for every agent" in table
    assert "| moderate   | unsafe MARL" in table and "27.32 / 5" in table
    for figure in ("fig6_reward", "fig5_min_th"):
        for scenario in ("light", "moderate"):
            for suffix in (".png", ".pdf"):
                assert (out / f"{figure}_{scenario}{suffix}").stat().st_size > 1000


@pytest.mark.e2e
@pytest.mark.sumo
def test_reproduce_paper_without_ray_runs_the_cells_here_and_says_what_to_install(tmp_path):
    blocker = tmp_path / "no-ray"
    (blocker / "ray").mkdir(parents=True)
    (blocker / "ray" / "__init__.py").write_text("raise ImportError(\"No module named 'ray'\")\n")
    env = {"PYTHONPATH": f"{blocker}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    proc = cli("sweep", "--scenarios", "light", "--seeds", "0", "--out", str(tmp_path / "x"), *TINY, env=env)
    assert (
        proc.returncode == 2 and "pip install -e '.[ray]'" in proc.stderr and "Traceback" not in proc.stderr
    )
    assert len(proc.stderr.strip().splitlines()) <= 2

    out = tmp_path / "paper"
    script = [sys.executable, str(ROOT / "scripts" / "reproduce_paper.py"), "--seeds", "0,1", "--barriers", "paper",
              "--out", str(out), "--executor", "local", *TINY]  # fmt: skip
    proc = subprocess.run(
        script, capture_output=True, text=True, timeout=1200, check=False, env={**os.environ, **env}
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    _check_sweep(out, cells=8)
    # started again: every cell is skipped, nothing is trained twice
    before = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/cell.json")}
    proc = cli("sweep", "--scenarios", "light,moderate", "--shields", "hss,none", "--seeds", "0,1", "--out",
               str(out), "--executor", "local", *TINY, env=env)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert {p: p.stat().st_mtime_ns for p in before} == before and "[done]" in proc.stdout


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.xdist_group("ray")  # one Ray cluster at a time: under `--dist loadgroup` on one worker
@pytest.mark.e2e
@pytest.mark.sumo
def test_reproduce_paper_on_a_local_ray_cluster(tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "paper"
    # one seed (4 cells): the 8-cell pipeline with its intervals is the local executor's test above
    script = [sys.executable, str(ROOT / "scripts" / "reproduce_paper.py"), "--seeds", "0", "--barriers", "paper",
              "--out", str(out), *TINY]  # fmt: skip
    proc = subprocess.run(script, capture_output=True, text=True, timeout=1200, check=False)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    _check_sweep(out, cells=4)
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["executor"] == "ray" and meta["resources"]["CPU"] >= 1


@pytest.mark.xdist_group("ray")  # one Ray cluster at a time: under `--dist loadgroup` on one worker
@pytest.mark.e2e
@pytest.mark.sumo
def test_a_sweep_joins_a_cluster_started_with_ray_start(tmp_path):
    pytest.importorskip("ray")
    ray_cli = Path(sys.executable).with_name("ray")
    port = _free_port()
    # a folder of its own (short: Ray's socket paths must fit 107 characters)
    ray_tmp = tempfile.mkdtemp(prefix="ray-", dir="/tmp")
    # one machine's cluster: its servers listen on the loopback address only (docs/reliability.md, Security)
    env = {**os.environ, "RAY_TMPDIR": ray_tmp, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
    start = [str(ray_cli), "start", "--head", f"--port={port}", "--node-ip-address=127.0.0.1", "--num-cpus=2",
             "--include-dashboard=false", "--disable-usage-stats", "--block"]  # fmt: skip
    # --block: the cluster lives with this process group, so stopping it cannot touch any other Ray on the machine
    head = subprocess.Popen(
        start, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, start_new_session=True
    )
    try:
        deadline = time.monotonic() + 180
        while subprocess.run([str(ray_cli), "status"], capture_output=True, timeout=60, check=False,
                             env=env).returncode != 0:  # fmt: skip
            assert time.monotonic() < deadline and head.poll() is None, "ray start --head did not come up"
            time.sleep(2)
        proc = cli("sweep", "--scenarios", "light", "--shields", "hss", "--seeds", "0", "--address",
                   f"127.0.0.1:{port}",
                   "--out", str(tmp_path / "sweep"), *TINY, env=env)  # fmt: skip
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
        record = json.loads(next((tmp_path / "sweep" / "runs").glob("*/cell.json")).read_text())
        assert record["status"] == "done"
        assert json.loads((tmp_path / "sweep" / "sweep.json").read_text())["resources"]["CPU"] == 2.0
    finally:
        os.killpg(head.pid, signal.SIGTERM)
        head.wait(90)
        shutil.rmtree(ray_tmp, ignore_errors=True)


@pytest.mark.e2e
@pytest.mark.sumo
def test_an_interrupted_sweep_keeps_the_checkpoint_and_resumes_from_it(tmp_path):
    out = tmp_path / "sweep"
    args = ["sweep", "--scenarios", "light", "--shields", "hss", "--seeds", "0", "--out", str(out), "--executor",
            "local", "--set", "train.episodes=100", "--set", "train.episodes_per_update=2", "--set",
            "train.eval_every=100", "--set", "train.eval_episodes=1", "--heldout", "1", "--cpus-per-cell", "1"]  # fmt: skip
    # SIGINT as on Ctrl-C even when pytest was started with it ignored (a shell's background job is): Python keeps
    # an ignored SIGINT, and the sweep would never see it
    sweep = subprocess.Popen([*CLI, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip

    from marl_hss_sumo.marl.checkpoints import load_checkpoint  # here: torch only for this test

    def episodes_done() -> int:  # of the cell's last checkpoint; 0 before there is one (last.pt at episode 0)
        checkpoint = next(out.glob("runs/*/checkpoints/last.pt"), None)
        return 0 if checkpoint is None else int(load_checkpoint(checkpoint)["episodes_done"])

    # interrupted after a real update (2 episodes each), not at the episode-0 checkpoint
    deadline = time.monotonic() + 300
    while episodes_done() == 0:
        assert sweep.poll() is None, sweep.communicate()
        assert time.monotonic() < deadline, "no checkpoint after an update in 300 s"
        time.sleep(0.5)
    sweep.send_signal(signal.SIGINT)
    _, stderr = sweep.communicate(timeout=180)
    assert sweep.returncode == 130 and "run the same command again to continue" in stderr
    run = next(out.glob("runs/*"))
    assert not (run / "cell.json").exists() and (run / "checkpoints" / "last.pt").is_file()
    kept = episodes_done()
    assert 0 < kept < 100 and kept % 2 == 0  # whole updates, the training unfinished
    # nothing of the cell is left running
    assert str(out) not in subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout
    proc = cli(*args)
    assert proc.returncode == 0, proc.stderr
    record = json.loads((run / "cell.json").read_text())
    assert record["resumed"] and record["status"] == "done"
    # the second session resumed from the kept checkpoint, and the log shows it ...
    assert [r["episodes_done"] for r in json.loads((run / "manifest.json").read_text())["resumes"]] == [kept]
    assert f"train --resume {run}" in (out / sw.LOGS / f"{run.name}.log").read_text()
    # ... so every episode was logged once: those before the checkpoint kept, those after it played again
    episodes = pd.read_csv(run / "metrics" / "episodes.csv")["episode"]
    assert sorted(episodes) == list(range(100)) and episodes_done() == 100
