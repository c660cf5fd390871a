"""Reproduce the paper's Table I and Figs. 5–6: a thin call of `marl-hss-sumo sweep`, `table` and `plot`.

    python scripts/reproduce_paper.py [--out docs/results/paper] [--seeds 0-2] [sweep options ...]

The grid is light and moderate × MARL-HSS with the paper's barrier × MARL-HSS with the braking barrier × the
unsafe baseline × the seeds: 18 cells of the full 20,000-episode schedule with 3 seeds. Any other option goes to
`sweep` as it is (e.g. `--executor local`, `--address auto`, `--cpus-per-cell 1`, `--set train.episodes=200`).
Started again, the sweep skips the finished cells and resumes the interrupted ones.
"""

from __future__ import annotations

import argparse
import subprocess
import sys

CLI = [sys.executable, "-m", "marl_hss_sumo.cli"]
PAPER_GRID = ["--scenarios", "light,moderate", "--shields", "hss,none"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", default="docs/results/paper", help="the sweep directory")
    parser.add_argument("--seeds", default="0-2", help="run seeds, e.g. 0-2 or 0,1,2,3,4")
    parser.add_argument("--barriers", default="paper,braking", help="MARL-HSS's barriers, comma-separated")
    args, sweep_options = parser.parse_known_args(argv)
    steps = [
        [
            "sweep",
            *PAPER_GRID,
            "--grid",
            f"shield.barrier={args.barriers}",
            "--seeds",
            args.seeds,
            "--out",
            args.out,
            *sweep_options,
        ],
        ["table", args.out],
        ["plot", args.out],
    ]
    for step in steps:
        code = subprocess.run([*CLI, *step], check=False).returncode
        if code != 0:
            return code
    return 0


if __name__ == "__main__":
    sys.exit(main())
