"""The README's main command, timed end to end: wall time, where it went, and the memory of the whole process tree.

    python scripts/bench.py main-command [--out DIR] [-- extra train arguments, e.g. --episodes 2000]

Runs ``marl-hss-sumo train --scenario moderate`` (the defaults: 20,000 episodes, evaluations, 2 workers on this
machine) as a subprocess, exactly as a user types it, and samples the resident memory of the command and all its
descendants (trainer + rollout workers) every second. Reports the wall time, the run's own split into rollouts,
updates and evaluations (its ``perf/*`` TensorBoard scalars), and the total RSS at 10 % of the episodes against the
peak after it (the target: within 10 %). The memory samples go to ``RUN/rss.csv`` (seconds, MB, episodes done).
"""

from __future__ import annotations

import csv
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from benchlib.runs import PERF_TAGS, perf_split, tree_rss_mb


def run_dir_in(out: Path) -> Path | None:
    """The run directory `train --out OUT` made (``OUT/<scenario>-<shield>-seed<s>-<time>``)."""
    runs = sorted(out.glob("*/config.json"))
    return runs[-1].parent if runs else None


def episodes_done(out: Path) -> int:
    """Training episodes logged so far (``metrics/episodes.csv`` rows)."""
    run = run_dir_in(out)
    try:
        with (run / "metrics" / "episodes.csv").open("rb") as f:  # type: ignore[operator]
            return max(0, sum(1 for _ in f) - 1)
    except (FileNotFoundError, TypeError):
        return 0


def run(out: Path | None = None, train_args: Sequence[str] = ()) -> int:
    """``out``: `train --out` (default: a temporary folder, removed); ``train_args``: extra arguments of `train`."""
    keep = out is not None
    out = out or Path(tempfile.mkdtemp(prefix="bench-main-"))
    exe = Path(sys.executable).with_name("marl-hss-sumo")
    cmd = [str(exe), "train", "--scenario", "moderate", "--out", str(out), *train_args]
    print("$", " ".join(cmd), flush=True)
    samples: list[tuple[float, float, int]] = []
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL)
    while proc.poll() is None:
        samples.append((time.perf_counter() - start, tree_rss_mb(proc.pid), episodes_done(out)))
        time.sleep(1.0)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        print(f"train exited with {proc.returncode}", file=sys.stderr)
        return proc.returncode
    total, run = episodes_done(out), run_dir_in(out)
    split = perf_split(run)
    print(f"wall {wall:.1f} s for {total:,} episodes")
    print("split: " + ", ".join(f"{tag.split('/')[1][:-2]} {split[tag]:.1f} s" for tag in PERF_TAGS)
          + f" (eval {split['perf/eval_s'] / wall * 100:.1f} % of the wall time)")  # fmt: skip
    early_at = total // 10
    early = [mb for _, mb, done in samples if done >= early_at]
    if early:
        peak = max(early)
        print(f"memory (command + workers): {early[0]:.0f} MB at episode {early_at:,}, peak {peak:.0f} MB after "
              f"it ({(peak / early[0] - 1) * 100:+.1f} %), peak of the run {max(mb for _, mb, _ in samples):.0f} MB")  # fmt: skip
    with (run / "rss.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["seconds", "rss_mb", "episodes_done"])
        writer.writerows((f"{s:.1f}", f"{mb:.1f}", done) for s, mb, done in samples)
    if not keep:
        shutil.rmtree(out, ignore_errors=True)
    return 0
