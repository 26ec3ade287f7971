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


@app.command("render")
def render_cmd(
    dataset: str = typer.Argument(..., help="Dataset folder (holds dataset.yaml)."),
    out: str = typer.Option(..., "--out", help="Folder for the rendered masks."),
    procedure: list[str] = typer.Option(None, "--procedure", "-p", help="Only this procedure (repeatable)."),
    decimation: float = typer.Option(10.0, help="Quadric decimation rate (1 = none)."),
    scale: int = typer.Option(2, help="Render at 1/scale of the image size, then resize (s)."),
):
    """Render the kinematics of every frame into part masks R (label PNG + colour preview).

    Example: tipseg render data/synthetic --procedure cadaver_tme --out renders/
    """
    from tipseg.config import RenderConfig, load_config
    from tipseg.render import render_dataset

    cfg = load_config(RenderConfig, {"decimation": decimation, "scale": scale})
    n = render_dataset(dataset, out, procedure or None, cfg)
    typer.echo(f"rendered {n} frames into {out}")


@bench_app.command("render")
def bench_render_cmd(
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
    runs: int = typer.Option(200, min=5, help="Timed renders of the fast configuration."),
    width: int = typer.Option(1280, min=16), height: int = typer.Option(960, min=16),
):
    """Kinematics rendering speed: fast (decimation 10, s = 2) vs full, and the tip IoU between them.

    Example: tipseg bench render --json
    """
    from tipseg.bench import bench_render

    result = bench_render(width, height, runs)
    if as_json:
        emit_json(result)
    else:
        for k, v in result.items():
            if k != "provenance":
                typer.echo(f"{k:>18}: {v}")


@bench_app.command("model")
def bench_model_cmd(
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
    preset_names: list[str] = typer.Option(None, "--preset", "-p", help="Model preset (repeatable; default paper, cpu)."),
    out: str = typer.Option(None, "--out", help="Also write the JSON to this file."),
    seed: int = typer.Option(0, help="Seed of the random weights and inputs."),
    fold: bool = typer.Option(False, "--fold", help="Also time a whole simulated LOPO fold (minutes)."),
):
    """Parameters and per-frame latency of VKGL (both branches) vs smp U-Net, plus training-step time.

    Example: tipseg bench model --json --out docs/results/bench_model.json
    """
    from tipseg.bench import bench_model
    from tipseg.config import MODEL_PRESETS, preset

    names = tuple(preset_names or ("paper", "cpu"))
    for name in names:
        preset(MODEL_PRESETS, name, "model preset")  # unknown names fail before the slow part
    result = bench_model(names, seed=seed, fold=fold)
    _save_json(result, out)
    if as_json:
        emit_json(result)
    else:
        for name, entry in result["presets"].items():
            typer.echo(f"{name}: {json.dumps(entry)}")


# --- synthetic data (issue 3) -----------------------------------------------------------------------
def _save_json(obj: dict, path: str | None) -> None:
    """Write ``obj`` as indented JSON to ``path`` (folders created); nothing when ``path`` is None."""
    if path:
        from pathlib import Path

        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(obj, indent=2) + "\n")


def _interrupt_on_sigterm() -> None:
    """Turn SIGTERM into KeyboardInterrupt so writers clean up their temporary folders."""
    import signal

    def handler(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)


