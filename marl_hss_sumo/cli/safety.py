"""Safety audits: `stress` (one case) and `audit` (a grid of cases), over :mod:`marl_hss_sumo.audit`."""

from __future__ import annotations

import re
import sys
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from marl_hss_sumo import strict_json
from marl_hss_sumo.cli import (
    ScenarioOpt,
    SetOpt,
    VideoFormatOpt,
    _short,
    _workers,
    app,
    console,
    err_console,
    fail,
    scenario_or_exit,
)
from marl_hss_sumo.scenario import ScenarioError, ShieldMode
from marl_hss_sumo.shield.barriers.registry import NAMES as BARRIER_NAMES
from marl_hss_sumo.shield.params import Barrier
from marl_hss_sumo.sumo.locate import SumoError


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
    scenarios: Annotated[
        str | None,
        typer.Option(
            help="Comma-separated scenarios as a grid axis (e.g. mixed-light,mixed-moderate); "
            "instead of --scenario."
        ),
    ] = None,
    hdv_behaviours: Annotated[
        str | None,
        typer.Option(
            help="Comma-separated human-driver presets as a grid axis: cautious, normal, aggressive "
            "(traffic.hdv.behaviour; mixed scenarios only). Default: each scenario's own."
        ),
    ] = None,
    workers: Annotated[
        int | None, typer.Option(min=1, help="Worker processes (default: the CPUs this process may use).")
    ] = None,
    seed: Annotated[int, typer.Option(help="Episode k of every case uses seed SEED + k.")] = 0,
    out: Annotated[
        Path | None, typer.Option(help="Write audit.md, summary.json and episodes.csv into this folder.")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Safety audit over a grid: [scenario ×] [HDV preset ×] density × barrier × policy, with initial speeds of
    20-30 m/s and the largest spawn noise the scenario allows. Per case: collisions by kind and by who caused them
    (a CAV or a human driver), min time headway (episodes that start with h >= 0; the others are counted apart),
    infeasible QPs, comfort, the worst moment and the first collision of each cause."""
    from marl_hss_sumo.audit import (
        BARRIERS,
        DENSITIES,
        HDV_BEHAVIOURS,
        POLICIES,
        TRAINED,
        audit_markdown,
        grid,
        run_grid,
        trained_policy,
        write_audit,
    )  # fmt: skip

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
    axes = {"--scenarios": [""], "--hdv-behaviours": [""]}
    for option, text, allowed in (
        ("--scenarios", scenarios, None),
        ("--hdv-behaviours", hdv_behaviours, HDV_BEHAVIOURS),
    ):
        if text is None:
            continue
        items = list(dict.fromkeys(item.strip() for item in text.split(",") if item.strip()))
        bad = [item for item in items if allowed is not None and item not in allowed]
        if bad or not items:
            what = ", ".join(allowed) if allowed else "scenario names or .toml files"
            raise fail(f"{option} {text!r}: use a comma-separated list of {what}")
        axes[option] = items
    for name in axes["--scenarios"] if scenarios is not None else [scenario]:
        scenario_or_exit(name, overrides)  # a bad scenario or --set fails here, with its message
    trained = []
    for item in chosen["--policies"]:
        if item.startswith(TRAINED):
            try:
                trained.append(trained_policy(item))
            except ValueError as err:
                raise fail(f"--policies {item}: {_short(err)}") from None
    cases = grid(
        chosen["--densities"], chosen["--barriers"], chosen["--policies"], axes["--scenarios"],
        axes["--hdv-behaviours"],
    )  # fmt: skip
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
    markdown = audit_markdown(results, episodes, seed, elapsed, command.strip(), trained)
    if out is not None:
        write_audit(out, results, records, markdown)
    if as_json:
        print(strict_json.dumps({"elapsed_s": elapsed, "cases": [r.as_dict() for r in results]}))
        return
    console.print(markdown, markup=False, highlight=False, soft_wrap=True)
