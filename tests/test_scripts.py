"""Every script runs on a tiny input (a script nobody runs is broken)."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.e2e
@pytest.mark.sumo
def test_sweep_braking_eta_on_a_tiny_input():
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "sweep_braking_eta.py"), "--etas", "1.0", "--episodes", "1",
         "--policies", "adversarial", "--rollouts", "10", "--steps", "20", "--workers", "1"],
        capture_output=True, text=True, check=False, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    rows = [
        line
        for line in proc.stdout.splitlines()
        if line.startswith("| braking") or line.startswith("| paper")
    ]
    assert len(rows) == 2 and "0.576 s" in rows[1]  # the braking barrier at eta 1: the paper's efficiency


@pytest.mark.e2e
@pytest.mark.sumo
def test_policy_comfort_on_a_tiny_run(tmp_path):
    import json

    train = [sys.executable, "-m", "marl_hss_sumo.cli", "train", "--scenario", "light", "--episodes", "20",
             "--eval-every", "20", "--eval-episodes", "1", "--workers", "1", "--out", str(tmp_path), "--name", "run"]  # fmt: skip
    assert subprocess.run(train, capture_output=True, text=True, timeout=300).returncode == 0
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "policy_comfort.py"), str(tmp_path / "run"), "--episodes", "2"],
        capture_output=True, text=True, check=False, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert (
        report["episodes"] == 2 and -12.5 - 1e-9 <= report["max_decel"] <= 0.0 and report["rms_jerk"] >= 0.0
    )


@pytest.mark.e2e
@pytest.mark.sumo
def test_readme_gifs_on_a_tiny_input(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "readme_gifs.py"), "--out", str(tmp_path), "--steps", "3"],
        capture_output=True, text=True, check=False, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    gifs = ("shielded_merge.gif", "unsafe_crash.gif", "mixed_merge.gif")
    assert {p.name for p in tmp_path.glob("*.gif")} == set(gifs)
    from PIL import Image

    # moderate's policy step is 3 SUMO steps of 0.067 s: 4.975 frames per second, 201 ms a frame (GIFs keep 10 ms)
    frame_s, hold = 3 * 0.067, 4
    for name in gifs:
        # every episode outlasts 3 policy steps: 4 frames, one a policy step and the first, then the last held
        assert f"{name}: {4 + hold} frames (3 policy steps + 1, the last held {hold} more)" in proc.stdout
        with Image.open(tmp_path / name) as gif:
            durations = []
            for k in range(gif.n_frames):  # Pillow merges the held copies into the last frame's duration
                gif.seek(k)
                durations.append(gif.info["duration"] / 1000)
        assert len(durations) == 4, durations  # every policy step moved the cars: no two frames alike
        assert durations[:3] == pytest.approx([frame_s] * 3, abs=0.011)
        assert durations[3] == pytest.approx((1 + hold) * frame_s, abs=0.011)  # held for a second


@pytest.mark.e2e
@pytest.mark.sumo
def test_trajectory_digest_compares_streams(tmp_path):
    # the path that running processes and other commands name: it runs scripts/dev/trajectory_digest.py
    script = [sys.executable, str(ROOT / "scripts" / "trajectory_digest.py"), "--episodes", "1"]
    first = subprocess.run(
        [*script, "--out", str(tmp_path / "d.json")], capture_output=True, text=True, timeout=300
    )
    assert first.returncode == 0, first.stderr
    again = subprocess.run(
        [*script, "--compare", str(tmp_path / "d.json")], capture_output=True, text=True, timeout=300
    )
    assert again.returncode == 0 and "differ: none" in again.stderr  # the same code: the same trajectories


@pytest.mark.e2e
@pytest.mark.sumo
def test_bench_against_times_two_trees():
    def worktrees() -> set[str]:
        listed = subprocess.run(["git", "-C", str(ROOT), "worktree", "list", "--porcelain"], capture_output=True,
                                text=True, check=True).stdout  # fmt: skip
        return {line.split(" ", 1)[1] for line in listed.splitlines() if line.startswith("worktree ")}

    in_checkout = set(ROOT.glob(".bench-*"))
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "bench.py"), "against", "HEAD", "--rounds", "1", "--episodes", "1",
         "--repeats", "1"],
        capture_output=True, text=True, check=False, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    rows = [line.split("|")[1:-1] for line in proc.stdout.splitlines() if line.startswith("| 1 |")]
    assert [row[1].strip() for row in rows] == ["hss", "none"], proc.stdout
    for _, shield, mine, theirs, ratio in rows:
        # this / REV is the quotient of the two timings, as printed to 0.1 µs (so within their rounding)
        mine, theirs, ratio = float(mine), float(theirs), float(ratio)
        assert (mine - 0.05) / (theirs + 0.05) - 5e-4 <= ratio <= (mine + 0.05) / (theirs - 0.05) + 5e-4
        # one round: the summary's range is that round's ratio
        assert f"{shield.strip()}: this tree / HEAD = {ratio:.3f} … {ratio:.3f} over 1 rounds" in proc.stdout
    # REV's worktree was in a temporary folder, not in the checkout, and is gone from the disk and git's list
    tree = Path(re.search(r"checked out in (\S+), removed afterwards", proc.stderr)[1])
    assert not tree.is_relative_to(ROOT) and not tree.exists() and set(ROOT.glob(".bench-*")) == in_checkout
    assert str(tree) not in worktrees()


def _numbers(line: str) -> list[float]:
    return [float(n.replace(",", "")) for n in re.findall(r"-?\d[\d,]*\.?\d*", line)]


def _line(out: str, pattern: str) -> re.Match:
    match = re.search(pattern, out, re.M)
    assert match, f"no line matching {pattern!r} in:\n{out[-3000:]}"
    return match


def _check_bench_env(out: str) -> None:
    rows = {line[1]: _numbers(line[50:]) for line in out.splitlines() if re.match(r"\([abc]\) ", line)}
    assert set(rows) == {"a", "b", "c"}, out
    # steps/ep: bare SUMO replays the commands of the shielded episode (c), step for step
    assert rows["a"][5] == rows["c"][5] > 0, out


def _check_bench_shield(out: str) -> None:
    rows = [line for line in out.splitlines() if re.match(r"(paper|braking) +\d+ ", line)]
    assert len(rows) == 2 * 2 * 5, out  # both barriers, both sizes, the five methods


def _check_bench_sim(out: str) -> None:
    _line(out, r"8 CAVs, 1 episodes$")
    step_us = float(_line(out, r"^sim step +median +([\d.]+) µs")[1])
    steps_per_s = float(_line(out, r"^sim steps/s \(median\): ([\d,]+)$")[1].replace(",", ""))
    # the median step, inverted: the step is printed to 0.05 µs, which moves its inverse by up to 1e6·0.05/step²,
    # and the inverse is printed to the nearest integer
    tolerance = 1e6 * 0.05 / step_us**2 + 0.5
    assert abs(steps_per_s - 1e6 / step_us) <= tolerance, out


def _check_bench_train(out: str) -> None:
    labels = [
        line.split("|")[1].strip()
        for line in out.splitlines()
        if re.match(r"\| (2, 1|closed_form|cvxpy) \|", line)
    ]
    assert labels == ["2, 1", "closed_form", "cvxpy"], out
    _line(out, r"^memory \(1 workers, trainer \+ workers\): .* MB at 4 \(")  # the memory run trained its 4


def _check_bench_floor(out: str) -> None:
    bare_us = float(_line(out, r"^\| bare SUMO \| ([\d.]+) µs per SUMO step \|")[1])
    schedule = _line(out, r"^the schedule: ([\d,]+) episodes × (\d+) SUMO steps = .* on (\d+) cores:$")
    episodes, steps, cores = (int(g.replace(",", "")) for g in schedule.groups())
    sumo_s = float(_line(out, r"^  SUMO alone +(\d+) s")[1])
    updates_s = float(_line(out, r"^  updates alone +(\d+) s")[1])
    floor_s = float(_line(out, r"^  floor \(SUMO \+ updates\) +(\d+) s")[1])
    assert abs(sumo_s - episodes * steps * bare_us / 1e6 / cores) <= 1, (
        out
    )  # the schedule's steps at bare cost
    assert abs(floor_s - (sumo_s + updates_s)) <= 1, out


def _check_bench_main_command(out: str) -> None:
    wall = float(_line(out, r"^wall ([\d.]+) s for 4 episodes$")[1])  # the run's own count of its episodes
    split = _numbers(_line(out, r"^split: .*$")[0])
    assert sum(split[:3]) <= wall, out  # rollouts, updates and evaluations within the command's wall time


def _check_trajectory_digest(out: str) -> None:
    streams = json.loads(out)
    assert len(streams) == 5, list(streams)  # the script's five streams, each with its four digests
    assert all(set(d) == {"observations", "rewards", "shield", "trajectory"} for d in streams.values())


def _check_update_determinism(out: str) -> None:
    _line(out, r"^torch threads 1: 1 distinct weight digest\(s\) over 2 processes \([0-9a-f]+: 2\)")


def _check_bench_mixed(out: str) -> None:
    from marl_hss_sumo.scenario import draw_spawns, load_scenario

    rows = {
        r[0]: r[1:] for r in (_numbers(line) for line in out.splitlines() if re.match(r"\| 0(\.5)? \|", line))
    }
    assert set(rows) == {0.0, 0.5}, out
    # the same seeds 0, 1 draw the same cars at every share; at 0.5 half of them (ties to even) are human
    traffic = load_scenario("moderate", ["traffic.hdv.share=0.5"]).traffic
    hdvs = [sum(s.kind == "hdv" for s in draw_spawns(traffic, seed)) for seed in (0, 1)]
    assert rows[0.5][1] == pytest.approx(sum(hdvs) / 2) and rows[0.0][1] == 0, out
    assert rows[0.5][0] + rows[0.5][1] == pytest.approx(rows[0.0][0]), out
    assert rows[0.0][4] == rows[0.0][6] == 1.0, out  # the base's ratios to itself


def _check_bench_actor(out: str) -> None:
    _line(out, r"^\| NumpyActor, row by row \(compiled\) \| [\d.]+ \| [\d.]+ \| yes \|$")  # a time per size
    assert float(_line(out, r"^largest difference between the two: (\S+) ")[1]) < 1e-5, out  # the same actor


def _check_copies_independence(out: str) -> None:
    from marl_hss_sumo.scenario import draw_spawns, load_scenario

    traffic = load_scenario("moderate").traffic
    rows = [line.split("|")[1:-1] for line in out.splitlines() if re.match(r"\| \d+ \| \d+ \| \d+ \|", line)]
    # each copy held its seed's cars (as drawn), and every quantity was identical to that seed alone
    assert [(int(r[0]), int(r[1]), int(r[2])) for r in rows] == [
        (i, i, len(draw_spawns(traffic, i))) for i in (0, 1)
    ]
    assert all(cell.strip() == "identical" for row in rows for cell in row[4:]), out


TINY = {  # every other script (under scripts/) and benchmark on a tiny input: (arguments, a check of its output)
    "bench.py env": (["--repeats", "1", "--episodes", "1", "--no-cvxpy", "--no-breakdown"], _check_bench_env),
    "bench.py shield": (["--repeats", "3", "--sizes", "1", "8"], _check_bench_shield),
    "bench.py sim": (["--episodes", "1", "--steps", "20"], _check_bench_sim),
    "bench.py train": (["--episodes", "4", "--workers", "1", "--cavs", "2", "--solvers", "closed_form", "cvxpy",
                        "--rss-episodes", "4"], _check_bench_train),
    "bench.py floor": (["--episodes", "2", "--rounds", "1", "--copies", "2"], _check_bench_floor),
    "bench.py main-command": (["--", "--episodes", "4", "--workers", "1"], _check_bench_main_command),
    "dev/trajectory_digest.py": (["--episodes", "1", "--set", "simulation.lateral_resolution=3.2"],
                                 _check_trajectory_digest),
    "dev/check_update_determinism.py": (["--processes", "2", "--threads", "1", "--updates", "1"],
                                        _check_update_determinism),
    "bench.py actor": (["--rows", "1", "8", "--repeats", "10"], _check_bench_actor),
    "bench.py mixed": (["--shares", "0", "0.5", "--rounds", "1", "--episodes", "2"], _check_bench_mixed),
    "dev/check_copies_independence.py": (["--copies", "2", "--stagger", "7"], _check_copies_independence),
}  # fmt: skip


@pytest.mark.e2e
@pytest.mark.sumo
@pytest.mark.parametrize("script", sorted(TINY))
def test_every_script_runs_on_a_tiny_input(script, tmp_path):
    arguments, check = TINY[script]
    path, *command = script.split()
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / path), *command, *arguments], capture_output=True,
                          text=True, check=False, timeout=600, cwd=tmp_path)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    check(proc.stdout)


@pytest.mark.e2e
@pytest.mark.sumo
def test_learning_check_on_a_tiny_run(tmp_path):
    script = ROOT / "scripts" / "learning_check.py"
    proc = subprocess.run([sys.executable, str(script), "--episodes", "4", "--workers", "1", "--out", str(tmp_path)],
                          capture_output=True, text=True, check=False, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    # 4 training episodes: one evaluation, at the end (every 200 episodes by default), of the default 20 episodes
    assert summary["training_episodes"] == 4 and [point["episode"] for point in summary["curve"]] == [4]
    # the random policy played the evaluations' own seeds (the run's manifest lists them), its summary theirs
    seeds = json.loads((tmp_path / "run" / "manifest.json").read_text())["seeds"]["eval_env_seeds"]
    baseline = pd.read_csv(tmp_path / "random_policy.csv")
    assert len(seeds) == 20 and list(baseline["env_seed"]) == seeds
    assert summary["random_policy_reward_mean"] == pytest.approx(baseline["reward"].mean())
    assert summary["random_policy_crashed_episodes"] == int((baseline["crashed"] > 0).sum())


@pytest.mark.e2e
@pytest.mark.sumo
def test_compare_shield_on_a_tiny_schedule(tmp_path):
    # scripts/reproduce_paper.py runs in tests/test_sweep.py (the whole sweep pipeline, with Ray and without)
    # scripts/compare_benchmarl.py runs in tests/test_examples.py (it needs the benchmarl extra)
    compare = [
        "bash",
        str(ROOT / "scripts" / "compare_shield.sh"),
        "light",
        "2",
        str(tmp_path / "compare"),
        "2",
    ]
    path = f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"  # the script calls `python`
    proc = subprocess.run(
        compare, capture_output=True, text=True, check=False, timeout=900, env={**os.environ, "PATH": path}
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = tmp_path / "compare"
    assert (out / "training_light.png").is_file()
    for shield in ("hss", "none"):  # each best checkpoint (the only one: episode 2) on the 100 held-out seeds
        heldout = json.loads((out / f"eval-{shield}.json").read_text())
        assert (heldout["episodes"], heldout["checkpoint_episode"]) == (100, 2), heldout
    # the split from TensorBoard: rollouts + updates are the training time the run's log records (rounded to 0.1 s)
    split = {k: float(v) for k, v in re.findall(r"^perf/(\w+)_s: ([0-9.]+) s$", proc.stdout, re.M)}
    trained_s = pd.read_csv(out / "light-hss" / "metrics" / "episodes.csv")["time_s"].iloc[-1]
    assert set(split) == {"rollout", "update", "eval"} and split["eval"] > 0, proc.stdout
    assert split["rollout"] + split["update"] == pytest.approx(trained_s, abs=0.11)


@pytest.mark.e2e
@pytest.mark.sumo
def test_bench_copies_on_a_tiny_input():
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "bench.py"), "copies", "--copies", "1,2", "--cars", "2", "--steps",
         "5"],
        capture_output=True, text=True, check=False, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    rows = [line.split("|")[1:-1] for line in proc.stdout.splitlines() if line.startswith(("| 1 ", "| 2 "))]
    # the vehicles SUMO held after the last step: 2 cars on each copy of the road, none lost
    assert [(int(row[0]), int(row[1])) for row in rows] == [(1, 2), (2, 4)], proc.stdout


def _learner_run(path: Path, rewards: list[float], crashes: list[int], heldout: dict) -> Path:
    """A run directory as compare_learners reads it: intermediate evaluations every 100 episodes, and the
    held-out evaluation of the best checkpoint."""
    (path / "metrics").mkdir(parents=True)
    pd.DataFrame({"episode": [100 * (k + 1) for k in range(len(rewards))], "reward_mean": rewards,
                  "crash_count": crashes}).to_csv(path / "metrics" / "evaluations.csv", index=False)  # fmt: skip
    (path / "evaluation" / "best").mkdir(parents=True)
    summary = {"checkpoint_episode": 800, "crash_count": 0, "episodes": 100, "min_time_headway_min": 0.42,
               "reward_mean": 70.0, "reward_se": 2.0, "shield_interventions_mean": 200.0, **heldout}  # fmt: skip
    (path / "evaluation" / "best" / "summary.json").write_text(json.dumps(summary))
    return path


def test_compare_learners_on_runs_whose_answer_is_known(tmp_path, capsys):
    # in this process (its main takes argv): no interpreter and pandas to start
    spec = importlib.util.spec_from_file_location(
        "compare_learners", ROOT / "scripts" / "compare_learners.py"
    )
    compare_learners = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(compare_learners)
    # 10 evaluations (episodes 100 ... 1,000) with rewards 1 ... 10: five spans of 200 episodes, means 1.5 ... 9.5
    rewards = [float(r) for r in range(1, 11)]
    a0 = _learner_run(
        tmp_path / "a0", rewards, [0, 1, 0, 2] + [0] * 6, {"avg_speed_mean": 27.0, "crash_count": 1}
    )
    a1 = _learner_run(tmp_path / "a1", rewards, [0] * 10, {"avg_speed_mean": 27.6})
    b0 = _learner_run(tmp_path / "b0", rewards, [0] * 10, {"avg_speed_mean": 26.6})
    b1 = _learner_run(tmp_path / "b1", rewards, [0] * 10, {"avg_speed_mean": 27.4, "crash_count": 2})
    compare_learners.main(["--group", "a", str(a0), str(a1), "--group", "b", str(b0), str(b1)])
    lines = capsys.readouterr().out.splitlines()
    assert (
        "| a, a0 | 1.5 / 3.5 / 5.5 / 7.5 / 9.5 | 3 | 800 | 1/100 | 27.00 | 0.420 | 70.0 ± 2.0 | 200 |"
        in lines
    )
    # means 27.3 and 27.0; the standard error sqrt(0.6²/2/2 + 0.8²/2/2) = 0.5 (each group's variance: d²/2)
    assert "| avg speed [m/s] | 27.30 (27.00–27.60) | 27.00 (26.60–27.40) | +0.30 ± 0.50 (+0.6 SE) |" in lines
    assert "| reward | 70.0 (70.0–70.0) | 70.0 (70.0–70.0) | +0.0 ± 0.0 (no spread) |" in lines  # all alike
    assert "| held-out crashes, all runs | 1 | 2 | |" in lines
    # without --group: the committed runs behind docs/results.md, four seeds of each learner, all readable
    compare_learners.main([])
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith(("| 5 × 2", "| 1 × 10"))]
    assert len(rows) == 8, rows
    # a run directory without its held-out evaluation: a message saying what to run (SystemExit prints it, no
    # traceback)
    (tmp_path / "run" / "metrics").mkdir(parents=True)
    (tmp_path / "run" / "metrics" / "evaluations.csv").write_text(
        "episode,reward_mean,crash_count\n200,1.0,0\n"
    )
    run = str(tmp_path / "run")
    with pytest.raises(SystemExit, match=r"summary\.json is missing; .*`marl-hss-sumo evaluate RUN`"):
        compare_learners.main(["--group", "a", run, run, "--group", "b", run, run])


def test_profile_shares_counts_each_frame_once_per_stack_within_the_frame(tmp_path):
    raw = tmp_path / "raw.txt"
    raw.write_text(
        "<module> (a.py:1);step (libsumo.so);simulationStep (libsumo.so);change (libsumo.so) 3\n"
        "<module> (a.py:1);step (libsumo.so);simulationStep (libsumo.so);f (x);f (x) 1\n"
        "<module> (a.py:1);other (a.py:9) 6\n"
    )
    script = [sys.executable, str(ROOT / "scripts" / "dev" / "profile_shares.py"), str(raw)]
    proc = subprocess.run(script, capture_output=True, text=True, check=False, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "4 samples through 'simulationStep'" in proc.stdout
    assert " 75.0 %  change" in proc.stdout and " 25.0 %  f" in proc.stdout and "other" not in proc.stdout
    proc = subprocess.run(
        [*script, "--within", "nowhere"], capture_output=True, text=True, check=False, timeout=60
    )
    assert proc.returncode != 0 and "no sample" in proc.stderr


@pytest.mark.e2e
@pytest.mark.sumo
def test_transfer_table_on_a_tiny_run(tiny_run_copy, tmp_path):
    out = tmp_path / "transfer"
    command = [sys.executable, str(ROOT / "scripts" / "transfer_table.py"), str(tiny_run_copy), "--out", str(out),
               "--traffic", "light", "dense", "--episodes", "2", "--workers", "1"]  # fmt: skip
    proc = subprocess.run(command, capture_output=True, text=True, check=False, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    table = pd.read_csv(out / "table.csv")
    # a paper-barrier run: both barriers on both traffics, the barrier set in every command
    assert sorted(zip(table["eval_barrier"], table["traffic"], strict=True)) == [
        ("braking", "dense"), ("braking", "light"), ("paper", "dense"), ("paper", "light")
    ]  # fmt: skip
    assert all(
        f"shield.barrier={b}" in c for b, c in zip(table["eval_barrier"], table["command"], strict=True)
    )
    assert (table.loc[table["traffic"] == "dense", "cavs"] >= 10).all() and (table["episodes"] == 2).all()
    assert "| light, paper | braking | 0 |" in (out / "table.md").read_text()
    # run again: every cell is in table.csv already, nothing is evaluated
    again = subprocess.run(command, capture_output=True, text=True, check=False, timeout=600)
    assert again.returncode == 0 and again.stdout == "", again.stderr[-3000:]
