"""The paper's training figures from run directories: evaluation reward and minimum time headway over training."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pandas as pd


def _run_config(run: Path) -> dict:
    return json.loads((run / "config.json").read_text())["run"]


def _label(run: Path) -> str:
    """Runs are averaged when they differ only in the seed: scenario, method and barrier name the group."""
    config = _run_config(run)
    if config["shield"] != "hss":
        return f"{config['scenario']['name']} / unsafe MARL"
    return f"{config['scenario']['name']} / MARL-HSS ({config['scenario']['shield']['barrier']} barrier)"


def load_evaluations(runs: list[Path]) -> dict[str, list[pd.DataFrame]]:
    groups: dict[str, list[pd.DataFrame]] = defaultdict(list)
    for run in runs:
        path = run / "metrics" / "evaluations.csv"
        if not path.is_file():
            raise FileNotFoundError(
                f"{path} does not exist: is {run} a run directory with an evaluation yet?"
            )
        groups[_label(run)].append(pd.read_csv(path))
    return groups


def plot_training(runs: list[Path], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = load_evaluations(runs)
    tau = _run_config(runs[0])["scenario"]["shield"]["tau"]
    fig, (ax_reward, ax_headway) = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    for label, frames in sorted(groups.items()):
        for ax, column in ((ax_reward, "reward_mean"), (ax_headway, "min_time_headway_min")):
            merged = pd.concat([f.set_index("episode")[column] for f in frames], axis=1).sort_index()
            values = merged.replace([np.inf, -np.inf], np.nan)
            mean = values.mean(axis=1)
            se = values.std(axis=1, ddof=1) / np.sqrt(values.count(axis=1)) if len(frames) > 1 else 0 * mean
            ax.plot(mean.index, mean.values, label=f"{label} ({len(frames)} seed{'s' * (len(frames) > 1)})")
            ax.fill_between(mean.index, (mean - se).values, (mean + se).values, alpha=0.25)
    ax_reward.set(xlabel="training episode", ylabel="evaluation reward", title="Evaluation reward")
    ax_headway.axhline(tau, color="grey", linestyle="--", linewidth=1, label=f"τ = {tau} s")
    ax_headway.set(xlabel="training episode", ylabel="min time headway [s]", title="Minimum time headway")
    for ax in (ax_reward, ax_headway):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)
    plt.close(fig)
