"""Comfort of a trained policy under its shield: the hardest deceleration and the RMS jerk commanded to SUMO
(after the shield) over the held-out evaluation seeds, greedy actions, as `marl-hss-sumo evaluate` plays them.

    python scripts/policy_comfort.py RUN [--checkpoint best|last] [--episodes 100]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from marl_hss_sumo.audit import CommandProbe
from marl_hss_sumo.env.merge_env import env_from_config
from marl_hss_sumo.marl.checkpoints import load_actor
from marl_hss_sumo.marl.rollout import EnvSpec, run_episode
from marl_hss_sumo.marl.run_dir import read_run_config
from marl_hss_sumo.marl.schedule import heldout_seeds


def comfort(run: Path, checkpoint: str = "best", episodes: int = 100) -> dict[str, float]:
    run_config = read_run_config(run)["run"]
    trained = load_actor(run / "checkpoints" / f"{checkpoint}.pt", run_config)
    actor = trained.policy
    env = env_from_config(run_config["scenario"], run_config["shield"])
    spec = EnvSpec.from_env(env)
    probe = CommandProbe(env)
    max_decel, jerk_sq, jerk_n, speeds = 0.0, 0.0, 0, []
    try:
        for seed in heldout_seeds(episodes):
            probe.reset()
            _, metrics = run_episode(env, actor, seed, deterministic=True, spec=spec)
            max_decel = min(max_decel, probe.max_decel)
            jerk_sq, jerk_n = jerk_sq + probe.jerk_sq_sum, jerk_n + probe.jerk_count
            speeds.append(metrics["avg_speed"])
    finally:
        env.close()
    return {
        "checkpoint_episode": trained.episodes_done,
        "episodes": episodes,
        "avg_speed": sum(speeds) / len(speeds),
        "max_decel": max_decel,
        "rms_jerk": math.sqrt(jerk_sq / jerk_n) if jerk_n else math.nan,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("run", type=Path)
    parser.add_argument("--checkpoint", default="best", choices=("best", "last"))
    parser.add_argument("--episodes", type=int, default=100)
    args = parser.parse_args()
    print(json.dumps(comfort(args.run, args.checkpoint, args.episodes)))


if __name__ == "__main__":
    main()
