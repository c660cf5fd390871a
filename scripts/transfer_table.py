"""A trained policy on other traffic: evaluate checkpoints on light, moderate, dense, fast and tight traffic.

Each run's best checkpoint is evaluated with ``marl-hss-sumo evaluate RUN --scenario ... --set ...`` on the
100 held-out seeds (only the actor plays, so the agent count, density and spawn grid may differ from the
training's). The barrier is set in every cell, since --scenario brings the named scenario's own; a run trained
with the paper's barrier is also evaluated with the braking barrier swapped in.

    python scripts/transfer_table.py RUN [RUN ...] --out docs/results/transfer --workers 1

Writes OUT/table.csv and OUT/table.md after every cell; cells already in OUT/table.csv are skipped, so running it
again continues (and adds runs). Evaluations land in each RUN/evaluation/: give copies of runs you must not write
into.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from pathlib import Path

import pandas as pd

TIGHT_MAIN = "[10,45,80,115,150,185]"  # 35 m grids, the default grids' first points and six points each
TIGHT_RAMP = "[5,40,75,110,145,180]"
TRAFFIC: dict[str, tuple[str, list[str]]] = {
    "light": ("light", []),
    "moderate": ("moderate", []),
    "dense": ("moderate", ["traffic.cav_count_draws=[[5,6],[5,6]]"]),
    "fast": ("moderate", ["traffic.initial_speed=[28,30]"]),
    "tight": ("moderate", [f"traffic.main_spawn_x={TIGHT_MAIN}", f"traffic.ramp_spawn_x={TIGHT_RAMP}"]),
}
COLUMNS = [
    "policy", "trained_on", "trained_barrier", "eval_barrier", "traffic", "episodes", "cavs", "avg_speed",
    "crashed_per_100", "min_th", "min_th_episode", "min_th_seed", "mean_min_th", "merge_rate", "infeasible_qps",
    "interventions", "command",
]  # fmt: skip


def run_config(run: Path) -> dict:
    return json.loads((run / "config.json").read_text())["run"]


def evaluate(run: Path, traffic: str, barrier: str, episodes: int, workers: int) -> dict:
    """One cell: RUN's best checkpoint on TRAFFIC with BARRIER. The barrier is always set: --scenario replaces
    the run's scenario, barrier included, by the named one."""
    scenario, sets = TRAFFIC[traffic]
    sets = [*sets, f"shield.barrier={barrier}"]
    args = [
        "evaluate",
        str(run),
        "--scenario",
        scenario,
        "--episodes",
        str(episodes),
        "--workers",
        str(workers),
    ]
    args += ["--fcd", "0", "--json"]
    for item in sets:
        args += ["--set", item]

    def folders() -> list[Path]:
        return [
            p.parent
            for p in (run / "evaluation").glob("best-on-*/summary.json")
            if (s := json.loads(p.read_text())).get("scenario") == scenario
            and s.get("set") == sets
            and s.get("episodes") == episodes
        ]

    if not folders():  # an evaluation of this cell already in the run is reused
        done = subprocess.run(
            [sys.executable, "-m", "marl_hss_sumo.cli", *args], capture_output=True, text=True, check=False
        )
        if done.returncode != 0:
            raise SystemExit(f"{run.name} on {traffic}: evaluate failed\n{done.stderr[-2000:]}")
    folder = max(folders(), key=lambda p: (p / "summary.json").stat().st_mtime)
    summary = json.loads((folder / "summary.json").read_text())
    frame = pd.read_csv(folder / "episodes.csv")
    worst = frame.loc[frame["min_time_headway"].idxmin()]
    cfg = run_config(run)
    quoted = " ".join(f"'{a}'" if "[" in a else a for a in args if a != "--json")
    return {
        "policy": run.name,
        "trained_on": cfg["scenario"]["name"],
        "trained_barrier": cfg["scenario"]["shield"]["barrier"],
        "eval_barrier": barrier,
        "traffic": traffic,
        "episodes": int(summary["episodes"]),
        "cavs": summary["cavs_mean"],
        "avg_speed": summary["avg_speed_mean"],
        "crashed_per_100": 100 * summary["crashed_mean"],
        "min_th": summary["min_time_headway_min"],
        "min_th_episode": int(worst["eval_episode"]),
        "min_th_seed": int(worst["env_seed"]),
        "mean_min_th": summary["min_time_headway_mean"],
        "merge_rate": summary["merge_rate_mean"],
        "infeasible_qps": summary["infeasible_qps_mean"],
        "interventions": summary["shield_interventions_mean"],
        "command": f"marl-hss-sumo {quoted}",
    }


