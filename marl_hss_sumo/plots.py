"""The paper's training figures from run directories: evaluation reward and minimum time headway over training."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pandas as pd

from marl_hss_sumo import atomic
from marl_hss_sumo.marl.run_dir import RunDirectory, read_run_config


def _run_config(run: Path) -> dict:
    return read_run_config(run)["run"]


def _label(run: Path) -> str:
    """Runs are averaged when they differ only in the seed: scenario, method and barrier name the group."""
    config = _run_config(run)
    if config["shield"] != "hss":
        return f"{config['scenario']['name']} / unsafe MARL"
    return f"{config['scenario']['name']} / MARL-HSS ({config['scenario']['shield']['barrier']} barrier)"


def load_evaluations(runs: list[Path]) -> dict[str, list[pd.DataFrame]]:
    groups: dict[str, list[pd.DataFrame]] = defaultdict(list)
    for run in runs:
        path = RunDirectory(run).evaluations_csv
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

    from marl_hss_sumo.paper import ci95

    groups = load_evaluations(runs)
    tau = _run_config(runs[0])["scenario"]["shield"]["tau"]
    fig, (ax_reward, ax_headway) = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    for label, frames in sorted(groups.items()):
        for ax, column in ((ax_reward, "reward_mean"), (ax_headway, "min_time_headway_min")):
            merged = pd.concat([f.set_index("episode")[column] for f in frames], axis=1).sort_index()
            values = merged.replace([np.inf, -np.inf], np.nan)
            values = values.dropna()  # the evaluations every run reached
            mean = values.mean(axis=1)
            (line,) = ax.plot(
                mean.index, mean.values, label=f"{label} ({len(frames)} seed{'s' * (len(frames) > 1)})"
            )
            if len(frames) > 1:
                low, high = ci95(values.to_numpy(), axis=1)
                ax.fill_between(
                    mean.index, low, high, color=line.get_color(), alpha=0.25, label="95 % bootstrap CI"
                )
    ax_reward.set(xlabel="training episode", ylabel="evaluation reward", title="Evaluation reward")
    ax_headway.axhline(tau, color="grey", linestyle="--", linewidth=1, label=f"τ = {tau} s")
    ax_headway.set(xlabel="training episode", ylabel="min time headway [s]", title="Minimum time headway")
    for ax in (ax_reward, ax_headway):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    atomic.save_figure(fig, out, dpi=130)
    plt.close(fig)


# -- one episode ----------------------------------------------------------------------------------------------
EPISODE_COLUMNS = ("time", "agent", "x", "lane", "speed", "time_headway", "intervened", "changing_lanes")


def episode_from_fcd(fcd: Path) -> pd.DataFrame:
    """An FCD file as the episode table of :func:`plot_episode` (no shield telemetry: ``intervened`` is nan). The
    time headway comes from the env's own neighbour search on each recorded step. A file with human drivers (the
    HDV vType) gets the telemetry's ``kind`` column (``cav`` or ``hdv``)."""
    from marl_hss_sumo.env.motion import road_constants
    from marl_hss_sumo.env.topology import snapshot_neighbours
    from marl_hss_sumo.scenario import load_scenario
    from marl_hss_sumo.sumo import network as road
    from marl_hss_sumo.sumo.replay import parse_vehicle, read_fcd
    from marl_hss_sumo.sumo.simulation import HDV_VTYPE_ID, LANE_NAMES, MAIN, _road_geometry

    geometry = _road_geometry(str(road.build_network().net_file))
    scenario = load_scenario("moderate")  # the vehicle type and the road are the same in every scenario
    constants = road_constants(scenario, scenario.step_length)
    rows = []
    for time, vehicles in read_fcd(fcd):
        parsed = [parse_vehicle(v, fcd, time) for v in vehicles]
        if not parsed:
            continue
        ids, lanes = [p[0].split(".")[0] for p in parsed], [v["lane"] for v in vehicles]
        x, y = np.array([p[3] for p in parsed]), np.array([p[4] for p in parsed])
        speed = np.array([p[6] for p in parsed])
        code = np.array([geometry.lane_code.get(lane, MAIN) for lane in lanes])
        kin = pd.DataFrame({"x": x, "y": geometry.road_lateral(x, y.copy(), code), "length": 5.0})
        gap = snapshot_neighbours(constants, kin.to_records())["physical_gap"]
        th = gap / np.maximum(speed, 0.1)
        kinds = ["hdv" if v.get("type") == HDV_VTYPE_ID else "cav" for v in vehicles]
        rows += [
            (time, ids[i], x[i], LANE_NAMES[int(code[i])], speed[i], th[i], np.nan, False, kinds[i])
            for i in range(len(ids))
        ]
    table = pd.DataFrame(rows, columns=[*EPISODE_COLUMNS, "kind"])
    return table if (table["kind"] == "hdv").any() else table.drop(columns="kind")


