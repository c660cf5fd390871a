"""Reproduce the paper's table and figures: 3 seeds × {light, moderate} × {MARL-HSS, unsafe MARL} = 12 runs.

    python scripts/reproduce_paper.py [--episodes 20000] [--seeds 0 1 2] [--workers N] [--out runs/paper]

Each run trains with all worker processes, then its best checkpoint is evaluated on the 100 held-out seeds.
Runs that already finished are skipped (an interrupted one is resumed), so the script can be re-run after a stop.
Writes OUT/table.csv + table.md (mean ± s.e. over seeds: average speed, crashed episodes out of 100, minimum time
headway, shield interventions) and OUT/training_{light,moderate}.png (evaluation reward and minimum time headway
during training).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd

CLI = [sys.executable, "-m", "marl_hss_sumo.cli"]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=20_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--out", type=Path, default=Path("runs/paper"))
    args = parser.parse_args()
    rows = []
    for scenario in ("light", "moderate"):
        for shield in ("hss", "none"):
            for seed in args.seeds:
                name = f"{scenario}-{shield}-seed{seed}"
                run_dir = args.out / name
                if not (run_dir / "checkpoints" / "last.pt").exists():
                    subprocess.run([*CLI, "train", "--scenario", scenario, "--shield", shield, "--seed", str(seed),
                                    "--episodes", str(args.episodes), "--workers", str(args.workers),
                                    "--out", str(args.out), "--name", name], check=True)  # fmt: skip
                else:
                    subprocess.run([*CLI, "train", "--resume", str(run_dir), "--workers", str(args.workers),
                                    "--episodes", str(args.episodes)], check=True)  # fmt: skip
                summary_file = run_dir / "evaluation" / "best" / "summary.json"
                trained = len(pd.read_csv(run_dir / "metrics" / "episodes.csv"))
                stale = (
                    not summary_file.exists()
                    or json.loads(summary_file.read_text()).get("trained") != trained
                )
                if stale:  # evaluate the final best checkpoint, not one of an earlier, shorter schedule
                    subprocess.run([*CLI, "evaluate", str(run_dir), "--workers", str(args.workers), "--fcd", "3"],
                                   check=True)  # fmt: skip
                    summary = json.loads(summary_file.read_text())
                    summary_file.write_text(json.dumps({**summary, "trained": trained}, indent=2))
                summary = json.loads(summary_file.read_text())
                rows.append({"scenario": scenario, "method": "MARL-HSS" if shield == "hss" else "unsafe MARL",
                             "seed": seed, **summary})  # fmt: skip
    frame = pd.DataFrame(rows)
    frame.to_csv(args.out / "runs.csv", index=False)
    columns = [
        "avg_speed_mean",
        "crash_count",
        "min_time_headway_min",
        "shield_interventions_mean",
        "merge_rate_mean",
    ]
    grouped = frame.groupby(["scenario", "method"])[columns]
    table = grouped.mean().round(3).astype(str) + " ± " + grouped.sem().round(3).astype(str)
    table.to_csv(args.out / "table.csv")
    (args.out / "table.md").write_text(
        table.to_markdown() if hasattr(table, "to_markdown") else table.to_string()
    )
    print(table.to_string())
    for scenario in ("light", "moderate"):
        runs = sorted(str(p) for p in args.out.glob(f"{scenario}-*-seed*"))
        subprocess.run([*CLI, "plot", *runs, "--out", str(args.out / f"training_{scenario}.png")], check=True)


if __name__ == "__main__":
    main()
