"""Grids of runs: `sweep` trains and evaluates them, `table` reads them into the paper's Table I."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Literal

import typer

from marl_hss_sumo.cli import SetOpt, app, console, err_console, fail
from marl_hss_sumo.marl.workers import usable_cpus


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
