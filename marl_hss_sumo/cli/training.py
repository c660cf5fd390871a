"""Training and what it leaves: `train`, `evaluate`, and watching an episode (`replay`, `plot-episode`) or
the training curves (`plot`)."""

from __future__ import annotations

import hashlib
import json
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from marl_hss_sumo import atomic, strict_json
from marl_hss_sumo.cli import (
    CopiesOpt,
    ScenarioOpt,
    SetOpt,
    VideoFormatOpt,
    _copies,
    _refuse_training_keys,
    _short,
    _workers,
    app,
    console,
    err_console,
    fail,
    scenario_or_exit,
    settings_or_exit,
)
from marl_hss_sumo.marl.run_dir import RunDirectory, read_run_config, run_name
from marl_hss_sumo.marl.schedule import TrainConfig, heldout_seeds
from marl_hss_sumo.marl.workers import WorkerError
from marl_hss_sumo.scenario import ScenarioError, ShieldMode, load_scenario
from marl_hss_sumo.sumo.locate import SumoError, find_sumo


def _sumo_extra() -> dict[str, object]:
    install = find_sumo()
    return {
        "sumo_version": install.version_string,
        "sumo_source": install.source,
        "sumo_home": str(install.home),
    }


def _progress_printer(total_hint: int):
    """A rich progress bar fed by the trainer's progress callback: episodes, episodes/s, ETA, last evaluation."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    bar = Progress(
        TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[rate]} ep/s"),
        TextColumn("ETA {task.fields[eta]}"), TimeElapsedColumn(), TextColumn("{task.fields[eval]}"),
        console=console, transient=False,
    )  # fmt: skip
    task = bar.add_task("train", total=total_hint, rate="-", eta="-", eval="")

    def update(p) -> None:
        evaluation = ""
        if p.last_eval:
            e = p.last_eval
            evaluation = (
                f"eval@{int(e.get('episode', 0))}: R {e.get('reward_mean', float('nan')):.1f}, "
                f"v {e.get('avg_speed_mean', float('nan')):.1f} m/s, crashes {int(e.get('crash_count', 0))}, "
                f"minTH {e.get('min_time_headway_min', float('nan')):.2f} s"
            )
        eta = "-" if p.eta_s is None else f"{int(p.eta_s // 60)}m{int(p.eta_s % 60):02d}s"
        bar.update(
            task, total=p.episodes_total, completed=p.episodes_done, rate=f"{p.episodes_per_s:.1f}", eta=eta,
            eval=evaluation,
        )  # fmt: skip

    return bar, update


def _env_factory(scenario_dict: dict, shield: str):
    import functools

    from marl_hss_sumo.env.merge_env import env_from_config

    return functools.partial(env_from_config, scenario_dict, shield)  # takes copies= (the workers pass it)


@app.command()
def train(
    scenario: ScenarioOpt = "moderate",
    shield: Annotated[
        ShieldMode, typer.Option(help="hss: MARL-HSS (shielded); none: the unsafe MARL baseline.")
    ] = "hss",
    seed: Annotated[
        int | None,
        typer.Option(min=0, max=1999, help="Run seed: weights, sampling, training env seeds (default 0)."),
    ] = None,
    episodes: Annotated[
        int | None,
        typer.Option(
            min=1, help="Training episodes (default 20,000, the paper's; with --resume: extend to N)."
        ),
    ] = None,
    workers: Annotated[
        int | None, typer.Option(min=1, help="Rollout worker processes, one SUMO each (default: CPU cores).")
    ] = None,
    copies: CopiesOpt = None,
    out: Annotated[Path, typer.Option(help="Folder in which the run directory is created.")] = Path("runs"),
    name: Annotated[
        str | None, typer.Option(help="Run directory name (default: scenario-shield-seed-time).")
    ] = None,
    eval_every: Annotated[
        int | None, typer.Option(min=1, help="Evaluate every N training episodes (default 200, the paper's).")
    ] = None,
    eval_episodes: Annotated[
        int | None, typer.Option(min=0, help="Episodes per evaluation (default 20, the paper's).")
    ] = None,
    episodes_per_update: Annotated[
        int | None,
        typer.Option(
            min=1, help="Episodes per learner update (default 20, which divides the evaluation period)."
        ),
    ] = None,
    resume: Annotated[
        Path | None,
        typer.Option(help="Continue the interrupted run in this directory (other options ignored)."),
    ] = None,
    overrides: SetOpt = None,
) -> None:
    """Train MARL-HSS (a MARL learner, MAPPO by default, + Hybrid Safety Shield) on the on-ramp.

    Ctrl-C stops cleanly: the checkpoint of the last update is kept (checkpoints are written after every update)
    and `--resume RUN` replays the unfinished batch, so the result is the same as an uninterrupted run."""
    from marl_hss_sumo.marl import trainer as tr
    from marl_hss_sumo.settings import train_config

    run_dir: Path | None = resume
    with tr.sigterm_as_interrupt() as terminated:
        try:
            if resume is not None:
                run = _read_run(resume)
                factory = _env_factory(run["scenario"], run["shield"])
                total = episodes or int(read_run_config(resume)["train"]["episodes"])
                bar, update = _progress_printer(total)
                with bar:
                    n_workers = _workers(workers)
                    per_update = int(read_run_config(resume)["train"]["episodes_per_update"])
                    result = tr.resume(
                        resume,
                        factory,
                        workers=n_workers,
                        copies=_copies(copies, per_update, n_workers, run["scenario"]),
                        episodes=episodes,
                        manifest_extra=_sumo_extra(),
                        progress=update,
                    )
            else:
                settings = settings_or_exit(scenario, overrides)
                config = settings.scenario
                flags = {
                    "episodes": episodes, "episodes_per_update": episodes_per_update, "eval_every": eval_every,
                    "eval_episodes": eval_episodes, "seed": seed,
                }  # fmt: skip
                schedule = train_config(flags, settings.train)
                run_dir = out / run_name(f"{config.name}-{shield}", schedule.seed, name)
                n_workers = _workers(workers)
                tcfg = TrainConfig(
                    **{**asdict(schedule), "workers": n_workers, "run_dir": str(run_dir),
                       "copies": _copies(copies, schedule.episodes_per_update, n_workers, config)}
                )  # fmt: skip
                run_config = {
                    "scenario": config.to_dict(), "shield": shield, "overrides": list(overrides or []),
                    "command": sys.argv,
                }  # fmt: skip
                bar, update = _progress_printer(tcfg.episodes)
                console.print(f"run directory: {run_dir}", highlight=False)
                with bar:
                    result = tr.train(
                        _env_factory(config.to_dict(), shield), settings.learner_config, tcfg, run_config=run_config,
                        manifest_extra=_sumo_extra(), progress=update,
                    )  # fmt: skip
        except WorkerError as err:  # the checkpoint of the last update is on disk: say how to go on from it
            hint = (
                f"; nothing before the last checkpoint is lost: resume with `--resume {run_dir}`"
                if run_dir
                else ""
            )
            raise fail(_short(err) + hint) from None
        except (SumoError, ScenarioError, FileNotFoundError, FileExistsError, ValueError) as err:
            raise fail(_short(err)) from None
    console.print(
        f"{result.status}: {result.episodes_done} episodes in {result.run_dir}"
        + (
            ""
            if result.status == "completed"
            else f"; continue with `marl-hss-sumo train --resume {result.run_dir}`"
        ),
        highlight=False,
    )
    if result.best_eval:
        console.print(f"best evaluation: {_eval_line(result.best_eval)}", highlight=False)
    if result.status != "completed":  # interrupted: scripts must not mistake it for a finished run
        raise typer.Exit(143 if terminated else 130)  # 128 + SIGTERM / SIGINT, as a shell reports them


def _read_run(run: Path) -> dict:
    """The ``run`` part of RUN/config.json (scenario, shield), or a clear error."""
    path = RunDirectory(run).config_file
    if not path.is_file():
        raise fail(f"{run} is not a run directory (no config.json); give the folder `train` created")
    try:
        run_config = read_run_config(run).get("run", {})
        run = {"scenario": run_config["scenario"], "shield": run_config["shield"], **run_config}
    except (json.JSONDecodeError, KeyError, AttributeError, UnicodeDecodeError) as err:
        raise fail(f"{path} is not a marl-hss-sumo run config ({type(err).__name__}: {err})") from None
    from pydantic import ValidationError

    from marl_hss_sumo.scenario import Scenario, _format_errors

    try:  # here, before any worker builds an env from it
        Scenario.model_validate(run["scenario"])
    except ValidationError as err:
        raise fail(_format_errors(err, f"{path} (run.scenario)")) from None
    return run


def _note_another_shield(trained: dict, here: dict) -> None:
    """``evaluate --scenario`` takes that scenario's shield too; say so where it is not the run's (the barrier
    above all: a braking-barrier run evaluated on `moderate` would run the paper's barrier)."""
    changed = [f"{key} = {here.get(key)!r} here, {trained.get(key)!r} in training"
               for key in sorted(set(trained) | set(here)) if trained.get(key) != here.get(key)]  # fmt: skip
    if changed:
        keep = " ".join(f"--set shield.{key}={_set_value(trained[key])}" for key in sorted(trained)
                        if trained[key] != here.get(key))  # fmt: skip
        err_console.print(
            f"note: this scenario's shield differs from the run's ({'; '.join(changed)}); the evaluation uses this "
            f"scenario's. To evaluate with the run's shield, add {keep}",
            highlight=False,
        )


def _set_value(value) -> str:
    """A value as ``--set`` takes it: a string bare, anything else in JSON."""
    return value if isinstance(value, str) else json.dumps(value)


def _changed_scenario(scenario: dict, overrides: list[str], run: Path) -> dict:
    """A run's scenario with ``--set`` scenario keys applied and validated (the caller refused training keys)."""
    from pydantic import ValidationError

    from marl_hss_sumo.scenario import Scenario, _format_errors, apply_overrides

    try:
        return Scenario.model_validate(apply_overrides(scenario, overrides)).to_dict()
    except ScenarioError as err:
        raise fail(str(err)) from None
    except ValidationError as err:
        raise fail(_format_errors(err, f"{run}/config.json with --set {' '.join(overrides)}")) from None


def _eval_line(summary: dict) -> str:
    return ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in summary.items())


