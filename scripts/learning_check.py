"""Learning check: train MARL-HSS on `light` for 2,000 episodes, then compare its evaluations with a
uniformly random policy on the same 20 evaluation seeds. Writes the curve and a summary next to the run.

    python scripts/learning_check.py [--episodes 2000] [--workers 2] [--out runs/learning-check]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd


def random_policy_reward(scenario: str, seeds: list[int]) -> pd.DataFrame:
    from marl_hss_sumo.env.merge_env import make_env

    env = make_env(scenario, "hss")
    rows = []
    for i, seed in enumerate(seeds):
        rng = np.random.default_rng([0, 1, i])
        env.reset(seed=seed)
        total = 0.0
        while env.agents:
            _, rewards, *_ = env.step({a: int(rng.integers(5)) for a in env.agents})
            total += float(np.mean(list(rewards.values())))  # as the trainer: mean over the agents that acted
        rows.append({"env_seed": seed, "reward": total, **env.episode_metrics()})
    env.close()
    return pd.DataFrame(rows)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=2000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--scenario", default="light")
    parser.add_argument("--out", type=Path, default=Path("runs/learning-check"))
    args = parser.parse_args()
    run_dir = args.out / "run"
    if not (run_dir / "config.json").exists():
        subprocess.run(
            [sys.executable, "-m", "marl_hss_sumo.cli", "train", "--scenario", args.scenario, "--episodes",
             str(args.episodes), "--workers", str(args.workers), "--out", str(args.out), "--name", "run"],
            check=True,
        )  # fmt: skip
    from marl_hss_sumo.marl.schedule import eval_seeds

    evaluations = pd.read_csv(run_dir / "metrics" / "evaluations.csv")
    n_eval = int(evaluations["episodes"].iloc[0])
    baseline = random_policy_reward(args.scenario, eval_seeds(n_eval))
    baseline.to_csv(args.out / "random_policy.csv", index=False)
    summary = {
        "scenario": args.scenario,
        "training_episodes": int(evaluations["episode"].max()),
        "random_policy_reward_mean": float(baseline["reward"].mean()),
        "random_policy_crashed_episodes": int((baseline["crashed"] > 0).sum()),
        "final_eval_reward_mean": float(evaluations["reward_mean"].iloc[-1]),
        "best_eval_reward_mean": float(evaluations["reward_mean"].max()),
        "eval_crashed_episodes_total": int(evaluations["crash_count"].sum()),
        "curve": evaluations[
            [
                "episode",
                "reward_mean",
                "crash_count",
                "avg_speed_mean",
                "min_time_headway_min",
                "merge_rate_mean",
            ]
        ].to_dict(orient="records"),
    }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), constrained_layout=True)
    ax.plot(
        evaluations["episode"], evaluations["reward_mean"], marker="o", label="MARL-HSS (greedy evaluation)"
    )
    ax.axhline(summary["random_policy_reward_mean"], color="grey", linestyle="--", label="random policy")
    ax.set(
        xlabel="training episode",
        ylabel="evaluation reward (20 seeds)",
        title=f"Learning check: {args.scenario}",
    )
    ax.grid(alpha=0.3)
    ax.legend()
    fig.savefig(args.out / "learning_curve.png", dpi=130)
    print(json.dumps({k: v for k, v in summary.items() if k != "curve"}, indent=2))


if __name__ == "__main__":
    main()
