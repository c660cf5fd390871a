"""SUMO's installation and network: `doctor`, `build-net`."""

from __future__ import annotations

import os
import sys
from typing import Annotated

import typer
from rich.table import Table

from marl_hss_sumo import strict_json
from marl_hss_sumo.cli import app, console, err_console, fail
from marl_hss_sumo.sumo.locate import SumoError, backend_available, find_sumo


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
