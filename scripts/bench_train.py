"""Training throughput on `moderate` with the shield on, for 1 and 2 rollout workers, and the projected wall
time of the paper's full 20,000-episode schedule (issue 5 target: ≤ 15 minutes on a 2-core machine).

    python scripts/bench_train.py [--episodes 96] [--workers 1 2] [--scenario moderate]

Each measurement is a real `train()` run (SUMO, shield, MAPPO updates, checkpoints, CSV and TensorBoard logs) in a
temporary run directory, without intermediate evaluations; its rate excludes the worker start-up. The projection
adds the paper's 100 evaluations of 20 episodes each at the same per-episode rate.
"""

from __future__ import annotations

import argparse
import functools
import tempfile
import time
from pathlib import Path

from marl_hss_sumo.env.merge_env import env_from_config
from marl_hss_sumo.marl.trainer import TrainConfig, train
from marl_hss_sumo.scenario import load_scenario

PAPER_EPISODES, PAPER_EVALUATIONS, EVAL_EPISODES = 20_000, 100, 20


def measure(scenario: str, workers: int, episodes: int) -> float:
    config = load_scenario(scenario)
    factory = functools.partial(env_from_config, config.to_dict(), "hss")
    last = {}
    with tempfile.TemporaryDirectory() as tmp:
        tcfg = TrainConfig(
            episodes=episodes, eval_episodes=0, workers=workers, run_dir=str(Path(tmp) / "run")
        )
        train(factory, None, tcfg, progress=lambda p: last.update(rate=p.episodes_per_s))
    return last["rate"]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=96)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--scenario", default="moderate")
    args = parser.parse_args()
    print(f"{args.scenario}, shield hss, {args.episodes} training episodes per measurement")
    print(f"{'workers':>7} {'episodes/s':>11} {'× 1 worker':>11} {'projected 20k schedule':>24}")
    base = None
    for workers in args.workers:
        start = time.perf_counter()
        rate = measure(args.scenario, workers, args.episodes)
        base = base or rate
        projected = (PAPER_EPISODES + PAPER_EVALUATIONS * EVAL_EPISODES) / rate
        print(f"{workers:>7} {rate:>11.2f} {rate / base:>10.2f}x {projected / 60:>20.1f} min"
              f"   (run took {time.perf_counter() - start:.0f} s)")  # fmt: skip


if __name__ == "__main__":
    main()