def plot_episode(episode: pd.DataFrame, out: Path, title: str = "") -> list[Path]:
    """The space-time diagram (x against t per car, coloured by speed, lane changes marked), every car's time
    headway with the 0.5 s line, and the shield's interventions over time; written as PNG and PDF. ``title``
    names the source in the figure and in the error for a table that lacks columns. In mixed traffic (a ``kind``
    column) the human drivers are grey dashed lines labelled ``h0``, ``h1``…, their headways dashed."""
    missing = set(EPISODE_COLUMNS[:-1]) - set(episode.columns)  # all but changing_lanes are drawn
    if missing:
        raise ValueError(
            f"{title or 'the episode'} lacks the column(s) {', '.join(sorted(missing))}: not a telemetry CSV"
        )
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    from marl_hss_sumo.render import HUMAN, STATE_COLOURS

    human_grey = tuple(c / 255 for c in STATE_COLOURS[HUMAN])  # the frames' colour of a human driver

    fig, (space, headway, shield) = plt.subplots(3, 1, figsize=(9, 9), sharex=True, height_ratios=[3, 2, 1])
    norm = plt.Normalize(0.0, max(30.0, float(episode["speed"].max())))
    human = set(episode.loc[episode["kind"] == "hdv", "agent"]) if "kind" in episode.columns else set()
    lines, shade = None, 0  # shade: the human drivers' headways drawn so far
    for agent, car in episode.groupby("agent", sort=True):
        points = car[["time", "x"]].to_numpy()
        label = ("h" if agent in human else "") + agent.rsplit("_", 1)[-1]  # h0: hdv_0, as the frames
        if agent in human:  # a human driver: SUMO drives it, so no speed colour and no shield of its own
            space.plot(points[:, 0], points[:, 1], color=human_grey, ls="--", lw=1.2, zorder=1)
        else:
            segments = np.stack([points[:-1], points[1:]], axis=1)
            lines = LineCollection(segments, cmap="viridis", norm=norm, linewidths=2)
            lines.set_array(car["speed"].to_numpy()[:-1])
            space.add_collection(lines)
        previous = car[
            "lane"
        ].shift()  # into or out of the main lane (the ramp runs on into the acceleration lane)
        moved = (
            (car["lane"] != previous) & previous.notna() & ((car["lane"] == "main") | (previous == "main"))
        )
        changes = car[moved]
        space.scatter(changes["time"], changes["x"], marker="^", color="black", s=18, zorder=3)
        space.annotate(label, points[-1], fontsize=7, xytext=(2, 0), textcoords="offset points")
        style = {}
        if agent in human:  # dashed, in shades of grey (never the red of the 0.5 s line)
            style = {"ls": "--", "color": plt.cm.Greys(0.35 + 0.5 * (shade % 4) / 3)}
            shade += 1
        headway.plot(car["time"], car["time_headway"].clip(upper=5.0), lw=1, label=label, **style)
    if human:
        space.plot([], [], color=human_grey, ls="--", lw=1.2, label="human-driven (HDV)")
        space.legend(fontsize=7, loc="upper left")
    space.autoscale_view()
    space.axhline(420.0, color="grey", ls=":", lw=1)
    space.set_ylabel("x [m]  (▲ lane change, ⋯ end of the acceleration lane)")
    if lines is not None:
        fig.colorbar(lines, ax=space, label="speed [m/s]")
    headway.axhline(0.5, color="red", ls="--", lw=1, label="0.5 s")
    headway.set_ylabel("time headway [s] (≤ 5 shown)")
    headway.set_ylim(bottom=min(0.0, float(episode["time_headway"].min())))
    headway.legend(fontsize=6, ncol=8, loc="upper right", title="car", title_fontsize=6)
    per_step = episode.groupby("time")["intervened"].sum(min_count=1)
    if per_step.notna().any():
        shield.bar(per_step.index, per_step.to_numpy(), width=0.15, color="darkorange")
        shield.set_ylabel("interventions\n(SUMO steps)")
        if not per_step.any():
            shield.text(0.5, 0.5, "no interventions", ha="center", transform=shield.transAxes)
    else:
        shield.text(
            0.5, 0.5, "no shield telemetry (an FCD file alone)", ha="center", transform=shield.transAxes
        )
    shield.set_xlabel("time [s]")
    fig.suptitle(title or "episode")
    fig.tight_layout()
    written = []
    for suffix in (".png", ".pdf"):
        path = out.with_suffix(suffix)
        atomic.save_figure(fig, path, dpi=120)
        written.append(path)
    plt.close(fig)
    return written
