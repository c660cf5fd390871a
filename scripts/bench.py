"""The benchmarks, one command each: ``python scripts/bench.py COMMAND --help`` says what one measures.

    python scripts/bench.py env|shield|sim|train|floor|main-command|actor|copies|against|mixed [OPTIONS]

Each command measures the package's real path (the env, the shield, the trainer, the CLI) and prints a table;
what they share is in ``scripts/benchlib/``. An option that takes several values takes them as before, one after
the other (``--rows 1 8 80``) or repeated (``--rows 1 --rows 8``).
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path
from typing import Annotated

import typer

SCRIPTS = Path(__file__).resolve().parent
BENCHLIB = SCRIPTS / "benchlib"
sys.path.insert(0, str(SCRIPTS))  # benchlib, when run from anywhere

app = typer.Typer(
    help=__doc__.split("\n\n")[0],
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)


def _command(name: str):
    """A command whose help is the docstring of ``benchlib/<name>.py`` without its usage line (typer prints its
    own), read without importing the module: each command imports only what it measures."""
    module = BENCHLIB / f"{name.replace('-', '_')}.py"
    first, _, rest = ast.get_docstring(ast.parse(module.read_text())).partition("\n\n")
    if rest.lstrip().startswith("python "):
        rest = rest.partition("\n\n")[2]
    return app.command(name, help=f"{first}\n\n{rest}")


@_command("env")
def env_command(
    repeats: Annotated[int, typer.Option(help="Rounds over all variants (median reported).")] = 7,
    episodes: Annotated[int, typer.Option(help="8-CAV episodes per variant per round.")] = 3,
    no_cvxpy: Annotated[bool, typer.Option("--no-cvxpy", help="Skip (d).")] = False,
    no_breakdown: Annotated[
        bool, typer.Option("--no-breakdown", help="Skip the per-part breakdown.")
    ] = False,
) -> None:
    from benchlib.env import run

    run(repeats, episodes, cvxpy=not no_cvxpy, with_breakdown=not no_breakdown)


@_command("shield")
def shield_command(
    repeats: Annotated[int, typer.Option(help="Timed steps per cell (median reported).")] = 300,
    sizes: Annotated[list[int], typer.Option(help="Vehicles per step.")] = [1, 8, 32],  # noqa: B006
) -> None:
    from benchlib.shield import run

    run(repeats, sizes)


@_command("sim")
def sim_command(
    episodes: Annotated[int, typer.Option(help="Episodes (resets) to time.")] = 31,
    steps: Annotated[int, typer.Option(help="SUMO steps per episode.")] = 300,
) -> None:
    from benchlib.sim import run

    run(episodes, steps)


@_command("train")
def train_command(
    episodes: Annotated[int, typer.Option(help="Training episodes per measurement.")] = 400,
    workers: Annotated[list[int], typer.Option(help="Worker counts.")] = [1, 2],  # noqa: B006
    cavs: Annotated[list[str], typer.Option(help="CAVs per episode (given with no value: drawn).")] = [  # noqa: B006
        "2",
        "4",
        "8",
        "12",
    ],
    solvers: Annotated[list[str], typer.Option(help="shield.solver values to compare.")] = [  # noqa: B006
        "closed_form",
        "cvxpy",
    ],
    rss_episodes: Annotated[int, typer.Option(help="Episodes of the memory run (0: none).")] = 0,
    scenario: Annotated[str, typer.Option(help="Scenario name or .toml path.")] = "moderate",
    copies: Annotated[
        int | None, typer.Option(help="Episodes side by side per worker (default: as train).")
    ] = None,
) -> None:
    from benchlib.train import run

    run(
        episodes,
        workers,
        [int(n) for n in cavs if n],
        [s for s in solvers if s],
        rss_episodes,
        scenario,
        copies,
    )


@_command("floor")
def floor_command(
    episodes: Annotated[int, typer.Option(help="Episodes per measurement of the step costs.")] = 10,
    rounds: Annotated[int, typer.Option(help="Rounds (the best of each is reported).")] = 3,
    cores: Annotated[int, typer.Option(help="Cores the schedule's SUMO runs on.")] = 2,
    learner: Annotated[
        list[str],
        typer.Option(metavar="ExM", help="Cheaper updates to price: epochs x minibatches (no value: none)."),
    ] = ["2x5"],  # noqa: B006
    copies: Annotated[
        list[str],
        typer.Option(metavar="K", help="Episodes side by side to price the rollout at (no value: none)."),
    ] = ["10"],  # noqa: B006
) -> None:
    from benchlib.floor import run

    run(episodes, rounds, cores, [x for x in learner if x], [int(k) for k in copies if k])


@_command("main-command")
def main_command_command(
    train_args: Annotated[
        list[str] | None, typer.Argument(help="Extra arguments of `train` (after --).")
    ] = None,
    out: Annotated[
        Path | None, typer.Option(help="`train --out` (default: a temporary folder, removed).")
    ] = None,
) -> None:
    from benchlib.main_command import run

    raise typer.Exit(run(out, train_args or []))


@_command("actor")
def actor_command(
    rows: Annotated[list[int], typer.Option(help="Batch sizes (8 = one episode, 80 = 10 side by side).")] = [  # noqa: B006
        1,
        8,
        80,
    ],
    repeats: Annotated[int, typer.Option(help="Calls per timed round (best of 5 rounds).")] = 2000,
) -> None:
    from benchlib.actor import run

    run(rows, repeats)


@_command("copies")
def copies_command(
    copies_: Annotated[str, typer.Option("--copies", help="Comma-separated copy counts K.")] = "1,4,8,16",
    cars: Annotated[int, typer.Option(help="Cars per copy.")] = 8,
    steps: Annotated[int, typer.Option(help="Timed SUMO steps.")] = 300,
    gap: Annotated[
        float | None, typer.Option(help="m between copies (default 100; 0: on top of each other).")
    ] = None,
) -> None:
    from benchlib.copies import run

    run(copies_, cars, steps, gap)


@_command("against")
def against_command(
    rev: Annotated[str, typer.Argument(help="The commit to compare with.")],
    rounds: Annotated[int, typer.Option(help="Rounds, each timing both trees.")] = 4,
    episodes: Annotated[int, typer.Option(help="8-CAV episodes per pass.")] = 3,
    repeats: Annotated[int, typer.Option(help="Passes per timing (the best reported).")] = 7,
) -> None:
    from benchlib.against import run

    raise typer.Exit(run(rev, rounds, episodes, repeats))


@_command("mixed")
def mixed_command(
    shares: Annotated[list[float], typer.Option(help="traffic.hdv.share values; the first is the base.")] = [  # noqa: B006
        0.0,
        0.25,
        0.5,
        0.75,
    ],
    rounds: Annotated[int, typer.Option(help="Rounds over all shares (median reported).")] = 5,
    episodes: Annotated[int, typer.Option(help="Episodes per share per round (seeds 0 … N-1).")] = 8,
    scenario: Annotated[str, typer.Option(help="Scenario name or .toml path.")] = "moderate",
) -> None:
    from benchlib.mixed import run

    run(shares, rounds, episodes, scenario)


def spread_lists(argv: list[str], command) -> list[str]:
    """``--rows 1 8 80`` -> ``--rows 1 --rows 8 --rows 80`` for ``command``'s options that take several values,
    as the benchmarks have always been called; such an option given with no value -> ``--rows=`` (none)."""
    several = {name for p in command.params if getattr(p, "multiple", False) for name in p.opts}
    out: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        i += 1
        if arg == "--":
            return out + argv[i - 1 :]
        if arg not in several:
            out.append(arg)
            continue
        values = []
        while i < len(argv) and not argv[i].startswith("--"):
            values.append(argv[i])
            i += 1
        out += [f"{arg}={v}" for v in values] or [f"{arg}="]
    return out


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    group = typer.main.get_command(app)
    command = group.commands.get(argv[0]) if argv else None  # type: ignore[attr-defined]
    if command is not None:
        argv = [argv[0], *spread_lists(argv[1:], command)]
    group.main(argv, prog_name="bench.py")


if __name__ == "__main__":
    main()