def write(rows: list[dict], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    frame = pd.DataFrame(rows, columns=COLUMNS)
    frame.to_csv(out / "table.csv", index=False)
    lines = [
        "| policy (trained on, barrier) | evaluated with | traffic | CAVs | speed [m/s] | crashed /100 | min TH [s] "
        "(episode) | mean min TH [s] | merge rate | infeasible QPs |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['trained_on']}, {r['trained_barrier']} | {r['eval_barrier']} | {r['traffic']} | {r['cavs']:.2f} "
            f"| {r['avg_speed']:.2f} | {r['crashed_per_100']:.0f} | {r['min_th']:.3f} ({r['min_th_episode']}) "
            f"| {r['mean_min_th']:.3f} | {r['merge_rate']:.3f} | {r['infeasible_qps']:.2f} |"
        )
    lines += ["", *summary_lines(frame)]
    commands = sorted({re.sub(r"evaluate \S+ ", "evaluate RUN ", r["command"]) for r in rows})
    lines += ["", "Each cell's command (RUN: a copy of the run directory):", "", "```", *commands, "```"]
    policies = sorted({r["policy"] for r in rows})
    lines += [
        "",
        f"{rows[0]['episodes'] if rows else 100} held-out episodes per cell; runs: {', '.join(policies)}.",
    ]
    (out / "table.md").write_text("\n".join(lines) + "\n")


def summary_lines(frame: pd.DataFrame) -> list[str]:
    """One row per policy and evaluation barrier: its worst cell of each metric, and its speed on each traffic."""
    traffic = [t for t in TRAFFIC if t in set(frame["traffic"])]
    lines = [
        f"| policy (trained on, barrier) | evaluated with | crashed /100 (sum) | lowest min TH [s] | speed [m/s] "
        f"{' / '.join(traffic)} | lowest merge rate | infeasible QPs / episode |",
        "|---|---|---|---|---|---|---|",
    ]
    keys = ["trained_on", "trained_barrier", "eval_barrier"]
    for (on, trained, chosen), group in frame.groupby(keys, sort=False):
        by = group.set_index("traffic")
        speeds = " / ".join(f"{by.loc[t, 'avg_speed']:.2f}" if t in by.index else "-" for t in traffic)
        th, merge = by["min_th"].idxmin(), by["merge_rate"].idxmin()
        lines.append(
            f"| {on}, {trained} | {chosen} | {by['crashed_per_100'].sum():.0f} | {by.loc[th, 'min_th']:.3f} ({th}) "
            f"| {speeds} | {by.loc[merge, 'merge_rate']:.3f} ({merge}) "
            f"| {by['infeasible_qps'].min():.2f}-{by['infeasible_qps'].max():.2f} |"
        )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "runs", nargs="+", type=Path, help="run directories (copies: evaluations are written there)"
    )
    parser.add_argument("--out", type=Path, default=Path("docs/results/transfer"))
    parser.add_argument("--traffic", nargs="+", default=list(TRAFFIC), choices=list(TRAFFIC))
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument(
        "--no-swap", action="store_true", help="skip the braking barrier on paper-barrier runs"
    )
    args = parser.parse_args()
    table = args.out / "table.csv"
    rows = pd.read_csv(table).to_dict("records") if table.exists() else []
    done = {(r["policy"], r["eval_barrier"], r["traffic"]) for r in rows}
    for run in args.runs:
        barrier = run_config(run)["scenario"]["shield"]["barrier"]
        barriers = [barrier] + (["braking"] if barrier == "paper" and not args.no_swap else [])
        for chosen in barriers:
            for traffic in args.traffic:
                if (run.name, chosen, traffic) in done:
                    continue
                row = evaluate(run, traffic, chosen, args.episodes, args.workers)
                rows.append(row)
                write(rows, args.out)
                print(
                    f"{run.name} {row['eval_barrier']} {traffic}: speed {row['avg_speed']:.2f}, crashed "
                    f"{row['crashed_per_100']:.0f}/100, min TH {row['min_th']:.3f} s",
                    flush=True,
                )


if __name__ == "__main__":
    main()
