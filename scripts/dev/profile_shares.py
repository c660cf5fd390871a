"""Inclusive shares of frames in a py-spy raw profile, among the samples that pass through one frame.

    py-spy record --native -r 200 -f raw -o bare.txt -- python scripts/bench.py env --repeats 3 --episodes 10 \
        --no-cvxpy --no-breakdown
    python scripts/dev/profile_shares.py bare.txt [--within simulationStep] [--top 25]

``-f raw`` writes one line per distinct stack: ``frame;frame;...;frame COUNT``. A sample counts for a frame when
the frame is anywhere on its stack (inclusive time); only samples whose stack holds a frame whose name contains
``--within`` count at all, so the shares are of that frame's time (default: SUMO's step as libsumo calls it).
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path


def frame_name(frame: str) -> str:
    """``MSNet::simulationStep (libsumo.so)`` -> ``MSNet::simulationStep``: the function, without its file."""
    return frame.split(" (")[0]


def shares(lines: list[str], within: str) -> tuple[int, Counter]:
    """(samples whose stack passes through ``within``, samples per frame among them, each frame once per stack)."""
    total, inclusive = 0, Counter()
    for line in lines:
        stack, _, count = line.rstrip().rpartition(" ")
        if not stack or not count.isdigit():
            continue
        frames = {frame_name(f) for f in stack.split(";")}
        if not any(within in f for f in frames):
            continue
        total += int(count)
        inclusive.update(dict.fromkeys(frames, int(count)))
    return total, inclusive


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("profile", type=Path, help="a py-spy record -f raw output")
    parser.add_argument(
        "--within", default="simulationStep", help="count only the samples through this frame"
    )
    parser.add_argument("--top", type=int, default=25, help="how many frames to list")
    args = parser.parse_args(argv)
    if not args.profile.is_file():
        parser.error(f"{args.profile} is not a file: give the output of `py-spy record -f raw -o FILE`")
    total, inclusive = shares(args.profile.read_text().splitlines(), args.within)
    if not total:
        parser.error(f"no sample of {args.profile} passes through a frame named like {args.within!r}")
    print(f"{total} samples through {args.within!r}; inclusive share of each frame:")
    for frame, count in inclusive.most_common(args.top):
        print(f"{100 * count / total:5.1f} %  {frame}")


if __name__ == "__main__":
    main()
