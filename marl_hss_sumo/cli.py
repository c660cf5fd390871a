"""The `marl-hss-sumo` command."""

from __future__ import annotations

import hashlib
import json
import os
import re
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Annotated, Literal

import typer
from rich.console import Console
from rich.table import Table

from marl_hss_sumo import atomic, strict_json
from marl_hss_sumo.marl.workers import MAX_AUTO_COPIES, WorkerError, default_copies, usable_cpus
from marl_hss_sumo.scenario import TRAINING_SECTIONS, ScenarioError, ShieldMode, load_scenario
from marl_hss_sumo.shield.barriers.registry import NAMES as BARRIER_NAMES
from marl_hss_sumo.shield.params import Barrier
from marl_hss_sumo.sumo.locate import SumoError, backend_available, find_sumo

app = typer.Typer(
    help="MARL-HSS on SUMO: safe multi-agent lane changing for CAVs at a highway on-ramp.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console()
err_console = Console(stderr=True)


def _version(value: bool) -> None:
    if value:
        from marl_hss_sumo import __version__

        console.print(f"marl-hss-sumo {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")
    ] = False,
) -> None:
    """MARL-HSS on SUMO: safe multi-agent lane changing for CAVs at a highway on-ramp."""


ScenarioOpt = Annotated[
    str, typer.Option("--scenario", "-s", help="Scenario name (light, moderate) or path to a .toml file.")
]
VideoFormatOpt = Annotated[
    Literal["gif", "mp4"],
    typer.Option(help="gif (needs nothing more) or mp4 (pip install 'marl-hss-sumo[video]')."),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        help="Override a setting: a scenario key (--set shield.barrier=braking), the learner (--set learner=mappo, "
        "the default) and its keys (--set mappo.lr_actor=3e-4) or train.* (--set train.eval_every=100); repeatable.",
    ),
]


def fail(message: str, code: int = 2) -> typer.Exit:
    err_console.print("[bold red]error:[/] ", end="", highlight=False)
    err_console.print(message, markup=False, highlight=False, soft_wrap=True)
    return typer.Exit(code)


def scenario_or_exit(scenario: str, overrides: list[str] | None):
    """The scenario with its ``--set`` keys; the learner's and ``train.*`` are refused: this command does not train."""
    _refuse_training_keys(overrides or [])
    try:
        return load_scenario(scenario, overrides or [])
    except (ScenarioError, FileNotFoundError) as err:
        raise fail(str(err)) from None


def _refuse_training_keys(overrides: list[str]) -> None:
    for item in overrides:
        head = item.split("=", 1)[0].strip().split(".", 1)[0]
        if head in TRAINING_SECTIONS:
            raise fail(
                f"--set {item}: {head} keys are settings of training (train, sweep), not of this command"
            )


def settings_or_exit(scenario: str, overrides: list[str] | None):
    from marl_hss_sumo.settings import resolve

    try:
        return resolve(scenario, overrides or [])
    except (ScenarioError, FileNotFoundError) as err:
        raise fail(str(err)) from None


