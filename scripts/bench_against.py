"""Is the env's step slower than at another commit? Both timed alternately, on the same machine state.

    python scripts/bench_against.py REV [--rounds 4] [--episodes 3] [--repeats 7]

REV (e.g. 47c10d9) is checked out into a git worktree in a temporary folder, never in the checkout, and removed
afterwards (``git worktree remove --force``), so its numba kernels compile afresh on every run. Each round times
``env.step`` of this working tree, then of REV, in fresh processes, for the shielded and the unshielded env: random
actions on the first ``--episodes`` 8-CAV moderate seeds, the best of ``--repeats`` passes, µs per SUMO step.
REV's package is imported from its worktree (the editable install of this tree is bypassed).
"""

from __future__ import annotations

import argparse
import contextlib
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

TIMING = r"""
import sys, time
tree = sys.argv[1]
if tree != "-":  # import that tree's package, not the editable install
    sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in repr(f).lower()]
    sys.path.insert(0, tree)
import numpy as np
import marl_hss_sumo
assert tree == "-" or marl_hss_sumo.__file__.startswith(tree), marl_hss_sumo.__file__
from marl_hss_sumo.env import MergeEnv
from marl_hss_sumo.scenario import draw_spawns, load_scenario
shield, episodes, repeats = sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
env = MergeEnv(load_scenario("moderate"), shield=shield)
seeds = [s for s in range(200) if len(draw_spawns(env.scenario.traffic, s)) == 8][:episodes]
def one_pass():
    seconds = steps = 0.0
    for seed in seeds:
        env.reset(seed=seed)
        rng, start = np.random.default_rng(seed), env.sim.time
        while env.agents:
            actions = {a: int(v) for a, v in zip(env.agents, rng.integers(0, 5, len(env.agents)))}
            t0 = time.perf_counter()
            env.step(actions)
            seconds += time.perf_counter() - t0
        steps += round((env.sim.time - start) / env.dt)
    return seconds / steps * 1e6
one_pass()  # compile and warm up
print(min(one_pass() for _ in range(repeats)))
"""


@contextlib.contextmanager
def worktree(rev: str) -> Iterator[Path]:
    """REV checked out into a git worktree under a temporary folder; removed (tree and git's record) on exit."""
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--verify", f"{rev}^{{commit}}"],
                            capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="bench-against-") as folder:
        path = Path(folder) / commit[:12]
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), commit], check=True,
                       capture_output=True)  # fmt: skip
        print(f"{rev} ({commit[:12]}) checked out in {path}, removed afterwards", file=sys.stderr)
        try:
            yield path
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(path)], check=False,
                           capture_output=True)  # fmt: skip


def time_step(tree: str, shield: str, episodes: int, repeats: int) -> float:
    proc = subprocess.run([sys.executable, "-c", TIMING, tree, shield, str(episodes), str(repeats)],
                          capture_output=True, text=True, check=False, cwd=ROOT)  # fmt: skip
    if proc.returncode != 0:
        raise SystemExit(f"timing {tree} failed:\n{proc.stderr[-2000:]}")
    return float(proc.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rev", help="the commit to compare with")
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args(argv)
    with worktree(args.rev) as tree:
        other = str(tree)
        print(
            f"| round | shield | this tree [µs/SUMO step] | {args.rev} [µs/SUMO step] | this / {args.rev} |"
        )
        print("|---|---|---|---|---|")
        ratios: dict[str, list[float]] = {"hss": [], "none": []}
        for round_ in range(1, args.rounds + 1):
            for shield in ratios:
                mine = time_step("-", shield, args.episodes, args.repeats)
                theirs = time_step(other, shield, args.episodes, args.repeats)
                ratios[shield].append(mine / theirs)
                print(
                    f"| {round_} | {shield} | {mine:.1f} | {theirs:.1f} | {mine / theirs:.3f} |", flush=True
                )
    for shield, values in ratios.items():
        print(
            f"{shield}: this tree / {args.rev} = {min(values):.3f} … {max(values):.3f} over {len(values)} rounds"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
