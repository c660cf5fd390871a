"""The `marl-hss-sumo` command: the Typer app, its error net (:func:`run`) and the options and helpers the
command families share. Each family is one module that adds its commands to :data:`app`:

- :mod:`.sumo_tools`: doctor, build-net;
- :mod:`.safety`: stress, audit;
- :mod:`.training`: train, evaluate, replay, plot-episode, plot;
- :mod:`.sweeps`: sweep, table.

A new command is a function with ``@app.command()`` in its family's module (or a new module listed at the end
of this file); the work it does belongs in a library function that a test can call without the CLI."""

from __future__ import annotations

from typing import Annotated, Any, Literal

import typer
from rich.console import Console

from marl_hss_sumo.marl.workers import MAX_AUTO_COPIES, WorkerError, default_copies, usable_cpus
from marl_hss_sumo.scenario import TRAINING_SECTIONS, ScenarioError, load_scenario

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
    str,
    typer.Option(
        "--scenario",
        "-s",
        help="Scenario name (light, moderate; mixed traffic: mixed-light, mixed-moderate, mixed-moderate-aggressive) or path to a .toml file.",
    ),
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


def _short(err: Exception) -> str:
    """One line for the command line; a worker error: the worker and its exception's type and message."""
    if isinstance(err, WorkerError):  # the worker's exception type and message, not its traceback's last line
        return err.summary.strip().splitlines()[0]
    return str(err).strip()


def _copies(requested: int | None, episodes: int, workers: int, scenario: Any = None) -> int:
    """The copies of the road each worker plays: ``requested``, or the default; one for a ``scenario`` (a
    Scenario or its dict) whose episodes cannot be played side by side (``scenario.one_copy_only``)."""
    from marl_hss_sumo.scenario import Scenario, one_copy_only

    if scenario is not None:
        reason = one_copy_only(Scenario.model_validate(scenario) if isinstance(scenario, dict) else scenario)
        if reason:
            if requested not in (None, 1):
                raise fail(f"--copies {requested}: {reason}")
            return 1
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


# the families add their commands in this order, which is the order of `--help`
# isort: off
from marl_hss_sumo.cli import sumo_tools  # noqa: E402, F401
from marl_hss_sumo.cli import safety  # noqa: E402, F401
from marl_hss_sumo.cli import training  # noqa: E402, F401
from marl_hss_sumo.cli import sweeps  # noqa: E402, F401
# isort: on