def _checkpoint_path(run: Path, checkpoint: str) -> Path:
    named = checkpoint in ("best", "last")
    path = RunDirectory(run).checkpoints / f"{checkpoint}.pt" if named else Path(checkpoint)
    if not path.is_file():
        raise fail(f"checkpoint {path} does not exist (use best, last or a path to a .pt file)")
    return path


@app.command()
def evaluate(
    run: Annotated[Path, typer.Argument(help="Run directory created by `train`.")],
    checkpoint: Annotated[str, typer.Option(help="best, last, or a path to a checkpoint file.")] = "best",
    episodes: Annotated[
        int, typer.Option(min=1, help="Evaluation episodes on fixed seeds training never saw.")
    ] = 100,
    fcd: Annotated[
        int,
        typer.Option(
            min=0, help="Write SUMO FCD and telemetry for the first K episodes (replay, plot-episode)."
        ),
    ] = 1,
    video: Annotated[int, typer.Option(min=0, help="Record the first K episodes as videos.")] = 0,
    video_format: VideoFormatOpt = "gif",
    workers: Annotated[int | None, typer.Option(min=1, help="Worker processes (default: CPU cores).")] = None,
    copies: CopiesOpt = None,
    stochastic: Annotated[bool, typer.Option(help="Sample actions instead of the greedy policy.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as one JSON object.")] = False,
    overrides: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            help="Evaluate on a changed scenario, e.g. --set traffic.spawn_noise=6 or --set "
            "'traffic.cav_count_draws=[[5,6],[5,6]]' (repeatable; written to evaluation/<checkpoint>-set-<hash>/).",
        ),
    ] = None,
    scenario: Annotated[
        str | None,
        typer.Option(
            "--scenario",
            "-s",
            help="Evaluate on this scenario (name or .toml; --set applies to it) instead of the run's own: any "
            "whose observation and actions are the training's (written to evaluation/<checkpoint>-on-<name>-<hash>/).",
        ),
    ] = None,
) -> None:
    """The paper's policy evaluation: average speed, crashes, min time headway, shield interventions, merges.

    Only the checkpoint's actor plays, so the scenario may have more or fewer CAVs, another density or spawn grid
    than the training's (--set, --scenario); its observation size, actions and feature scales must be the same."""
    from marl_hss_sumo.marl import evaluation

    _refuse_training_keys(overrides or [])
    cfg = _read_run(run)
    path = _checkpoint_path(run, checkpoint)
    if checkpoint in ("best", "last"):
        label = checkpoint
    else:  # a checkpoint from elsewhere must not overwrite this run's own evaluations
        digest = hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:8]
        label = f"ext-{path.parent.parent.name}-{path.stem}-{digest}"
    env_scenario = cfg["scenario"]
    # the env changes; provenance still checks the checkpoint against its own run
    if scenario is not None:
        env_scenario = scenario_or_exit(scenario, overrides).to_dict()
        _note_another_shield(cfg["scenario"]["shield"], env_scenario["shield"])
        resolved = json.dumps(env_scenario, sort_keys=True).encode()
        label += f"-on-{env_scenario['name']}-{hashlib.sha256(resolved).hexdigest()[:8]}"
    elif overrides:
        env_scenario = _changed_scenario(cfg["scenario"], overrides, run)
        label += "-set-" + hashlib.sha256(" ".join(overrides).encode()).hexdigest()[:8]
    out_dir = run / "evaluation" / label
    fcd_dir = out_dir / "fcd"
    if fcd:
        fcd_dir.mkdir(parents=True, exist_ok=True)

    def options(i: int, seed: int):
        chosen = {}
        if i < fcd:
            chosen["fcd_file"] = str(fcd_dir / f"episode-{i}.xml")
        if i < max(fcd, video):
            chosen["telemetry_file"] = str(out_dir / "telemetry" / f"episode-{i}.csv")
        if i < video:
            chosen["video_file"] = str(out_dir / "video" / f"episode-{i}.{video_format}")
        return chosen or None

    n_workers = _workers(workers)
    try:
        frame, summary = evaluation.evaluate_checkpoint(
            path, _env_factory(env_scenario, cfg["shield"]), heldout_seeds(episodes),
            n_workers, copies=_copies(copies, episodes, n_workers, env_scenario), deterministic=False if stochastic else None,
            options=options, run_config=cfg, observation=env_scenario.get("observation"),
        )  # fmt: skip
    except (SumoError, ValueError, WorkerError) as err:
        raise fail(_short(err)) from None
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic.write_text(out_dir / "episodes.csv", frame.to_csv(index=False))
    on = {"scenario": env_scenario["name"]} if scenario is not None else {}
    summary = strict_json.finite_or_null(
        {"checkpoint": str(path), **summary, "episodes": episodes, **on, "set": list(overrides or [])}
    )
    atomic.write_json(out_dir / "summary.json", summary)
    if as_json:
        print(strict_json.dumps(summary))
        return
    table = Table(title=f"evaluation of {path} on {episodes} held-out episodes")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for key, value in summary.items():
        table.add_row(key, f"{value:.4g}" if isinstance(value, float) else str(value))
    console.print(table)
    extras = (f", {fcd} FCD files (fcd/)" if fcd else "") + (f", {video} videos (video/)" if video else "")
    console.print(f"written: {out_dir}/episodes.csv, summary.json{extras}", highlight=False)


