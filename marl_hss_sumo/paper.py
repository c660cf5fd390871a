"""The paper's Table I and Figs. 5–6 from a sweep directory (``marl-hss-sumo table`` / ``plot SWEEP``).

Every number is a mean over seeds with a 95 % bootstrap confidence interval (scipy's ``bootstrap``, percentile
method, 9,999 resamples, a fixed generator), per scenario × method; each seed contributes its best checkpoint's
evaluation on the held-out episodes. With one seed there is no interval. The paper's published values stand in
their own columns.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from marl_hss_sumo import atomic
from marl_hss_sumo.marl.run_dir import RunDirectory
from marl_hss_sumo.sweep import RUNS, cell_record

# Table I of the paper (Hegde & Bouroche): average speed [m/s] and crashed episodes per 100.
PAPER_VALUES = {
    ("light", "MARL-HSS"): (28.36, 0.0),
    ("moderate", "MARL-HSS"): (26.54, 0.0),
    ("light", "unsafe MARL"): (27.70, 6.3),
    ("moderate", "unsafe MARL"): (27.32, 5.0),
}
# (column in the table, how to read it from a cell's held-out summary)
METRICS = {
    "avg speed [m/s]": lambda s: s["avg_speed_mean"],
    "crashed / 100": lambda s: 100.0 * s["crash_count"] / s["episodes"],
    "min TH [s]": lambda s: s["min_time_headway_min"],
    "interventions / episode": lambda s: s["shield_interventions_mean"],
    "merge rate": lambda s: s["merge_rate_mean"],
    "best checkpoint (episode)": lambda s: s["checkpoint_episode"],
}
# the last checkpoint's held-out numbers: what the best-checkpoint rule chose over (it can pick an early episode)
LAST_METRICS = {
    "last: avg speed [m/s]": METRICS["avg speed [m/s]"],
    "last: crashed / 100": METRICS["crashed / 100"],
}
# each method against unsafe MARL on the same scenario: (column, the metric it differences)
VERSUS_UNSAFE = {
    "vs unsafe: crashed / 100": "crashed / 100",
    "vs unsafe: avg speed [m/s]": "avg speed [m/s]",
}
UNSAFE = "unsafe MARL"
CRASH_SEMANTICS = (
    "a crash ends the episode for every agent (no bootstrap), and the crashed cars' penalty enters their "
    "neighbours' regional reward in that step (the paper's environment)"
)


def method_of(settings: dict) -> tuple[str, str]:
    """(the method's label, the paper's name for it) of a cell's resolved settings."""
    if settings["shield"] == "none":
        return "unsafe MARL", "unsafe MARL"
    return f"MARL-HSS ({settings['scenario']['shield']['barrier']} barrier)", "MARL-HSS"


def load_cells(sweep: Path) -> pd.DataFrame:
    """One row per finished cell: scenario, method, seed, its run directory, wall times and the metrics."""
    rows = []
    for run in sorted((sweep / RUNS).glob("*")):
        record = cell_record(run)
        if not record or record.get("status") != "done":
            continue
        settings = record["settings"]
        method, paper_method = method_of(settings)
        summary, last = record["heldout"], record.get("heldout_last")
        rows.append(
            {
                "scenario": settings["scenario"]["name"], "method": method, "paper_method": paper_method,
                "seed": record["seed"], "cell": record["name"], "run": str(run),
                "train_wall_s": record.get("train_wall_s"), "evaluate_wall_s": record.get("evaluate_wall_s"),
                "cpus": record.get("cpus"),
                "barrier": settings["scenario"]["shield"]["barrier"] if settings["shield"] == "hss" else None,
                "tau": settings["scenario"]["shield"]["tau"], "train_episodes": settings["train"]["episodes"],
                "heldout_episodes": settings["heldout_episodes"],
                **{name: _number(read(summary)) for name, read in METRICS.items()},
                **{name: _number(read(last)) if last else np.nan for name, read in LAST_METRICS.items()},
            }
        )  # fmt: skip
    if not rows:
        raise FileNotFoundError(
            f"{sweep} holds no finished cell ({sweep / RUNS}/*/cell.json): run `marl-hss-sumo sweep --out {sweep}`"
        )
    return pd.DataFrame(rows)


def _number(value) -> float:
    """A summary's number; null (strict JSON's value that is not finite, e.g. no headway measured) is nan."""
    return np.nan if value is None else float(value)


