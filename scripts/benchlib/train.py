"""Training throughput and how it scales: episodes/s against the CAV count and the worker count, the cost of the
cvxpy solver against the closed form, and the slope of the memory over a long run.

    python scripts/bench.py train [--episodes 400] [--workers 1 2] [--cavs 2 4 8 12] [--solvers closed_form cvxpy]
                                  [--rss-episodes 0] [--scenario moderate] [--copies K]

Each measurement is a real `train()` run on the paper's schedule (SUMO, shield, MAPPO updates, an evaluation of
20 episodes every 200, checkpoints, CSV and TensorBoard logs) in a temporary run directory, with every episode
holding exactly the given number of CAVs (``traffic.cav_count_draws = [[n, n]]``; no CAV count given: the
scenario's own draw), each worker playing ``--copies`` episodes side by side (default: as ``train``, its share of
a batch). Its rate excludes only the worker start-up, so the projection is 20,000 / rate. The split into
rollouts, updates and evaluations comes from the run's own ``perf/*`` TensorBoard scalars. ``--rss-episodes N``
adds one run of N episodes that samples the resident memory of the trainer and its workers together after every
batch, and reports it at 10 % of the run and at the end. This shared machine's speed drifts from minute to minute:
compare rows of one run.
"""

from __future__ import annotations

import functools
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from benchlib.runs import PERF_TAGS, perf_split, tree_rss_mb
from marl_hss_sumo.env.merge_env import env_from_config
from marl_hss_sumo.marl.schedule import TrainConfig
from marl_hss_sumo.marl.trainer import train
from marl_hss_sumo.marl.workers import default_copies
from marl_hss_sumo.scenario import load_scenario

PAPER_EPISODES = 20_000


def measure(
    scenario: str, workers: int, episodes: int, cavs: int | None = None, solver: str = "closed_form",
    rss: list[tuple[int, float]] | None = None, copies: int | None = None,
) -> tuple[float, dict[str, float]]:  # fmt: skip
    overrides = [f"shield.solver={solver}"] + (
        [f"traffic.cav_count_draws=[[{cavs}, {cavs}]]"] if cavs else []
    )
    config = load_scenario(scenario, overrides)
    factory = functools.partial(env_from_config, config.to_dict(), "hss")
    last = {}

    def progress(p) -> None:
        last["rate"] = p.episodes_per_s
        if rss is not None:
            rss.append((p.episodes_done, tree_rss_mb()))

    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        train(
            factory,
            None,
            TrainConfig(
                episodes=episodes,
                workers=workers,
                run_dir=str(run_dir),
                copies=default_copies(TrainConfig.episodes_per_update, workers) if copies is None else copies,
            ),
            progress=progress,
        )
        return last["rate"], perf_split(run_dir)


def row(label: str, rate: float, base: float, split: dict[str, float], episodes: int, took: float) -> str:
    per_2000 = " / ".join(f"{split[tag] * 2000 / episodes:.1f}" for tag in PERF_TAGS)
    return (f"| {label} | {rate:.2f} | {rate / base:.2f} | {PAPER_EPISODES / rate / 60:.1f} min | {per_2000} | "
            f"{took:.0f} s |")  # fmt: skip


HEADER = ("| {what} | episodes/s | × first row | projected 20k schedule | per 2,000 episodes: rollouts / updates / "
          "evaluations [s] | run took |\n|---|---|---|---|---|---|")  # fmt: skip


def run(
    episodes: int = 400,
    workers: Sequence[int] = (1, 2),
    cavs: Sequence[int] = (2, 4, 8, 12),
    solvers: Sequence[str] = ("closed_form", "cvxpy"),
    rss_episodes: int = 0,
    scenario: str = "moderate",
    copies: int | None = None,
) -> None:
    """``cavs`` empty: the scenario's own draw; ``copies`` None: as ``train`` (its share of a batch)."""
    print(f"{scenario}, shield hss, {episodes} training episodes per measurement, evaluations included\n")

    print(HEADER.format(what="CAVs, workers"))
    base = None
    for n in cavs or [None]:
        for w in workers:
            start = time.perf_counter()
            rate, split = measure(scenario, w, episodes, n, copies=copies)
            base = base or rate
            label = f"{n or 'drawn'}, {w}"
            print(row(label, rate, base, split, episodes, time.perf_counter() - start), flush=True)

    if len(solvers) > 1 or list(solvers) != ["closed_form"]:
        print("\n" + HEADER.format(what=f"shield.solver ({max(workers)} workers)"))
        base = None
        for solver in solvers:
            start = time.perf_counter()
            rate, split = measure(scenario, max(workers), episodes, solver=solver, copies=copies)
            base = base or rate
            print(row(solver, rate, base, split, episodes, time.perf_counter() - start), flush=True)

    if rss_episodes:
        samples: list[tuple[int, float]] = []
        measure(scenario, max(workers), rss_episodes, rss=samples, copies=copies)
        early = next(mb for done, mb in samples if done >= rss_episodes // 10)
        peak_late = max(mb for done, mb in samples if done >= rss_episodes // 10)
        print(f"\nmemory ({max(workers)} workers, trainer + workers): {early:.0f} MB at episode "
              f"{rss_episodes // 10:,}, peak {peak_late:.0f} MB after it, {samples[-1][1]:.0f} MB at "
              f"{samples[-1][0]:,} ({(peak_late / early - 1) * 100:+.1f} %)")  # fmt: skip