@app.command()
def replay(
    target: Annotated[Path, typer.Argument(help="An FCD file, or a run directory (with --episode).")],
    episode: Annotated[int, typer.Option(help="Episode k of RUN/evaluation/<checkpoint>/fcd/.")] = 0,
    checkpoint: Annotated[str, typer.Option(help="Which evaluation folder of the run.")] = "best",
    exact: Annotated[
        bool, typer.Option(help="Place cars with moveToXY (exact; the only way on SUMO < 1.20).")
    ] = False,
    gui: Annotated[bool, typer.Option(help="Open sumo-gui (--no-gui replays headless, as a check).")] = True,
    speed: Annotated[float, typer.Option(help="Playback speed: 1 = real time, 2 = twice as fast.")] = 1.0,
    screenshot: Annotated[
        Path | None,
        typer.Option(help="Save a PNG of the merge area (under Xvfb when there is no display) and exit."),
    ] = None,
    at: Annotated[
        float | None, typer.Option(help="With --screenshot: the time [s] (default: the end).")
    ] = None,
) -> None:
    """Replay an episode's FCD output in sumo-gui, at real time; the window stays open at the end."""
    from marl_hss_sumo.scenario import Scenario
    from marl_hss_sumo.sumo import replay as rp

    if target.is_dir():
        fcd = target / "evaluation" / checkpoint / "fcd" / f"episode-{episode}.xml"
        scenario = Scenario.model_validate(_read_run(target)["scenario"])
    else:
        fcd, scenario = target, load_scenario("moderate")  # the vehicle type is the same in every scenario
    if not fcd.is_file():
        raise fail(f"FCD file {fcd} does not exist; write one with `marl-hss-sumo evaluate RUN --fcd K`")
    try:
        install = find_sumo()
        if screenshot is not None:  # exact: the same on every SUMO version
            with rp.display():
                frames = rp.replay_exact(fcd, scenario, screenshot=screenshot, at=at)
            if not screenshot.is_file():
                raise SumoError(f"sumo-gui did not write {screenshot}")
            console.print(f"written: {screenshot} (after {frames} frames)", highlight=False)
        elif exact or not install.native_fcd_replay:
            frames = rp.replay_exact(fcd, scenario, gui=gui, speed=speed)
            console.print(f"replayed {frames} frames of {fcd}", highlight=False)
        else:
            raise typer.Exit(rp.launch_native(fcd, scenario, gui=gui, speed=speed))
    except SumoError as err:
        raise fail(str(err)) from None