@app.command()
def doctor(
    as_json: Annotated[
        bool, typer.Option("--json", help="Print one JSON object instead of a table.")
    ] = False,
) -> None:
    """Check the SUMO installation: version and source, binaries, Python backends, FCD replay support; and
    where numba caches the compiled kernels (a read-only filesystem is reported, not an error)."""
    report: dict[str, object] = {"python": sys.executable}
    problems: list[str] = []
    try:
        install = find_sumo()
    except SumoError as err:
        raise fail(str(err), code=1) from None
    report["sumo_home"] = str(install.home) if install.home else None
    report["source"] = install.source
    try:
        report["version"] = install.version_string
    except SumoError as err:
        problems.append(str(err))
        report["version"] = None
    report["binaries"] = {k: str(v) if v else None for k, v in install.binaries.items()}
    for name in ("sumo", "netconvert"):
        if install.binaries.get(name) is None:
            problems.append(
                f"`{name}` is missing: install SUMO with `pip install eclipse-sumo` or `apt-get install sumo`"
            )
    backends = {}
    for name in ("libsumo", "traci", "sumolib"):
        ok, where = backend_available(name) if name != "sumolib" else _sumolib_available()
        backends[name] = {"importable": ok, "where": where}
    report["backends"] = backends
    if not backends["libsumo"]["importable"]:  # the default backend; traci alone needs --set
        fallback = (
            " (traci works: add --set simulation.backend=traci)" if backends["traci"]["importable"] else ""
        )
        problems.append(backends["libsumo"]["where"] + fallback)
    if not backends["sumolib"]["importable"]:
        problems.append(backends["sumolib"]["where"])
    report["native_fcd_replay"] = install.native_fcd_replay if report["version"] else None
    from marl_hss_sumo.sumo.replay import display_status

    report["display"] = display_status()
    report["numba_cache"] = _numba_cache()
    report["problems"] = problems
    if as_json:
        print(strict_json.dumps(report, indent=2))
    else:
        table = Table(title="marl-hss-sumo doctor", show_header=False)
        table.add_row("python", sys.executable)
        table.add_row("SUMO", f"{report['version']} ({install.source}: {install.home})")
        for name, path in report["binaries"].items():
            table.add_row(name, path or "[red]missing[/]")
        for name, info in backends.items():
            table.add_row(
                f"import {name}", ("[green]yes[/] " if info["importable"] else "[red]no[/] ") + info["where"]
            )
        table.add_row("display (sumo-gui)", report["display"])
        table.add_row("numba cache", report["numba_cache"]["note"])
        replay = report["native_fcd_replay"]
        table.add_row(
            "FCD replay",
            "native (--device.fcd-replay.files)" if replay else "moveToXY script (SUMO < 1.20)",
        )
        console.print(table)
    if problems:
        for problem in problems:
            err_console.print("[bold red]problem:[/] ", end="", highlight=False)
            err_console.print(problem, markup=False, highlight=False, soft_wrap=True)
        raise typer.Exit(1)


def _numba_cache() -> dict[str, object]:
    """Where the compiled kernels are cached (``jit.cache_status``), with a note for the table: a read-only
    package folder and home are not a problem, but every new process then compiles again or uses a temp folder."""
    import marl_hss_sumo.env.merge_env
    import marl_hss_sumo.marl.mappo_actor
    import marl_hss_sumo.shield.barriers
    import marl_hss_sumo.sumo.simulation  # noqa: F401  (every module with kernels)
    from marl_hss_sumo.jit import cache_status

    status = cache_status()
    folders = status["folders"]
    where = os.path.commonpath(folders) if folders else "-"
    keep = "; set NUMBA_CACHE_DIR to a writable folder to keep them"
    status["note"] = {
        "cache": where,
        "temporary": f"{where} (a temporary folder: the package's and the user's cache folders are not "
        f"writable{keep})",
        "none": "none: no folder is writable, so every process compiles the kernels again (about 30 s of CPU)"
        + keep,
    }.get(status["how"], f"{where}; without a cache: {', '.join(status['uncached']) or '-'}{keep}")
    return status


def _sumolib_available() -> tuple[bool, str]:
    from marl_hss_sumo.sumo.locate import import_sumolib

    try:
        module = import_sumolib()
    except SumoError as err:
        return False, str(err)
    return True, str(module.__file__)


@app.command("build-net")
def build_net(
    force: Annotated[bool, typer.Option("--force", help="Rebuild even if a cached network exists.")] = False,
) -> None:
    """Build the 1420 m on-ramp network from networks/*.xml with netconvert (cached)."""
    from marl_hss_sumo.sumo.network import build_network

    try:
        built = build_network(force=force)
    except (SumoError, FileNotFoundError) as err:
        raise fail(str(err)) from None
    state = "cached" if built.from_cache else "built"
    console.print(f"{state}: {built.net_file} (SUMO {built.sumo_version})", highlight=False)


