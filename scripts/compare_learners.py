"""Two learners over training seeds: each run's row, then the means over seeds and their difference.

    python scripts/compare_learners.py [--group LABEL RUN [RUN ...]] [--group ...] [--blocks 5]

A RUN is a run directory (``RUN/metrics/evaluations.csv`` and the held-out evaluation of its best checkpoint,
``RUN/evaluation/best/summary.json``, as ``marl-hss-sumo evaluate RUN`` writes it) or a held-out JSON
(``marl-hss-sumo evaluate RUN --json``) whose intermediate evaluations lie beside it under the same name with
``heldout`` replaced by ``evaluations`` and ``.csv`` for ``.json``. Without ``--group``: the committed runs behind
docs/results.md's comparison of the default (5 epochs × 2 minibatches) and the cheaper 1 × 10 learner, seeds 0–3.

Per run: the intermediate evaluations' mean reward in ``--blocks`` equal spans of training episodes, their crashes,
the best checkpoint and the held-out results. Then, per group, the mean over seeds and its range, and the
difference first group − second with its standard error (Welch: sqrt(s1²/n1 + s2²/n2)).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
from pathlib import Path

import pandas as pd

RESULTS = Path(__file__).resolve().parent.parent / "docs" / "results" / "speed"
COMMITTED = {
    "5 × 2 (default)": [
        RESULTS / "batched" / "heldout_v030.json",
        RESULTS / "batched" / "heldout_v030_seed1.json",
        RESULTS / "learners_v030" / "heldout_5x2_seed2.json",
        RESULTS / "learners_v030" / "heldout_5x2_seed3.json",
    ],
    "1 × 10": [
        RESULTS / "batched" / "heldout_v030_1x10.json",
        RESULTS / "learners_v030" / "heldout_1x10_seed1.json",
        RESULTS / "learners_v030" / "heldout_1x10_seed2.json",
        RESULTS / "learners_v030" / "heldout_1x10_seed3.json",
    ],
}
# held-out measure -> (row label, decimals)
MEASURES = {
    "avg_speed_mean": ("avg speed [m/s]", 2),
    "min_time_headway_min": ("min TH [s]", 3),
    "reward_mean": ("reward", 1),
}


def load_run(path: Path) -> tuple[pd.DataFrame, dict]:
    """(intermediate evaluations, held-out summary) of a run directory or of a held-out JSON with its CSV beside it."""
    if path.is_dir():
        evaluations, heldout = (
            path / "metrics" / "evaluations.csv",
            path / "evaluation" / "best" / "summary.json",
        )
    else:
        evaluations, heldout = (
            path.with_name(path.name.replace("heldout", "evaluations")).with_suffix(".csv"),
            path,
        )
    for needed in (evaluations, heldout):
        if not needed.is_file():
            raise SystemExit(
                f"compare_learners: {needed} is missing; give a run directory evaluated with "
                "`marl-hss-sumo evaluate RUN`, or a held-out JSON with its evaluations CSV beside it"
            )
    return pd.read_csv(evaluations), json.loads(heldout.read_text())


def run_row(label: str, path: Path, evaluations: pd.DataFrame, heldout: dict, blocks: int) -> str:
    span = int(evaluations["episode"].max()) / blocks
    means = [
        evaluations[(evaluations["episode"] > k * span) & (evaluations["episode"] <= (k + 1) * span)][
            "reward_mean"
        ].mean()
        for k in range(blocks)
    ]
    return (
        f"| {label}, {path.name} | {' / '.join(f'{m:.1f}' for m in means)} | {int(evaluations['crash_count'].sum())} "
        f"| {int(heldout['checkpoint_episode']):,} | {int(heldout['crash_count'])}/{int(heldout['episodes'])} "
        f"| {heldout['avg_speed_mean']:.2f} | {heldout['min_time_headway_min']:.3f} "
        f"| {heldout['reward_mean']:.1f} ± {heldout['reward_se']:.1f} | {heldout['shield_interventions_mean']:.0f} |"
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--group", nargs="+", action="append", metavar=("LABEL", "RUN"),
                        help="a learner's label and its runs (give two groups); default: the committed runs")  # fmt: skip
    parser.add_argument(
        "--blocks", type=int, default=5, help="spans of training episodes for the reward means"
    )
    args = parser.parse_args(argv)
    groups = {g[0]: [Path(p) for p in g[1:]] for g in args.group} if args.group else COMMITTED
    if len(groups) != 2 or any(len(runs) < 2 for runs in groups.values()):
        parser.error(
            "give two --group LABEL RUN RUN ..., each with at least two runs (a standard error needs them)"
        )
    print(f"| learner, run | mean reward of the intermediate evaluations in {args.blocks} spans of training | their "
          "crashes | best checkpoint | held-out: crashed | avg speed [m/s] | min TH [s] | reward | interventions / "
          "episode |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    heldouts: dict[str, list[dict]] = {}
    for label, runs in groups.items():
        for path in runs:
            evaluations, heldout = load_run(path)
            heldouts.setdefault(label, []).append(heldout)
            print(run_row(label, path, evaluations, heldout, args.blocks))
    (first, a), (second, b) = heldouts.items()
    print(f"\n| | {first}, {len(a)} runs | {second}, {len(b)} runs | difference |\n|---|---|---|---|")
    for key, (name, digits) in MEASURES.items():
        x, y = [h[key] for h in a], [h[key] for h in b]
        se = math.sqrt(statistics.variance(x) / len(x) + statistics.variance(y) / len(y))
        diff = statistics.mean(x) - statistics.mean(y)
        in_se = (
            f"{diff / se:+.1f} SE" if se > 0 else "no spread"
        )  # every run alike: no standard error to divide by
        print(f"| {name} | {statistics.mean(x):.{digits}f} ({min(x):.{digits}f}–{max(x):.{digits}f}) "
              f"| {statistics.mean(y):.{digits}f} ({min(y):.{digits}f}–{max(y):.{digits}f}) "
              f"| {diff:+.{digits}f} ± {se:.{digits}f} ({in_se}) |")  # fmt: skip
    crashes = [int(h["crash_count"]) for h in a + b]
    print(f"| held-out crashes, all runs | {sum(crashes[: len(a)])} | {sum(crashes[len(a) :])} | |")


if __name__ == "__main__":
    main()
