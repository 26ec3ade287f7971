"""The ``tipseg`` command line: thin verbs that parse arguments, call the library and print.

Bad input is reported as one line naming the file and the problem, with exit code 2
(``--debug`` shows the traceback). ``tipseg bench <what> --json`` prints one JSON object on stdout.
"""

from __future__ import annotations

import json
import sys

import typer

from tipseg.errors import TipsegError

app = typer.Typer(
    name="tipseg",
    help="Kinematics-guided segmentation of robotic surgical instrument tips.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
bench_app = typer.Typer(help="Benchmarks; each prints one JSON object with --json.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")

_state = {"debug": False}


@app.callback()
def _root(debug: bool = typer.Option(False, "--debug", help="Show tracebacks for errors.")):
    _state["debug"] = debug


def emit_json(obj: dict) -> None:
    """Print one JSON object on stdout (the bench contract)."""
    sys.stdout.write(json.dumps(obj, indent=None, sort_keys=False) + "\n")
    sys.stdout.flush()


def main() -> None:
    """Entry point of the ``tipseg`` script."""
    debug = "--debug" in sys.argv
    try:
        app()
    except TipsegError as err:
        if debug:
            raise
        typer.echo(f"error: {err}", err=True)
        sys.exit(2)


# ---------------------------------------------------------------------------------------------------
# Verbs. Each is thin: parse, call the library, print. Heavy imports happen inside the verb.
# ---------------------------------------------------------------------------------------------------


@app.command("validate")
def validate_cmd(
    dataset: str = typer.Argument(..., help="Dataset folder (holds dataset.yaml)."),
    tolerance: float = typer.Option(0.15, "--tolerance", min=0.0, help="Max frame-kinematics time gap in seconds."),
    no_instruments: bool = typer.Option(False, "--no-instruments", help="Skip loading the instrument models."),
):
    """Check a dataset and list every problem (file and line / field), exit 2; else print a summary.

    Example: tipseg validate data/synthetic
    """
    from tipseg.data.validate import validate_dataset

    report = validate_dataset(dataset, tolerance_s=tolerance, check_instruments=not no_instruments)
    if not report.ok:
        for p in report.problems:
            typer.echo(str(p))
        typer.echo(f"{len(report.problems)} problem(s) in {dataset}", err=True)
        raise typer.Exit(2)
    typer.echo("\n".join(report.summary_lines()))