@app.command()
def stress(
    scenario: ScenarioOpt = "moderate",
    overrides: SetOpt = None,
    policy: Annotated[
        str | None,
        typer.Option(
            help="Built-in policy: random; aggressive (always faster, merge asap; the default); adversarial (hard "
            "braking at random moments, lane changes whenever possible, faster/slower in alternation)."
        ),
    ] = None,
    checkpoint: Annotated[
        str | None,
        typer.Option(
            help="Drive the cars with a trained actor instead: a run directory (its best checkpoint) or a "
            "checkpoint in one (RUN/checkpoints/last.pt). The scenario may have other CAV counts, densities or "
            "spawn grids than the training's; its observation and actions must be the same."
        ),
    ] = None,
    stochastic: Annotated[
        bool, typer.Option(help="With --checkpoint: sample actions instead of the greedy policy.")
    ] = False,
    episodes: Annotated[int, typer.Option(min=1, help="Number of seeded episodes.")] = 50,
    shield: Annotated[
        ShieldMode, typer.Option(help="hss (Hybrid Safety Shield) or none (unsafe baseline).")
    ] = "hss",
    barrier: Annotated[
        Barrier | None,
        typer.Option(help=f"Shield barrier: {' or '.join(BARRIER_NAMES)} (default: the scenario's)."),
    ] = None,
    seed: Annotated[int, typer.Option(help="Episode k uses seed SEED + k.")] = 0,
    video: Annotated[
        int, typer.Option(min=0, help="Record the first K episodes as videos into --video-dir.")
    ] = 0,
    video_dir: Annotated[Path, typer.Option(help="Where --video writes.")] = Path("videos"),
    video_format: VideoFormatOpt = "gif",
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Safety audit of one case: seeded episodes with a built-in policy or a trained actor; collisions, headways,
    interventions, comfort, and the worst moment (seed, step, car, place, leader)."""
    from marl_hss_sumo.audit import POLICIES, TRAINED, run_audit, trained_policy
    from marl_hss_sumo.env.merge_env import MergeEnv

    if checkpoint is not None and policy is not None:
        raise fail("give --policy or --checkpoint, not both")
    if stochastic and checkpoint is None:
        raise fail("--stochastic samples a trained actor's actions: give --checkpoint too")
    if checkpoint is None and (policy or "aggressive") not in POLICIES:
        raise fail(f"--policy {policy!r}: use one of {', '.join(POLICIES)}")
    if barrier is not None:
        overrides = [*(overrides or []), f"shield.barrier={barrier}"]
    config = scenario_or_exit(scenario, overrides)
    chosen = policy or "aggressive"
    if checkpoint is not None:
        try:
            chosen = trained_policy(f"{TRAINED}{checkpoint}{':stochastic' if stochastic else ''}")
        except ValueError as err:
            raise fail(f"--checkpoint: {_short(err)}") from None
    name = chosen if isinstance(chosen, str) else chosen.name
    label = re.sub(r"[^A-Za-z0-9_.+-]+", "-", name).strip("-")  # a file name's part
    case = f"{config.name}-{shield}-{config.shield.barrier if shield == 'hss' else 'unshielded'}-{label}"

    def options(k: int, episode_seed: int) -> dict | None:
        if k >= video:
            return None
        stem = video_dir / f"{case}-seed{episode_seed}"
        return {"video_file": f"{stem}.{video_format}", "telemetry_file": f"{stem}.csv"}

    try:
        env = MergeEnv(config, shield=shield)
        try:
            result = run_audit(env, chosen, episodes, seed, comfort=True, options=options)
        finally:
            env.close()
    except (SumoError, ValueError) as err:
        raise fail(_short(err)) from None
    if video:
        console.print(
            f"videos: {video_dir}/{case}-seed*.{video_format} (and the telemetry CSVs)", highlight=False
        )
    if as_json:
        print(strict_json.dumps(result.as_dict()))
        return
    if not isinstance(chosen, str):
        console.print(chosen.describe(), highlight=False)
    table = Table(title=f"stress: {config.name}, shield {shield}, policy {name}, {episodes} episodes")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for key, value in result.as_dict().items():
        if key in ("overrides", "case"):
            continue
        table.add_row(key, f"{value:.4g}" if isinstance(value, float) else str(value))
    console.print(table)


def _audit_markdown(results, episodes: int, seed: int, elapsed: float, command: str, trained=()) -> str:
    lines = [
        f"`{command}`: {len(results)} cases × {episodes} episodes (seeds {seed}–{seed + episodes - 1}), "
        f"{elapsed:.0f} s wall.",
        "",
        *([*(f"- {policy.describe()}" for policy in trained), ""] if trained else []),
        "| case | collisions (rear-end/side/lane-end) | episodes with a collision | min TH [s] | infeasible QPs "
        "| unsafe starts | LC steps past the border despite a failed check | speed [m/s] | merge rate | max decel [m/s²] "
        "| RMS jerk [m/s³] | worst moment |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        k = r.crash_kinds
        where = _moment_text(r.worst)
        lines.append(
            f"| {r.case} | {r.collisions} ({k['rear-end']}/{k['side']}/{k['lane-end']}) | "
            f"{r.episodes_with_collision} | {r.min_time_headway:.3f} | {r.infeasible_qps} | {r.unsafe_starts} | "
            f"{r.commits_despite_check} | "
            f"{r.avg_speed:.2f} | {r.merge_rate:.3f} | {r.max_decel:.1f} | {r.rms_jerk:.1f} | {where} |"
        )
    infeasible = [r for r in results if r.first_infeasible is not None]
    if infeasible:
        lines += ["", "First infeasible QP per case (TH at that policy step):", ""]
        lines += [f"- {r.case}: {_moment_text(r.first_infeasible)}" for r in infeasible]
    return "\n".join(lines) + "\n"


def _moment_text(w) -> str:
    if w is None:
        return "-"
    return (
        f"seed {w.seed}, step {w.step}, {w.car} at x = {w.x:.1f} m, y = {w.y:.2f} m ({w.lane}), {w.speed:.1f} m/s "
        f"behind {w.leader} ({w.leader_speed:.1f} m/s, gap {w.gap:.2f} m), TH {w.time_headway:.3f} s"
    )


@app.command()
def audit(
    scenario: ScenarioOpt = "moderate",
    overrides: SetOpt = None,
    episodes: Annotated[
        int, typer.Option(min=1, help="Seeded episodes per case (every case runs the same seeds).")
    ] = 560,
    densities: Annotated[
        str, typer.Option(help="Comma-separated: moderate (the scenario's counts), dense (10-12 CAVs).")
    ] = "moderate,dense",
    barriers: Annotated[
        str,
        typer.Option(help=f"Comma-separated: {', '.join(BARRIER_NAMES)}, none (the unshielded baseline)."),
    ] = ",".join((*BARRIER_NAMES, "none")),
    policies: Annotated[
        str,
        typer.Option(
            help="Comma-separated: random, aggressive, adversarial, and trained:RUN (a run directory's best "
            "checkpoint, or trained:RUN/checkpoints/last.pt; greedy, or sampling with trained:RUN:stochastic)."
        ),
    ] = "random,aggressive,adversarial",
    workers: Annotated[
        int | None, typer.Option(min=1, help="Worker processes (default: the CPUs this process may use).")
    ] = None,
    seed: Annotated[int, typer.Option(help="Episode k of every case uses seed SEED + k.")] = 0,
    out: Annotated[
        Path | None, typer.Option(help="Write audit.md, summary.json and episodes.csv into this folder.")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Safety audit over a grid: density × barrier × policy, with initial speeds of 20-30 m/s and the largest spawn
    noise the scenario allows. Per case: collisions by kind, min time headway (episodes that start with h >= 0;
    the others are counted apart), infeasible QPs, comfort, and the worst moment."""
    from marl_hss_sumo.audit import BARRIERS, DENSITIES, POLICIES, TRAINED, grid, run_grid, trained_policy

    chosen = {}
    for option, text, allowed in (
        ("--densities", densities, tuple(DENSITIES)),
        ("--barriers", barriers, BARRIERS),
        ("--policies", policies, (*POLICIES, f"{TRAINED}RUN")),
    ):
        items = list(dict.fromkeys(item.strip() for item in text.split(",") if item.strip()))
        trained_ok = option == "--policies"
        bad = [
            item for item in items if item not in allowed and not (trained_ok and item.startswith(TRAINED))
        ]
        if bad or not items:
            raise fail(f"{option} {text!r}: use a comma-separated list of {', '.join(allowed)}")
        chosen[option] = items
    scenario_or_exit(scenario, overrides)  # a bad scenario or --set fails here, with its message
    trained = []
    for item in chosen["--policies"]:
        if item.startswith(TRAINED):
            try:
                trained.append(trained_policy(item))
            except ValueError as err:
                raise fail(f"--policies {item}: {_short(err)}") from None
    cases = grid(chosen["--densities"], chosen["--barriers"], chosen["--policies"])
    n_workers = _workers(workers)
    start = time.perf_counter()
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn("[bold]audit"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        console=err_console, transient=True, disable=as_json,
    ) as bar:  # fmt: skip
        task = bar.add_task("audit", total=len(cases) * episodes)
        try:
            results, records = run_grid(
                scenario, cases, episodes, seed=seed, workers=n_workers, extra_overrides=overrides or [],
                progress=lambda done, total: bar.update(task, completed=done), trained=trained,
            )  # fmt: skip
        except (SumoError, ScenarioError, ValueError) as err:  # a case fails before any worker starts
            raise fail(str(err)) from None
    elapsed = time.perf_counter() - start
    command = "marl-hss-sumo audit " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["audit"] else "audit"
    markdown = _audit_markdown(results, episodes, seed, elapsed, command.strip(), trained)
    if out is not None:
        _write_audit(out, results, records, markdown)
    if as_json:
        print(strict_json.dumps({"elapsed_s": elapsed, "cases": [r.as_dict() for r in results]}))
        return
    console.print(markdown, markup=False, highlight=False, soft_wrap=True)


def _write_audit(out: Path, results, records, markdown: str) -> None:
    import dataclasses

    import pandas as pd

    out.mkdir(parents=True, exist_ok=True)
    atomic.write_text(out / "audit.md", markdown)
    atomic.write_json(out / "summary.json", [r.as_dict() for r in results])
    rows = []
    for label, recs in records.items():
        for r in recs:
            row = {
                "case": label,
                **{k: v for k, v in dataclasses.asdict(r).items() if k not in ("worst", "first_infeasible")},
            }
            for name in ("worst", "first_infeasible"):
                moment = getattr(r, name)
                for key, value in (dataclasses.asdict(moment) if moment is not None else {}).items():
                    if key != "seed":
                        row[f"{name}_{key}"] = value
            row.update({f"kind_{k}": v for k, v in row.pop("crash_kinds").items()})
            rows.append(row)
    atomic.write_text(out / "episodes.csv", pd.DataFrame(rows).to_csv(index=False))


# ---------------------------------------------------------------------------------------------------------------
# training, evaluation, replay, plots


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


def _short(err: Exception) -> str:
    """One line for the command line; a worker error: the worker and its exception's type and message."""
    if isinstance(err, WorkerError):  # the worker's exception type and message, not its traceback's last line
        return err.summary.strip().splitlines()[0]
    return str(err).strip()


_SLUG = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")  # a run directory's name: one folder, never a path


def _copies(requested: int | None, episodes: int, workers: int) -> int:
    return requested if requested is not None else default_copies(episodes, workers)


CopiesOpt = Annotated[
    int | None,
    typer.Option(
        min=1,
        help="Episodes each worker plays side by side in one SUMO, on copies of the road (default: a batch's "
        f"share of each worker, at most {MAX_AUTO_COPIES}). Changes nothing but the wall time.",
    ),
]


def _workers(requested: int | None) -> int:
    """The worker count: the CPUs this process may use by default, and never more (more only oversubscribes;
    the count changes nothing but the wall time)."""
    usable = usable_cpus()
    if requested is None:
        return usable
    if requested > usable:
        err_console.print(
            f"note: --workers {requested} capped at {usable}, the CPUs this process may use (os.sched_getaffinity)",
            highlight=False,
        )
        return usable
    return requested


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
    import signal

    from marl_hss_sumo.marl import trainer as tr

    # SIGTERM (Slurm, Ray, `docker stop`) stops like Ctrl-C: the trainer keeps the last update's checkpoint
    terminated: list[int] = []

    def _terminate(signum, frame) -> None:
        terminated.append(signum)
        raise KeyboardInterrupt

    previous_handler = signal.signal(signal.SIGTERM, _terminate)
    run_dir: Path | None = resume
    try:
        if resume is not None:
            run = _read_run(resume)
            factory = _env_factory(run["scenario"], run["shield"])
            total = episodes or int(tr.read_run_config(resume)["train"]["episodes"])
            bar, update = _progress_printer(total)
            with bar:
                n_workers = _workers(workers)
                per_update = int(tr.read_run_config(resume)["train"]["episodes_per_update"])
                result = tr.resume(
                    resume,
                    factory,
                    workers=n_workers,
                    copies=_copies(copies, per_update, n_workers),
                    episodes=episodes,
                    manifest_extra=_sumo_extra(),
                    progress=update,
                )
        else:
            settings = settings_or_exit(scenario, overrides)
            config = settings.scenario
            if name is not None and not _SLUG.fullmatch(name):
                raise fail(
                    f"--name {name!r}: use letters, digits, '.', '_' and '-' only (a folder inside --out)"
                )
            flags = {
                "episodes": episodes, "episodes_per_update": episodes_per_update, "eval_every": eval_every,
                "eval_episodes": eval_episodes, "seed": seed,
            }  # fmt: skip
            schedule = _schedule(flags, settings.train)
            run_name = name or f"{config.name}-{shield}-seed{schedule.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
            run_dir = out / run_name
            n_workers = _workers(workers)
            tcfg = tr.TrainConfig(
                **{**asdict(schedule), "workers": n_workers, "run_dir": str(run_dir),
                   "copies": _copies(copies, schedule.episodes_per_update, n_workers)}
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
    finally:
        signal.signal(signal.SIGTERM, previous_handler)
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


def _schedule(flags: dict, from_set: dict):
    """The TrainConfig of the command's options and its ``--set train.*`` keys (the same key twice, differently,
    is an error)."""
    from marl_hss_sumo.marl.trainer import TrainConfig
    from marl_hss_sumo.settings import checked

    given = {k: v for k, v in flags.items() if v is not None}
    for key in sorted(set(given) & set(from_set)):
        if given[key] != from_set[key]:
            raise fail(
                f"--{key.replace('_', '-')} {given[key]} and --set train.{key}={from_set[key]} disagree; give one"
            )
    try:
        return checked(TrainConfig, {**given, **from_set}, "train")
    except ScenarioError as err:
        raise fail(str(err)) from None


def _read_run(run: Path) -> dict:
    """The ``run`` part of RUN/config.json (scenario, shield), or a clear error."""
    path = run / "config.json"
    if not path.is_file():
        raise fail(f"{run} is not a run directory (no config.json); give the folder `train` created")
    try:
        run_config = json.loads(path.read_text()).get("run", {})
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
    path = run / "checkpoints" / f"{checkpoint}.pt" if checkpoint in ("best", "last") else Path(checkpoint)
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
    from marl_hss_sumo.marl import trainer as tr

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
        frame, summary = tr.evaluate_checkpoint(
            path, _env_factory(env_scenario, cfg["shield"]), tr.heldout_seeds(episodes),
            n_workers, copies=_copies(copies, episodes, n_workers), deterministic=False if stochastic else None,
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


def _csv_list(text: str, what: str) -> list[str]:
    values = [v.strip() for v in text.split(",") if v.strip()]
    if not values:
        raise fail(f"{what}: give at least one value, comma-separated")
    return values


@app.command()
def sweep(
    scenarios: Annotated[str, typer.Option(help="Scenarios, comma-separated (names or .toml paths).")] = (
        "light,moderate"
    ),
    shields: Annotated[str, typer.Option(help="Shield modes, comma-separated: hss, none.")] = "hss,none",
    seeds: Annotated[str, typer.Option(help="Run seeds, comma-separated, or a range such as 0-2.")] = "0-2",
    grid: Annotated[
        list[str] | None,
        typer.Option(
            help="A setting to vary, KEY=V1,V2 (any --set key), e.g. shield.barrier=paper,braking; repeatable "
            "(the unshielded baseline skips shield.* keys)."
        ),
    ] = None,
    episodes: Annotated[
        int | None, typer.Option(min=1, help="Training episodes per cell (default 20,000, the paper's).")
    ] = None,
    heldout: Annotated[
        int, typer.Option(min=1, help="Held-out evaluation episodes of each cell's best checkpoint.")
    ] = 100,
    cpus_per_cell: Annotated[
        int | None, typer.Option(min=1, help="CPUs (rollout workers) per cell (default: 2, or 1 on one CPU).")
    ] = None,
    out: Annotated[
        Path, typer.Option(help="The sweep directory (started again: finished cells are skipped).")
    ] = (Path("runs/sweep")),
    executor: Annotated[
        Literal["ray", "local"],
        typer.Option(help="ray: one Ray task per cell; local: cells in parallel here."),
    ] = "ray",
    address: Annotated[
        str | None,
        typer.Option(
            help="Join this Ray cluster (e.g. auto, or HOST:6379) instead of a local one (which listens on "
            "127.0.0.1 only); it must run with Ray's token authentication (docs/reliability.md, Security)."
        ),
    ] = None,
    allow_unauthenticated_ray: Annotated[
        bool,
        typer.Option(
            "--allow-unauthenticated-ray",
            help="Start or join a Ray cluster without token authentication (RAY_AUTH_MODE=disabled, which must "
            "then be set here too): only on a trusted private network, where anyone who reaches its ports runs "
            "any code.",
        ),
    ] = False,
    dry_run: Annotated[bool, typer.Option(help="List the cells and exit.")] = False,
    overrides: SetOpt = None,
) -> None:
    """Train and evaluate a grid of runs (scenarios × shields × --grid × seeds) on Ray or here.

    Each cell trains (the full schedule by default), then evaluates its best checkpoint on the held-out seeds.
    A cell is named by a hash of its resolved settings and the code's version: started again, the sweep skips
    finished cells and resumes interrupted ones from their checkpoints. Then `marl-hss-sumo table OUT` and
    `marl-hss-sumo plot OUT`."""
    from marl_hss_sumo import sweep as sw

    shield_list = _csv_list(shields, "--shields")
    bad = sorted(set(shield_list) - {"hss", "none"})
    if bad:
        raise fail(f"--shields: unknown shield mode(s) {', '.join(bad)}; use hss and/or none")
    try:
        extra = list(overrides or []) + ([f"train.episodes={episodes}"] if episodes else [])
        cells = sw.expand(
            _csv_list(scenarios, "--scenarios"), shield_list, _seeds(seeds), sw.parse_grid(grid or []), extra,
            heldout,
        )  # fmt: skip
    except sw.SweepError as err:
        raise fail(str(err)) from None
    cpus = cpus_per_cell or min(2, usable_cpus())
    console.print(f"sweep {out}: {len(cells)} cells, {cpus} CPUs each, executor {executor}", highlight=False)
    for cell in cells:
        state = "done" if sw.finished_record(out / sw.RUNS / cell.name(), cell.key()) else "to run"
        console.print(f"  {cell.name()}  [{state}]", highlight=False, markup=False)
    if dry_run:
        return

    def on_done(record: dict, finished: int, total: int) -> None:
        if "error" in record:
            err_console.print(
                f"[{finished}/{total}] {record['name']}: FAILED: {record['error']}", highlight=False
            )
            return
        h = record["heldout"]
        console.print(
            f"[{finished}/{total}] {record['name']}: {record['train_wall_s']:.0f} s training; held-out "
            f"{h['avg_speed_mean']:.2f} m/s, {h['crash_count']:.0f} crashed, min TH {h['min_time_headway_min']:.3f} s",
            highlight=False,
        )

    try:
        records = sw.run_sweep(cells, out, cpus=cpus, executor=executor, address=address, on_done=on_done,
                               command=sys.argv, allow_unauthenticated_ray=allow_unauthenticated_ray)  # fmt: skip
    except sw.SweepError as err:
        raise fail(str(err)) from None
    except KeyboardInterrupt:
        raise fail(
            "interrupted; run the same command again to continue (finished cells are kept)", 130
        ) from None
    failed = [r for r in records if "error" in r]
    if failed:
        raise fail(
            f"{len(failed)} of {len(records)} cells failed (see {out / sw.LOGS}); run again to retry them"
        )
    console.print(f"all {len(records)} cells done: `marl-hss-sumo table {out}` and `marl-hss-sumo plot {out}`",
                  highlight=False)  # fmt: skip


def _seeds(text: str) -> list[int]:
    seeds: list[int] = []
    for part in _csv_list(text, "--seeds"):
        low, _, high = part.partition("-")
        if not low.isdigit() or (high and not high.isdigit()):
            raise fail(f"--seeds {text!r}: use integers and ranges, e.g. 0,1,2 or 0-4")
        seeds += list(range(int(low), int(high or low) + 1))
    return sorted(set(seeds))


@app.command()
def table(
    sweep_dir: Annotated[Path, typer.Argument(help="A sweep directory (made by `marl-hss-sumo sweep`).")],
    out: Annotated[
        Path | None, typer.Option(help="Folder for table.md / table.csv (default: the sweep).")
    ] = None,
) -> None:
    """The paper's Table I from a sweep: per scenario × method, the mean and 95 % bootstrap CI over seeds of
    average speed, crashed episodes per 100, min time headway, interventions, merge rate and the best
    checkpoint's episode, beside the paper's values."""
    from marl_hss_sumo.paper import write_table

    try:
        md, csv_path, markdown = write_table(sweep_dir, out)
    except (FileNotFoundError, KeyError, ValueError) as err:
        raise fail(str(err)) from None
    print(markdown)
    console.print(f"written: {md}, {csv_path}", highlight=False)


def run() -> None:
    """The console entry point: the app, with the errors that reach the top turned into one line each (the
    commands catch what they expect; this is the net under them)."""
    try:
        app()
    except OSError as err:  # a full disk, a folder that cannot be written
        where = f"{err.filename}: " if getattr(err, "filename", None) else ""
        reason = err.strerror or str(err)
        raise SystemExit(
            _one_line(f"{where}{reason} ({type(err).__name__}); fix that and run the command again")
        ) from None
    except Exception as err:
        from pydantic import ValidationError

        if isinstance(err, ValidationError):  # a config the commands did not validate themselves
            from marl_hss_sumo.scenario import _format_errors

            raise SystemExit(_one_line(_format_errors(err, err.title))) from None
        if type(err).__name__ in ("TraCIException", "FatalTraCIError"):  # libsumo's and traci's own types
            message = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise SystemExit(
                _one_line(f"SUMO stopped: {message}; a training run can continue with `train --resume RUN`")
            ) from None
        raise


def _one_line(message: str) -> int:
    fail(message)
    return 2


if __name__ == "__main__":
    run()
