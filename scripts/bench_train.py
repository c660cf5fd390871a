"""Training throughput on `moderate` with the shield on, for 1 and 2 rollout workers, and the projected wall
time of the paper's full 20,000-episode schedule (issue 5 target: ≤ 15 minutes on a 2-core machine).

    python scripts/bench_train.py [--episodes 400] [--workers 1 2] [--scenario moderate]

Each measurement is a real `train()` run on the paper's schedule (SUMO, shield, MAPPO updates, an evaluation of
20 episodes every 200, checkpoints, CSV and TensorBoard logs) in a temporary run directory. Its rate excludes only
the worker start-up, so the projection is 20,000 / rate. The split into rollouts, updates and evaluations comes
from the run's own ``perf/*`` TensorBoard scalars. This shared machine's speed drifts by up to 1.5× from minute
to minute: compare rows of one run, and rerun before reading much into a single figure.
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

PAPER_EPISODES = 20_000
PERF_TAGS = ("perf/rollout_s", "perf/update_s", "perf/eval_s")


def perf_split(run_dir: Path) -> dict[str, float]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir / "tb"))
    events.Reload()
    return {tag: sum(e.value for e in events.Scalars(tag)) for tag in PERF_TAGS}


def measure(scenario: str, workers: int, episodes: int) -> tuple[float, dict[str, float]]:
    config = load_scenario(scenario)
    factory = functools.partial(env_from_config, config.to_dict(), "hss")
    last = {}
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        tcfg = TrainConfig(episodes=episodes, workers=workers, run_dir=str(run_dir))
        train(factory, None, tcfg, progress=lambda p: last.update(rate=p.episodes_per_s))
        return last["rate"], perf_split(run_dir)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=400, help="training episodes per measurement")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--scenario", default="moderate")
    args = parser.parse_args()
    print(
        f"{args.scenario}, shield hss, {args.episodes} training episodes per measurement, evaluations included"
    )
    print(f"{'workers':>7} {'episodes/s':>11} {'× 1 worker':>11} {'projected 20k schedule':>23}   "
          f"split per 2,000 episodes: rollouts / updates / evaluations")  # fmt: skip
    base = None
    for workers in args.workers:
        start = time.perf_counter()
        rate, split = measure(args.scenario, workers, args.episodes)
        base = base or rate
        per_2000 = " / ".join(f"{split[tag] * 2000 / args.episodes:.1f} s" for tag in PERF_TAGS)
        print(f"{workers:>7} {rate:>11.2f} {rate / base:>10.2f}x {PAPER_EPISODES / rate / 60:>19.1f} min   "
              f"{per_2000}   (run took {time.perf_counter() - start:.0f} s)")  # fmt: skip


if __name__ == "__main__":
    main()