def ci95(values: np.ndarray, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The 95 % percentile-bootstrap interval of the mean along ``axis`` (nan with fewer than 2 values)."""
    from scipy.stats import bootstrap

    values = np.asarray(values, float)
    n = values.shape[axis]
    shape = np.delete(values.shape, axis)
    if n < 2:
        return np.full(shape, np.nan), np.full(shape, np.nan)
    spread = np.ptp(values, axis=axis)
    with np.errstate(invalid="ignore"):
        result = bootstrap(
            (values,), np.mean, axis=axis, confidence_level=0.95, n_resamples=9_999, method="percentile",
            rng=np.random.default_rng(0),
        )  # fmt: skip
    mean = values.mean(axis=axis)
    # identical values: the interval is the value (scipy reports nan for a degenerate sample)
    low = np.where(spread == 0, mean, result.confidence_interval.low)
    high = np.where(spread == 0, mean, result.confidence_interval.high)
    return low, high


def ci95_difference(values: np.ndarray, baseline: np.ndarray) -> tuple[float, float]:
    """The 95 % percentile-bootstrap interval of mean(values) - mean(baseline), the two samples resampled
    independently (different seeds' runs); nan when either has fewer than 2 values."""
    from scipy.stats import bootstrap

    values, baseline = np.asarray(values, float), np.asarray(baseline, float)
    if len(values) < 2 or len(baseline) < 2:
        return np.nan, np.nan
    difference = values.mean() - baseline.mean()
    if np.ptp(values) == 0 and np.ptp(baseline) == 0:
        return difference, difference
    with np.errstate(invalid="ignore"):
        result = bootstrap(
            (values, baseline), lambda a, b, axis=-1: a.mean(axis=axis) - b.mean(axis=axis), paired=False,
            vectorized=True, confidence_level=0.95, n_resamples=9_999, method="percentile",
            rng=np.random.default_rng(0),
        )  # fmt: skip
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def table_i(cells: pd.DataFrame) -> pd.DataFrame:
    """Per scenario × method: seeds, and mean / CI low / CI high of every metric (the best checkpoint's, and the
    last checkpoint's speed and crashes), each method's difference to unsafe MARL on the same scenario, and the
    paper's values."""
    rows = []
    for name in LAST_METRICS:
        if name not in cells:
            cells = cells.assign(**{name: np.nan})
    for (scenario, method), group in cells.groupby(["scenario", "method"], sort=True):
        row = {"scenario": scenario, "method": method, "seeds": len(group)}
        for name in (*METRICS, *LAST_METRICS):
            low, high = ci95(group[name].to_numpy())
            row[name], row[f"{name} CI low"], row[f"{name} CI high"] = (
                group[name].mean(),
                float(low),
                float(high),
            )
        unsafe = cells[(cells["scenario"] == scenario) & (cells["method"] == UNSAFE)]
        for name, metric in VERSUS_UNSAFE.items():
            if method == UNSAFE or unsafe.empty:
                row[name] = row[f"{name} CI low"] = row[f"{name} CI high"] = np.nan
                continue
            row[name] = group[metric].mean() - unsafe[metric].mean()
            row[f"{name} CI low"], row[f"{name} CI high"] = ci95_difference(group[metric], unsafe[metric])
        speed, crashes = PAPER_VALUES.get((scenario, group["paper_method"].iloc[0]), (np.nan, np.nan))
        row["paper: avg speed [m/s]"], row["paper: crashed / 100"] = speed, crashes
        rows.append(row)
    return pd.DataFrame(rows)


def _fmt(mean: float, low: float, high: float, digits: int, signed: bool = False) -> str:
    sign = "+" if signed else ""
    if np.isnan(low):
        return f"{mean:{sign}.{digits}f}"
    return f"{mean:{sign}.{digits}f} [{low:{sign}.{digits}f}, {high:{sign}.{digits}f}]"


DIGITS = {"avg speed [m/s]": 2, "crashed / 100": 1, "min TH [s]": 3, "interventions / episode": 1,
          "merge rate": 3, "best checkpoint (episode)": 0, "last: avg speed [m/s]": 2, "last: crashed / 100": 1,
          "vs unsafe: crashed / 100": 1, "vs unsafe: avg speed [m/s]": 2}  # fmt: skip


def table_markdown(table: pd.DataFrame, cells: pd.DataFrame) -> str:
    shown = pd.DataFrame(
        {
            "scenario": table["scenario"], "method": table["method"], "seeds": table["seeds"],
            **{name: ["—" if np.isnan(r[name]) else _fmt(r[name], r[f"{name} CI low"], r[f"{name} CI high"],
                                                           DIGITS[name], signed=name in VERSUS_UNSAFE)
                      for _, r in table.iterrows()] for name in (*METRICS, *LAST_METRICS, *VERSUS_UNSAFE)},
            "paper: speed / crashed": [
                "—" if np.isnan(r["paper: avg speed [m/s]"])
                else f"{r['paper: avg speed [m/s]']:.2f} / {r['paper: crashed / 100']:g}"
                for _, r in table.iterrows()
            ],
        }
    )  # fmt: skip
    barriers = sorted(cells["barrier"].dropna().unique())
    episodes = sorted(cells["train_episodes"].unique())
    heldout = sorted(cells["heldout_episodes"].unique())
    caption = (
        f"**Table I.** Mean over seeds and 95 % bootstrap CI (percentile, 9,999 resamples) of each seed's best "
        f"checkpoint on {'/'.join(map(str, heldout))} held-out episodes, after "
        f"{'/'.join(f'{e:,}' for e in episodes)} training episodes. Barriers: {', '.join(barriers) or 'none'} "
        f"(`paper`: the paper's Eq. 17–18; `braking`: the forward-invariant stopping-distance barrier). Crash "
        f"semantics: {CRASH_SEMANTICS}. `last:` the same held-out evaluation of each seed's last checkpoint "
        f"(the end of training, whatever the best-checkpoint rule chose). `vs unsafe:` the method's mean minus "
        f"unsafe MARL's on the same scenario, with the 95 % bootstrap CI of that difference (each group's seeds "
        f"resampled on their own). The paper's values are its Table I (MARL-HSS with its own barrier)."
    )
    # as formatted: tabulate would re-read "27.00" as the number 27
    return caption + "\n\n" + shown.to_markdown(index=False, disable_numparse=True) + "\n"


def write_table(sweep: Path, out: Path | None = None) -> tuple[Path, Path, str]:
    """SWEEP/table.md and table.csv (and cells.csv: one row per cell); returns their paths and the Markdown."""
    cells = load_cells(sweep)
    table = table_i(cells)
    out = out or sweep
    out.mkdir(parents=True, exist_ok=True)
    markdown = table_markdown(table, cells)
    atomic.write_text(out / "table.md", markdown)
    atomic.write_text(out / "table.csv", table.to_csv(index=False))
    atomic.write_text(out / "cells.csv", cells.drop(columns=["run"]).to_csv(index=False))
    return out / "table.md", out / "table.csv", markdown


# ------------------------------------------------------------------------------------------------- figures
SMOOTHING = 5  # evaluations in Fig. 6's moving average


def _curves(cells: pd.DataFrame, column: str, smooth: int) -> tuple[np.ndarray, np.ndarray]:
    """(training episodes, [seeds × evaluations]) of ``column`` from the cells' evaluations.csv, on the
    evaluations all of them reached."""
    frames = []
    for run in cells["run"]:
        evaluations = pd.read_csv(RunDirectory(run).evaluations_csv).set_index("episode")[column]
        frames.append(evaluations.rolling(smooth, min_periods=1).mean() if smooth > 1 else evaluations)
    merged = pd.concat(frames, axis=1, join="inner").sort_index()
    return merged.index.to_numpy(), merged.to_numpy().T


def plot_sweep(sweep: Path, out: Path | None = None) -> list[Path]:
    """Per scenario: Fig. 6 (evaluation reward, smoothed over 5 evaluations, 95 % CI over seeds) and Fig. 5
    (minimum time headway during training, the range over seeds, the τ line), methods overlaid; PNG and PDF."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = load_cells(sweep)
    out = out or sweep
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for scenario, by_scenario in cells.groupby("scenario", sort=True):
        tau = by_scenario["tau"].iloc[0]
        for figure, column in (("fig6_reward", "reward_mean"), ("fig5_min_th", "min_time_headway_min")):
            fig, ax = plt.subplots(figsize=(7, 4.2), constrained_layout=True)
            for method, group in by_scenario.groupby("method", sort=True):
                smooth = SMOOTHING if figure == "fig6_reward" else 1
                episodes, values = _curves(group, column, smooth)
                mean = values.mean(axis=0)
                n = len(group)
                (line,) = ax.plot(episodes, mean, label=f"{method}, mean of {n} seed{'s' * (n > 1)}")
                if figure == "fig6_reward" and n > 1:
                    low, high = ci95(values, axis=0)
                    ax.fill_between(episodes, low, high, color=line.get_color(), alpha=0.2,
                                    label=f"{method}, 95 % bootstrap CI over seeds")  # fmt: skip
                elif n > 1:
                    ax.fill_between(episodes, values.min(axis=0), values.max(axis=0), color=line.get_color(),
                                    alpha=0.2, label=f"{method}, range over seeds")  # fmt: skip
            if figure == "fig6_reward":
                ax.set(ylabel=f"evaluation reward (moving average of {SMOOTHING} evaluations)",
                       title=f"Fig. 6: evaluation reward during training, {scenario}")  # fmt: skip
            else:
                ax.axhline(tau, color="red", ls="--", lw=1, label=f"τ = {tau:g} s")
                ax.set(ylabel="minimum time headway in the evaluation [s]",
                       title=f"Fig. 5: minimum time headway during training, {scenario}")  # fmt: skip
            ax.set_xlabel("training episodes")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
            for suffix in (".png", ".pdf"):
                path = out / f"{figure}_{scenario}{suffix}"
                atomic.save_figure(fig, path, dpi=130)
                written.append(path)
            plt.close(fig)
    return written
