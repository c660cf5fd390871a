"""Is the env's step slower than at another commit? Both timed alternately, on the same machine state.

    python scripts/bench.py against REV [--rounds 4] [--episodes 3] [--repeats 7]

REV (e.g. 47c10d9) is checked out into a git worktree in a temporary folder, never in the checkout, and removed
afterwards (``git worktree remove --force``), so its numba kernels compile afresh on every run. Each round times
``env.step`` of this working tree, then of REV, in fresh processes, for the shielded and the unshielded env: random
actions on the first ``--episodes`` 8-CAV moderate seeds, the best of ``--repeats`` passes, µs per SUMO step.
REV's package is imported from its worktree (the editable install of this tree is bypassed); both trees run the
same timing code, ``benchlib.episodes`` of this tree.
"""

from __future__ import annotations

import contextlib
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPTS = ROOT / "scripts"

TIMING = r"""
import sys
tree, scripts = sys.argv[1], sys.argv[2]
if tree != "-":  # import that tree's package, not the editable install
    sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in repr(f).lower()]
    sys.path.insert(0, tree)
sys.path.append(scripts)  # this tree's benchlib, after that tree's package
import marl_hss_sumo
assert tree == "-" or marl_hss_sumo.__file__.startswith(tree), marl_hss_sumo.__file__
from benchlib.episodes import eight_cav_seeds, run_env_episodes
from marl_hss_sumo.env import MergeEnv
from marl_hss_sumo.scenario import load_scenario
shield, episodes, repeats = sys.argv[3], int(sys.argv[4]), int(sys.argv[5])
env = MergeEnv(load_scenario("moderate"), shield=shield)
seeds = eight_cav_seeds(env.scenario.traffic, episodes)
def one_pass():
    timed = run_env_episodes(env, seeds)
    return timed["step_s"] / timed["sim_steps"] * 1e6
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
    proc = subprocess.run([sys.executable, "-c", TIMING, tree, str(SCRIPTS), shield, str(episodes), str(repeats)],
                          capture_output=True, text=True, check=False, cwd=ROOT)  # fmt: skip
    if proc.returncode != 0:
        raise SystemExit(f"timing {tree} failed:\n{proc.stderr[-2000:]}")
    return float(proc.stdout.strip().splitlines()[-1])


def run(rev: str, rounds: int = 4, episodes: int = 3, repeats: int = 7) -> int:
    with worktree(rev) as tree:
        other = str(tree)
        print(f"| round | shield | this tree [µs/SUMO step] | {rev} [µs/SUMO step] | this / {rev} |")
        print("|---|---|---|---|---|")
        ratios: dict[str, list[float]] = {"hss": [], "none": []}
        for round_ in range(1, rounds + 1):
            for shield in ratios:
                mine = time_step("-", shield, episodes, repeats)
                theirs = time_step(other, shield, episodes, repeats)
                ratios[shield].append(mine / theirs)
                print(
                    f"| {round_} | {shield} | {mine:.1f} | {theirs:.1f} | {mine / theirs:.3f} |", flush=True
                )
    for shield, values in ratios.items():
        print(
            f"{shield}: this tree / {rev} = {min(values):.3f} … {max(values):.3f} over {len(values)} rounds"
        )
    return 0