@app.command("synth")
def synth_cmd(
    out: str = typer.Argument(..., help="Folder to write the dataset to (must not hold a dataset unless --overwrite)."),
    preset_name: str = typer.Option("small", "--preset", help="paper (5 x 190, 1280x960 stereo), small (5 x 40), tiny."),
    procedure: list[str] = typer.Option(None, "--procedure", "-p",
                                        help="Only these procedures: built-in names or profile YAML files (repeatable)."),
    profile: list[str] = typer.Option(None, "--profile", help="Add a procedure from a profile YAML file (repeatable)."),
    frames: int = typer.Option(None, "--frames", min=1, help="Frames per procedure (default: the preset's)."),
    seed: int = typer.Option(0, "--seed", min=0, help="Seed: the same seed gives the same bytes."),
    deviation_scale: float = typer.Option(None, "--deviation-scale", min=0.0,
                                          help="Multiply all kinematics errors (0 = perfect kinematics)."),
    workers: int = typer.Option(None, "--workers", min=1, help="Worker processes (default: the preset's, 2)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing dataset at OUT."),
    report: str = typer.Option(None, "--report", help="Also write the generation report (JSON) to this file."),
):
    """Generate a synthetic multi-procedure visual-kinematics dataset (docs/synthetic-data.md).

    Example: tipseg synth data/synthetic --preset small --seed 0
    """
    from tipseg.config import SYNTH_PRESETS, SynthConfig, load_config, preset
    from tipseg.synth.generator import generate

    base = preset(SYNTH_PRESETS, preset_name, "synth preset").model_dump()
    if procedure:
        base["procedures"] = list(procedure)
    if frames is not None:
        base["frames_per_procedure"] = frames
    if workers is not None:
        base["workers"] = workers
    if deviation_scale is not None:
        base["deviation"] = {**base["deviation"], "scale": deviation_scale}
    base["seed"] = seed
    cfg = load_config(SynthConfig, base, "command line")
    _interrupt_on_sigterm()
    result = generate(out, cfg, extra_profiles=profile or (), overwrite=overwrite).summary()
    _save_json(result, report)
    typer.echo(f"wrote {result['frames']} frames of {len(result['procedures'])} procedures to {out} "
               f"in {result['seconds']} s ({result['frames_per_second']} frames/s)")
    for name, p in result["procedures"].items():
        if p["frames"] < cfg.frames_per_procedure:
            typer.echo(f"warning: {name}: only {p['frames']} of {cfg.frames_per_procedure} frame slots showed an "
                       f"instrument within {p['slots_tried']} tried", err=True)


@app.command("show")
def show_cmd(
    dataset: str = typer.Argument(..., help="Dataset folder (holds dataset.yaml)."),
    out: str = typer.Option(..., "--out", help="PNG file to write the contact sheet to."),
    frame: int = typer.Option(None, "--frame", min=0, help="Frame index to show (default: a frame with a large tip)."),
    width: int = typer.Option(480, "--width", min=64, help="Width of each cell in pixels."),
):
    """Contact sheet: per procedure an image, its labels, and the mask rendered from its kinematics.

    Example: tipseg show data/synthetic --out sheet.png
    """
    from tipseg.synth.contact_sheet import contact_sheet

    typer.echo(f"wrote {contact_sheet(dataset, out, frame, width)}")


@bench_app.command("synth")
def bench_synth_cmd(
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
    preset_name: str = typer.Option("small", "--preset", help="Synth preset to generate and measure."),
    dataset: str = typer.Option(None, "--dataset", help="Measure this existing dataset instead of generating one."),
    seed: int = typer.Option(0, "--seed", min=0),
    frames: int = typer.Option(None, "--frames", min=1, help="Frames per procedure for the agreement (default: all)."),
    out: str = typer.Option(None, "--out", help="Also write the JSON to this file."),
):
    """Generation fps, rendered-vs-labelled tip IoU and offset, visible tip area, look statistics.

    Example: tipseg bench synth --json --out docs/results/bench_synth.json
    """
    from tipseg.bench import bench_synth

    result = bench_synth(preset_name, dataset, seed, agreement_frames=frames)
    _save_json(result, out)
    if as_json:
        emit_json(result)
    else:
        for k, v in result.items():
            if k not in ("provenance", "look"):
                typer.echo(f"{k}: {json.dumps(v)}")


@app.command("demo")
def demo_cmd(
    out: str = typer.Option("demo-out", "--out", help="Folder for the demo's dataset, renders and pictures."),
    frames: int = typer.Option(4, "--frames", min=1, help="Frames per procedure."),
    seed: int = typer.Option(0, "--seed", min=0),
):
    """Generate a small synthetic dataset, validate it, render its kinematics and draw its contact sheet.

    Example: tipseg demo --out demo-out
    """
    from tipseg.demo import run_demo

    res = run_demo(out, frames, seed)
    typer.echo("\n".join(res.summary))
    typer.echo(f"dataset: {res.dataset}\nrendered masks ({res.frames} frames): {res.renders}\ncontact sheet: {res.sheet}")