@app.command("plot-episode")
def plot_episode(
    target: Annotated[
        Path, typer.Argument(help="A run directory (with --episode), a telemetry CSV, or an FCD file.")
    ],
    episode: Annotated[int, typer.Option(help="Episode k of RUN/evaluation/<checkpoint>/.")] = 0,
    checkpoint: Annotated[str, typer.Option(help="Which evaluation folder of the run.")] = "best",
    out: Annotated[
        Path | None, typer.Option(help="Output path without suffix (PNG and PDF are written).")
    ] = None,
) -> None:
    """One episode: the space-time diagram, every car's time headway, and the shield's interventions over time."""
    import pandas as pd

    from marl_hss_sumo.plots import episode_from_fcd, plot_episode

    if target.is_dir():
        folder = target / "evaluation" / checkpoint
        candidates = [
            folder / "telemetry" / f"episode-{episode}.csv",
            folder / "fcd" / f"episode-{episode}.xml",
        ]
    elif target.suffix == ".xml":  # its telemetry, when evaluate wrote one beside it, has the shield's events
        candidates = [target.parent.parent / "telemetry" / f"{target.stem}.csv", target]
    else:
        candidates = [target]
    source = next((path for path in candidates if path.is_file()), None)
    if source is None:
        raise fail(
            f"none of {', '.join(map(str, candidates))} exists; write one with "
            "`marl-hss-sumo evaluate RUN --fcd K` (or `stress --video K`)"
        )
    try:
        frame = episode_from_fcd(source) if source.suffix == ".xml" else pd.read_csv(source)
        written = plot_episode(frame, out or source.with_suffix(""), title=str(source))
    except (SumoError, ValueError, pd.errors.ParserError) as err:
        raise fail(str(err)) from None
    console.print(f"written: {', '.join(map(str, written))}", highlight=False)


@app.command()
def plot(
    runs: Annotated[
        list[Path],
        typer.Argument(
            help="A sweep directory (Figs. 5 and 6 per scenario), or run directories (runs with the same "
            "scenario and method are averaged)."
        ),
    ],
    out: Annotated[
        Path | None,
        typer.Option(help="Sweep: the folder for the figures (default: the sweep). Runs: the image file."),
    ] = None,
) -> None:
    """The paper's training figures: evaluation reward (Fig. 6, 95 % CI over seeds) and minimum time headway
    (Fig. 5, range over seeds) against training episodes."""
    from marl_hss_sumo.sweep import SWEEP_FILE

    try:
        if len(runs) == 1 and (runs[0] / SWEEP_FILE).is_file():
            from marl_hss_sumo.paper import plot_sweep

            written = plot_sweep(runs[0], out)
        else:
            from marl_hss_sumo.plots import plot_training

            written = [out or Path("training.png")]
            plot_training(runs, written[0])
    except (FileNotFoundError, ValueError, KeyError) as err:
        raise fail(str(err)) from None
    console.print(f"written: {', '.join(map(str, written))}", highlight=False)
