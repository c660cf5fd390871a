"""The `marl-hss-sumo` command."""

from __future__ import annotations

import json
import sys
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from marl_hss_sumo.scenario import ScenarioError, load_scenario
from marl_hss_sumo.sumo.locate import SumoError, backend_available, find_sumo

app = typer.Typer(
    help="MARL-HSS on SUMO: safe multi-agent lane changing for CAVs at a highway on-ramp.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console()
err_console = Console(stderr=True)

ScenarioOpt = Annotated[
    str, typer.Option("--scenario", "-s", help="Scenario name (light, moderate) or path to a .toml file.")
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override a scenario key, e.g. --set shield.barrier=braking (repeatable)."),
]


def fail(message: str, code: int = 2) -> typer.Exit:
    err_console.print(f"[bold red]error:[/] {message}", highlight=False)
    return typer.Exit(code)


def scenario_or_exit(scenario: str, overrides: list[str] | None):
    try:
        return load_scenario(scenario, overrides or [])
    except (ScenarioError, FileNotFoundError) as err:
        raise fail(str(err)) from None


@app.command()
def doctor(
    as_json: Annotated[
        bool, typer.Option("--json", help="Print one JSON object instead of a table.")
    ] = False,
) -> None:
    """Check the SUMO installation: version and source, binaries, Python backends, FCD replay support."""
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
    if not backends["libsumo"]["importable"] and not backends["traci"]["importable"]:
        problems.append(backends["libsumo"]["where"])
    if not backends["sumolib"]["importable"]:
        problems.append(backends["sumolib"]["where"])
    report["native_fcd_replay"] = install.native_fcd_replay if report["version"] else None
    report["problems"] = problems
    if as_json:
        print(json.dumps(report, indent=2))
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
        replay = report["native_fcd_replay"]
        table.add_row(
            "FCD replay",
            "native (--device.fcd-replay.files)" if replay else "moveToXY script (SUMO < 1.20)",
        )
        console.print(table)
    if problems:
        for problem in problems:
            err_console.print(f"[bold red]problem:[/] {problem}", highlight=False)
        raise typer.Exit(1)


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
        str, typer.Option(help="Built-in policy: random, or aggressive (always faster, merge asap).")
    ] = "aggressive",
    episodes: Annotated[int, typer.Option(min=1, help="Number of seeded episodes.")] = 50,
    shield: Annotated[
        str, typer.Option(help="hss (Hybrid Safety Shield) or none (unsafe baseline).")
    ] = "hss",
    barrier: Annotated[
        str | None, typer.Option(help="Shield barrier: paper or braking (default: the scenario's).")
    ] = None,
    seed: Annotated[int, typer.Option(help="Episode k uses seed SEED + k.")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Safety audit: run seeded episodes with a built-in policy and count collisions, headways, interventions."""
    from marl_hss_sumo.env.audit import POLICIES, run_audit
    from marl_hss_sumo.env.merge_env import MergeEnv

    if policy not in POLICIES:
        raise fail(f"--policy {policy!r}: use one of {', '.join(POLICIES)}")
    if shield not in ("hss", "none"):
        raise fail(f"--shield {shield!r}: use hss or none")
    if barrier is not None:
        if barrier not in ("paper", "braking"):
            raise fail(f"--barrier {barrier!r}: use paper or braking")
        overrides = [*(overrides or []), f"shield.barrier={barrier}"]
    config = scenario_or_exit(scenario, overrides)
    try:
        env = MergeEnv(config, shield=shield)
        result = run_audit(env, policy, episodes, seed)
        env.close()
    except SumoError as err:
        raise fail(str(err)) from None
    if as_json:
        print(json.dumps(result.as_dict()))
        return
    table = Table(title=f"stress: {config.name}, shield {shield}, policy {policy}, {episodes} episodes")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for key, value in result.as_dict().items():
        table.add_row(key, f"{value:.4g}" if isinstance(value, float) else str(value))
    console.print(table)


if __name__ == "__main__":
    app()
