"""The ``tipseg`` command line: thin verbs that parse arguments, call the library and print.

Bad input is reported as one line naming the file and the problem, with exit code 2
(``--debug`` shows the traceback). ``tipseg bench <what> --json`` prints one JSON object on stdout.
"""

from __future__ import annotations

import contextlib
import json
import sys

import typer

from tipseg.errors import TipsegError
from tipseg.matching import DEFAULT_TOLERANCE_S

app = typer.Typer(
    name="tipseg",
    help="Kinematics-guided segmentation of robotic surgical instrument tips.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)
bench_app = typer.Typer(help="Benchmarks; each prints one JSON object with --json.", no_args_is_help=True,
                        rich_markup_mode=None)
app.add_typer(bench_app, name="bench")
import_app = typer.Typer(help="Import real data into our dataset format (one sub-command per source).",
                         no_args_is_help=True, rich_markup_mode=None)
app.add_typer(import_app, name="import")

_state = {"debug": False}


@app.callback()
def _root(debug: bool = typer.Option(False, "--debug", help="Show tracebacks for errors.")):
    _state["debug"] = debug


def emit_json(obj: dict) -> None:
    """Print one JSON object on stdout (the bench contract)."""
    sys.stdout.write(json.dumps(obj, indent=None, sort_keys=False) + "\n")
    sys.stdout.flush()


class _PipeSafe:
    """stdout that stops writing, silently, once its reader has gone (``tipseg validate ... | head``), so a
    verb still finishes and exits with its own status (click would exit 1 on the broken pipe)."""

    def __init__(self, stream):
        self._stream, self._broken = stream, False

    def _guard(self, fn, *args):
        if self._broken:
            return len(args[0]) if args else None
        try:
            return fn(*args)
        except BrokenPipeError:
            self._broken = True
            import os

            try:  # later writes, and the interpreter's final flush, go nowhere
                os.dup2(os.open(os.devnull, os.O_WRONLY), self._stream.fileno())
            except (OSError, ValueError):
                pass
            return len(args[0]) if args else None

    def write(self, text):
        return self._guard(self._stream.write, text)

    def flush(self):
        return self._guard(self._stream.flush)

    def __getattr__(self, name):
        return getattr(self._stream, name)


#: library warnings that say nothing to a tipseg user (``--debug`` shows them): torch_geometric's import of
#: ``torch.jit.script``, and Lightning's own use of torch's deprecated pytree ``LeafSpec``
_LIBRARY_WARNINGS = (r"`torch\.jit\.script` is deprecated", r"`isinstance\(treespec, LeafSpec\)` is deprecated",
                     # a run without validation frames (val_fraction 0: bench domain-gap, train on every frame) is meant
                     r"You defined a `validation_step` but have no `val_dataloader`")


@contextlib.contextmanager
def _quiet_libraries(debug: bool):
    """Keep stderr to tipseg's own lines while a verb runs: the known import-time warnings of the libraries
    and every library log record below WARNING (Lightning's "GPU available: False", "TPU available", the
    litlogger tip, "`Trainer.fit` stopped") are dropped. Done here, in the entry point only: the library
    itself filters nothing, and ``--debug`` shows it all."""
    import logging
    import warnings

    if debug:
        yield
        return
    with warnings.catch_warnings():
        for pattern in _LIBRARY_WARNINGS:
            warnings.filterwarnings("ignore", message=pattern)
        logging.disable(logging.INFO)
        try:
            yield
        finally:
            logging.disable(logging.NOTSET)


def _internal_error(err: BaseException) -> str:
    """One line for an exception that is our bug, not the user's input."""
    text = (str(err).strip().splitlines() or [""])[0]
    text = text if len(text) <= 200 else text[:197] + "..."
    return f"internal error ({type(err).__name__}: {text}); rerun with --debug for the traceback"


def main() -> None:
    """Entry point of the ``tipseg`` script: bad input is one line and exit 2, our own bug one line and exit 1
    (``--debug``: the traceback and every library message)."""
    debug = "--debug" in sys.argv
    if not isinstance(sys.stdout, _PipeSafe) and hasattr(sys.stdout, "fileno"):
        sys.stdout = _PipeSafe(sys.stdout)
    from tipseg.provenance import git_state

    git_state()  # read the commit now, at start: a result records the code that ran, not a commit made meanwhile
    try:
        with _quiet_libraries(debug):
            app()
    except TipsegError as err:
        if debug:
            raise
        typer.echo(f"error: {err}", err=True)
        sys.exit(2)
    except Exception as err:  # anything else is our bug: say so in one line
        if debug:
            raise
        typer.echo(f"error: {_internal_error(err)}", err=True)
        sys.exit(1)


# ---------------------------------------------------------------------------------------------------
# Verbs. Each is thin: parse, call the library, print. Heavy imports happen inside the verb.
# ---------------------------------------------------------------------------------------------------


@import_app.command("dvrk")
def import_dvrk_cmd(
    session: str = typer.Argument(..., help="A session YAML: frames, camera, and per arm its joint log and RCM."),
    out: str = typer.Option(..., "--out", help="The dataset folder to write."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing dataset at --out."),
):
    """dVRK joint logs (rostopic echo -p of measured_js, or plain CSV) -> part poses by our forward kinematics.

    \b
    Example: tipseg import dvrk session.yaml --out data/knot_tying
    """
    from tipseg.data.importers import import_dvrk

    res = import_dvrk(session, out, overwrite=overwrite, warn=lambda m: typer.echo(f"warning: {m}", err=True))
    for arm, r in res["ik_residual"].items():
        typer.echo(f"{arm}: inverse kinematics residual at most {r['mm_max']} mm, {r['deg_max']} degrees", err=True)
    typer.echo(f"wrote {out}: procedure {res['procedure']}, {res['frames']} frames, arms {', '.join(res['arms'])}, "
               f"{res['row_sets']} joint samples; check it with: tipseg validate {out}")
    typer.echo(f"note: the RCMs and the camera pose were taken as given; the logs alone cannot tell a wrong one (the "
               f"inverse kinematics fits any guess). Label a few frames and check them with: tipseg calibrate {out} "
               f"-p {res['procedure']} --out {res['procedure']}.calib.yaml", err=True)


@import_app.command("jigsaws")
def import_jigsaws_cmd(
    session: str = typer.Argument(..., help="A session YAML whose arms give cartesian: <JIGSAWS kinematics .txt>."),
    out: str = typer.Option(..., "--out", help="The dataset folder to write."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing dataset at --out."),
):
    """JIGSAWS-style Cartesian tool-tip logs -> joints by inverse kinematics from the RCM -> part poses.

    \b
    Example: tipseg import jigsaws knot_tying_B001.yaml --out data/jigsaws_kt
    """
    import_dvrk_cmd(session, out, overwrite)


@import_app.command("endovis")
def import_endovis_cmd(
    src: str = typer.Argument(..., help="An EndoVis 2017-style release (instrument_dataset_N/ folders) or one of them."),
    out: str = typer.Option(..., "--out", help="The dataset folder to write."),
    fps: float = typer.Option(1.0, "--fps", help="Frame rate for the timestamps (the release has none)."),
    crop: bool = typer.Option(True, "--crop/--no-crop", help="Crop 1920x1080 frames to their 1280x1024 content."),
    camera: str = typer.Option(None, "--camera", help="A camera.yaml with the real intrinsics (default: nominal)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing dataset at --out."),
):
    """EndoVis part masks (shaft 10, wrist 20, claspers 30) -> an image-only dataset (labels base/wrist/tip).

    \b
    Example: tipseg import endovis ~/endovis2017/train --out data/endovis17
    """
    from pathlib import Path

    from tipseg.data.format import read_camera_yaml
    from tipseg.data.importers import import_endovis
    from tipseg.data.problems import strict

    cam = None
    if camera is not None:
        if not Path(camera).is_file():
            raise TipsegError("no such camera.yaml file", camera)
        cam = read_camera_yaml(Path(camera), strict())[0]
    res = import_endovis(src, out, fps=fps, crop=crop, camera=cam, overwrite=overwrite)
    for note in res.notes:
        typer.echo(f"note: {note}", err=True)
    frames = sum(res.procedures.values())
    typer.echo(f"wrote {out}: {len(res.procedures)} image-only procedure(s), {frames} frames "
               f"({', '.join(f'{k}: {v}' for k, v in res.procedures.items())}); check it with: tipseg validate {out}")


_DRIFT_HELP = ("Fit the hand-eye's drift over the frames too: E(t) = E0 Exp((t - t_ref) rate), held at the "
               "window's ends beyond it (default: a constant hand-eye, better on the development set; "
               "docs/correction.md).")
_DRIFT_STAGE_HELP = ("With --drift: joint (with every other term) or after (the constant terms first, then only the "
                     "hand-eye and its drift, the arms held).")


def _drift_prior(drift: bool, stage: str):
    """The drift prior of --drift / --drift-stage (None: a constant hand-eye)."""
    from dataclasses import replace

    from tipseg.correction.calibration import DRIFT, DRIFT_STAGES

    if stage not in DRIFT_STAGES:
        raise TipsegError(f"unknown --drift-stage {stage!r}; choose {' or '.join(DRIFT_STAGES)}")
    return replace(DRIFT, stage=stage) if drift else None


_CALIBRATION_HELP = ("A calibration file from tipseg calibrate: its procedure's kinematics are read calibrated "
                     "(hand-eye and per-arm offsets; docs/correction.md).")


def _calibration_option():
    """The one ``--calibration CALIB`` option of every verb that reads kinematics."""
    return typer.Option(None, "--calibration", help=_CALIBRATION_HELP)


def _calibrated(dataset: str, calibration: str | None):
    """``dataset`` as given (no calibration), or read with ``calibration`` applied to its procedure."""
    if calibration is None:
        return dataset
    from tipseg.correction.calibration_model import attach_calibration
    from tipseg.data import read_dataset

    ds = read_dataset(dataset)
    for note in attach_calibration(ds, calibration).notes:
        typer.echo(f"warning: {note}", err=True)
    return ds


@app.command("validate")
def validate_cmd(
    dataset: str = typer.Argument(..., help="Dataset folder (holds dataset.yaml)."),
    tolerance: float = typer.Option(DEFAULT_TOLERANCE_S, "--tolerance", min=0.0, help="Max frame-kinematics time gap in seconds."),
    no_instruments: bool = typer.Option(False, "--no-instruments", help="Skip loading the instrument models."),
    calibration: str = _calibration_option(),
):
    """Check a dataset and list every problem (file and line / field), exit 2; else print a summary.

    \b
    Example: tipseg validate data/synthetic
    """
    from tipseg.data.validate import validate_dataset

    attach = None
    if calibration is not None:
        from tipseg.correction.calibration_model import attach_calibration, read_calibration

        cal = read_calibration(calibration)  # an unreadable file is this verb's error, not a dataset problem

        def attach(ds):
            for note in attach_calibration(ds, cal, calibration).notes:
                typer.echo(f"warning: {note}", err=True)

    report = validate_dataset(dataset, tolerance_s=tolerance, check_instruments=not no_instruments, prepare=attach)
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
    overwrite: bool = typer.Option(False, "--overwrite", help="Render into a folder that holds files already "
                                   "(the procedures' old PNGs are replaced)."),
    calibration: str = _calibration_option(),
):
    """Render the kinematics of every frame into part masks R (label PNG + colour preview).

    \b
    Example: tipseg render data/synthetic --procedure cadaver_tme --out renders/
    """
    from tipseg.config import RenderConfig, load_config
    from tipseg.data.dataset_renders import render_dataset

    cfg = load_config(RenderConfig, {"decimation": decimation, "scale": scale})
    pixels: dict[str, int] = {}
    n = render_dataset(_calibrated(dataset, calibration), out, procedure or None, cfg, instrument_pixels=pixels,
                       overwrite=overwrite)
    empty = [p for p, v in pixels.items() if v == 0]
    if pixels and len(empty) == len(pixels):
        raise TipsegError(f"rendered {n} frames into {out}, but no frame shows any instrument pixel: the instruments "
                          "are outside the view (a wrong camera pose or units? tipseg validate checks both)", out)
    for p in empty:
        typer.echo(f"warning: procedure {p}: no frame shows any instrument pixel (see tipseg validate)", err=True)
    typer.echo(f"rendered {n} frames into {out}")


@bench_app.command("render")
def bench_render_cmd(
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
    runs: int = typer.Option(200, min=5, help="Timed renders of the fast configuration."),
    width: int = typer.Option(1280, min=16), height: int = typer.Option(960, min=16),
):
    """Kinematics rendering speed: fast (decimation 10, s = 2) vs full, and the tip IoU between them.

    \b
    Example: tipseg bench render --json
    """
    from tipseg.bench.render import bench_render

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

    \b
    Example: tipseg bench model --json --out docs/results/bench_model.json
    """
    from tipseg.bench.model import bench_model

    names = _model_presets(preset_names, ("paper", "cpu"))
    _emit_per_preset(bench_model(names, seed=seed, fold=fold), out, as_json)


def _model_presets(names, default: tuple[str, ...]) -> tuple[str, ...]:
    """The model preset names asked for (or ``default``); unknown names fail before the slow part."""
    from tipseg.config import MODEL_PRESETS, preset

    names = tuple(names or default)
    for name in names:
        preset(MODEL_PRESETS, name, "model preset")
    return names


def _emit_per_preset(result: dict, out: str | None, as_json: bool) -> None:
    """Save a per-preset bench result; print it as one JSON object or one line per preset."""
    _save_json(result, out)
    if as_json:
        emit_json(result)
    else:
        for name, entry in result["presets"].items():
            typer.echo(f"{name}: {json.dumps(entry)}")


@bench_app.command("pipeline")
def bench_pipeline_cmd(
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
    preset_names: list[str] = typer.Option(None, "--preset", "-p", help="Model preset (repeatable; default cpu, paper)."),
    frames: int = typer.Option(None, "--frames", min=2, help="Frames streamed per preset (default: cpu 60, paper 4)."),
    method: str = typer.Option("vkgl", "--method"),
    out: str = typer.Option(None, "--out", help="Also write the JSON to this file."),
    width: int = typer.Option(1280, min=32), height: int = typer.Option(960, min=32),
    checkpoint: str = typer.Option(None, "--checkpoint", help="A trained checkpoint (its preset) instead of random weights."),
    dataset: str = typer.Option(None, "--dataset", help="With --checkpoint: the dataset whose frames are streamed."),
    procedure: str = typer.Option(None, "--procedure", help="With --checkpoint: the procedure streamed."),
    closed_loop: bool = typer.Option(False, "--closed-loop", help="Also time the closed loop (--correct-kinematics)."),
):
    """End-to-end fps, p50/p95 latency and its split (render, network, other) against network-only fps.

    \b
    Example: tipseg bench pipeline --json --out docs/results/bench_pipeline.json
    Example (a trained network on real frames): tipseg bench pipeline --checkpoint runs/a/checkpoints/best.ckpt --dataset data/small --procedure cadaver_tme --json
    """
    from tipseg.bench.pipeline import bench_pipeline

    names = _model_presets(preset_names, ("cpu", "paper"))
    _check_method(method)
    _emit_per_preset(bench_pipeline(names, width, height, frames, method=method, checkpoint=checkpoint,
                                    dataset=dataset, procedure=procedure, closed_loop=closed_loop), out, as_json)


@bench_app.command("memory")
def bench_memory_cmd(
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
    preset_name: str = typer.Option("cpu", "--preset", "-p"),
    frames: int = typer.Option(2000, "--frames", min=2),
    settle: int = typer.Option(100, "--settle", min=1, help="Frames before the reference measurement."),
    out: str = typer.Option(None, "--out", help="Also write the JSON to this file."),
    width: int = typer.Option(1280, min=32), height: int = typer.Option(960, min=32),
):
    """Resident memory over a long prediction stream: growth after the first frames (target < 50 MB / 2,000).

    \b
    Example: tipseg bench memory --json --frames 2000 --out docs/results/bench_memory.json
    """
    from tipseg.bench.memory import bench_memory

    result = bench_memory(preset_name, frames, width, height, min(settle, frames))
    _save_json(result, out)
    if as_json:
        emit_json(result)
    else:
        typer.echo(f"{result['frames']} frames: {result['rss_mb_after_settle']} MB after {settle}, "
                   f"{result['rss_mb_end']} MB at the end (growth {result['growth_mb']} MB)")


@bench_app.command("correction")
def bench_correction_cmd(
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
    dataset: str = typer.Option(None, "--dataset", help="A synthetic dataset (its labels are the truth); default: "
                                "data/small, synthesised there (small preset, seed 0, about a minute) when missing."),
    procedures: list[str] = typer.Option(None, "--procedure", "-p", help="Procedures (default: the first three)."),
    frames: int = typer.Option(7, "--frames", min=1, help="Frames per procedure, evenly spaced."),
    segmentation: str = typer.Option("degraded", "--segmentation", help="labels or degraded (eroded/dilated, "
                                     "20 %% of the tip removed)."),
    correction_config: str = typer.Option(None, "--correction-config", help="A CorrectionConfig YAML file."),
    out: str = typer.Option(None, "--out", help="Also write the JSON to this file."),
    width: int = typer.Option(1280, min=32), height: int = typer.Option(960, min=32),
):
    """Kinematics correction: corrections per second, p50/p95 latency (fit + re-render), rendered tip IoU before/after.

    \b
    Example: tipseg bench correction --json --out docs/results/bench_correction.json
    """
    from tipseg.bench.correction import bench_correction

    result = bench_correction(dataset, tuple(procedures or ()), frames, width, height, segmentation,
                              config=_correction_config(True, correction_config))
    _save_json(result, out)
    if as_json:
        emit_json(result)
    else:
        typer.echo(f"{result['frames']} frames: rendered tip IoU {result['tip_iou_before']} -> {result['tip_iou_after']}, "
                   f"median tip offset {result['tip_offset_px_before_median']} -> {result['tip_offset_px_after_median']} "
                   f"px; {result['corrections_per_s']} corrections/s (p50 {result['latency_ms_p50']} ms, "
                   f"p95 {result['latency_ms_p95']} ms)")


# --- synthetic data (issue 3) -----------------------------------------------------------------------
def _save_json(obj: dict, path: str | None) -> None:
    """Write ``obj`` as indented JSON to ``path`` (folders created); nothing when ``path`` is None."""
    if path:
        from pathlib import Path

        from tipseg.atomic import write_json_atomic

        Path(path).parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, obj)  # whole or not at all (temporary file + rename)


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

    \b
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
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing PNG at --out."),
    instrument: str = typer.Option(None, "--instrument", help="Instead: draw this instrument type's parts, frames and "
                                   "joint gaps (a dataset.yaml instruments key, or builtin:<model>)."),
    beside: list[str] = typer.Option(None, "--beside", help="Another dataset whose rows follow (repeatable), e.g. real "
                                     "frames from tipseg import endovis, to compare the look."),
):
    """Contact sheet: per procedure an image, its labels, and the mask rendered from its kinematics.

    A dataset without kinematics (tipseg import endovis) shows images and labels; unlabelled frames show R alone.
    With --beside, the rows of other datasets (real frames, another generator version) follow.

    \b
    Example: tipseg show data/synthetic --out sheet.png
    """
    if instrument is not None:  # tipseg show DATASET --instrument TYPE --out parts.png
        from tipseg.instruments.draw import draw_dataset_instrument

        png, gaps = draw_dataset_instrument(dataset, instrument, out, overwrite=overwrite)
        typer.echo("\n".join([f"wrote {png}", *gaps]))
        return
    from tipseg.synth.contact_sheet import contact_sheet

    typer.echo(f"wrote {contact_sheet(dataset, out, frame, width, overwrite=overwrite, beside=beside or ())}")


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

    \b
    Example: tipseg bench synth --json --out docs/results/bench_synth.json
    """
    from tipseg.bench.synth import bench_synth

    result = bench_synth(preset_name, dataset, seed, agreement_frames=frames)
    _save_json(result, out)
    if as_json:
        emit_json(result)
    else:
        for k, v in result.items():
            if k not in ("provenance", "look"):
                typer.echo(f"{k}: {json.dumps(v)}")


@bench_app.command("domain-gap")
def bench_domain_gap_cmd(
    dataset: str = typer.Argument(..., help="A synthetic dataset with >= 2 procedures."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
    preset_name: str = typer.Option("cpu", "--preset", help="Model preset of both arms (paper, cpu, realtime, tiny)."),
    epochs: int = typer.Option(None, "--epochs", min=1, help="Override the preset's epochs."),
    procedures: list[str] = typer.Option(None, "--procedure", "-p", help="Held-out procedures (repeatable; default all)."),
    work: str = typer.Option(None, "--work", help="Folder of the units (training runs, unit.json), reused on a "
                             "rerun; default runs/domain-gap/<dataset>-<preset>-<epochs>ep."),
    out: str = typer.Option(None, "--out", help="Also write the JSON to this file."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out file."),
    seed: int = typer.Option(0, "--seed", min=0),
    max_batches: int = typer.Option(None, "--max-batches", min=1, help="Limit training batches per epoch (smoke tests)."),
):
    """Per procedure, the image-only U-Net's tip Dice trained LOPO vs in-distribution (same schedule, same test frames).

    \b
    Example: tipseg bench domain-gap data/small --json --out docs/results/bench_domain_gap.json
    """

    from tipseg.bench.domain_gap import bench_domain_gap

    _refuse_out(out, overwrite)
    result = bench_domain_gap(dataset, preset_name, epochs, tuple(procedures or ()), work, seed, max_batches)
    _save_json(result, out)
    if as_json:
        emit_json(result)
        return
    for p, r in result["procedures"].items():
        typer.echo(f"{p}: tip Dice LOPO {100 * r['lopo']['tip_dice']['mean']:.1f}, in-distribution "
                   f"{100 * r['in_distribution']['tip_dice']['mean']:.1f}, gap {100 * r['gap']['mean']:.1f} "
                   f"[{100 * r['gap']['ci_low']:.1f}, {100 * r['gap']['ci_high']:.1f}] ({r['test_frames']} test frames)")
    m = result["mean"]
    t = "" if m["gap"]["t_low"] is None else f" [{100 * m['gap']['t_low']:.1f}, {100 * m['gap']['t_high']:.1f}]"
    typer.echo(f"mean over {m['procedures']}: LOPO {100 * m['lopo']['mean']:.1f}, in-distribution "
               f"{100 * m['in_distribution']['mean']:.1f}, gap {100 * m['gap']['mean']:.1f}{t}; "
               f"LOPO lower on {m['lopo_lower_on']}")


@bench_app.command("calibrate")
def bench_calibrate_cmd(
    dataset: str = typer.Argument(..., help="A dataset written by tipseg synth (its generator gives the truth)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
    procedures: list[str] = typer.Option(None, "--procedure", "-p", help="Procedures (repeatable; default all)."),
    frame_counts: list[int] = typer.Option(None, "--frames", min=1, help="Frame counts calibrated from (repeatable; "
                                           "default 5, 10, 20, 40)."),
    calibrate_on: int = typer.Option(20, "--calibrate-on", min=1, help="Held out: calibrate on the first N frames, "
                                     "score the rest."),
    checkpoint: str = typer.Option(None, "--checkpoint", help="Also calibrate from this network's segmentation."),
    config: str = typer.Option(None, "--config", help="A CalibrationConfig YAML file."),
    drift: bool = typer.Option(False, "--drift/--no-drift", help=_DRIFT_HELP),
    drift_stage: str = typer.Option("joint", "--drift-stage", help=_DRIFT_STAGE_HELP),
    out: str = typer.Option(None, "--out", help="Also write the JSON to this file."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out file."),
):
    """Calibration against the generator's truth: hand-eye (mm, degrees) by frame count, held-out tip IoU / offset.

    \b
    Example: tipseg bench calibrate /tmp/tiny --frames 2 --calibrate-on 2 --json
    (on data made first by tipseg synth /tmp/tiny --preset tiny)
    """
    from tipseg.bench.calibrate import bench_calibrate
    from tipseg.config import CalibrationConfig, load_yaml_config

    _refuse_out(out, overwrite)
    prior = _drift_prior(drift, drift_stage)
    cfg = load_yaml_config(CalibrationConfig, config) if config else None
    result = bench_calibrate(dataset, tuple(procedures or ()), tuple(frame_counts or (5, 10, 20, 40)), calibrate_on,
                             checkpoint, cfg, drift=prior)
    _save_json(result, out)
    if as_json:
        emit_json(result)
        return
    for p, r in result["per_procedure"].items():
        for n, f in r["from_labels"].items():
            typer.echo(f"{p}: {n} labelled frames: hand-eye error {f['hand_eye_mm']} mm, {f['hand_eye_deg']} degrees "
                       f"(each frame's: {f['vs_frame_truth_mm']} mm, {f['vs_frame_truth_deg']} degrees; "
                       f"{f['seconds_fit']} s)")
        if "held_out" in r:
            h = r["held_out"]
            typer.echo(f"{p}: held out ({h['frames']}): tip IoU logged {h['logged']['tip_iou']}, calibration "
                       f"{h['calibration']['tip_iou']}, per-frame {h['per_frame_correction']['tip_iou']}, both "
                       f"{h['calibration_then_per_frame']['tip_iou']}")


def _refuse_out(out: str | None, overwrite: bool) -> None:
    """A bench's --out: an existing file only with --overwrite, never a folder (one-line error)."""
    from pathlib import Path

    if out and Path(out).exists() and (Path(out).is_dir() or not overwrite):
        raise TipsegError("is a folder; --out must be a file" if Path(out).is_dir() else
                          "exists; pass --overwrite to replace it", out)


@bench_app.command("kinematics-error")
def bench_kinematics_error_cmd(
    dataset: str = typer.Argument(..., help="A dataset written by tipseg synth."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
    procedures: list[str] = typer.Option(None, "--procedure", "-p", help="Procedures (repeatable; default all)."),
    out: str = typer.Option(None, "--out", help="Also write the JSON to this file."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out file."),
):
    """Tool-tip error (mm, degrees; camera frame) of the logged vs the true kinematics, per error term and all together.

    \b
    Example: tipseg bench kinematics-error /tmp/tiny --json
    (on data made first by tipseg synth /tmp/tiny --preset tiny)
    """
    from tipseg.bench.kinematics_error import bench_kinematics_error

    _refuse_out(out, overwrite)
    result = bench_kinematics_error(dataset, tuple(procedures or ()))
    _save_json(result, out)
    if as_json:
        emit_json(result)
        return
    for term, s in result["pooled"].items():
        typer.echo(f"{term}: tip position median {s['position_mm']['median']:.2f} mm (p90 "
                   f"{s['position_mm']['p90']:.2f}), rotation median {s['rotation_deg']['median']:.2f} degrees "
                   f"(p90 {s['rotation_deg']['p90']:.2f}); {s['n']} arm-frames")


@bench_app.command("graph")
def bench_graph_cmd(
    checkpoint: str = typer.Argument(..., help="A VKGL checkpoint with a part graph (vis+gcn, vis+kin+gcn, full)."),
    dataset: str = typer.Argument(..., help="Dataset folder (score it on a procedure the network did not train on)."),
    procedures: list[str] = typer.Option(..., "--procedure", "-p", help="Procedures to diagnose on (repeatable)."),
    test_time: str = typer.Option("bn", "--test-time", help="none or bn (default): the weights every pass scores."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
    out: str = typer.Option(None, "--out", help="Also write the JSON to this file."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out file."),
    cache_dir: str = typer.Option(None, "--cache-dir"),
):
    """Does the part graph matter? Centred node statistics and tip Dice with each graph's nodes fixed to their mean
    (and, for +skips, the per-part trust: its spread, its link to R's error, and tip Dice with it fixed).

    \b
    Example: tipseg bench graph runs/vkgl/checkpoints/best.ckpt /tmp/tiny -p cadaver_tme
    (after tipseg synth /tmp/tiny --preset tiny and
    tipseg train /tmp/tiny -p porcine_distal_gastrectomy --preset tiny --epochs 1 --out runs/vkgl)
    """
    from tipseg.engine.graph_diagnostics import diagnose_checkpoint

    if test_time not in ("none", "bn"):
        raise TipsegError(f"unknown --test-time {test_time!r}; choose none or bn")
    _refuse_out(out, overwrite)
    result = diagnose_checkpoint(checkpoint, dataset, list(procedures), test_time, cache_dir)
    _save_json(result, out)
    if as_json:
        emit_json(result)
        return
    for p, r in result["procedures"].items():
        typer.echo(f"{result['label']} on {p} (test-time {test_time}): tip Dice {100 * r['tip_dice']:.1f}, {r['images']} images")
        for g, d in r["graphs"].items():
            for part, s in d["nodes"].items():
                c = d["tip_dice_change_with_mean_nodes"][part]
                typer.echo(f"  {g} graph, {part} node: between-image share {s['between_image_share']:.3f}, attention "
                           f"std {s['attention_std']:.3f} ({100 * s['attention_saturated_share']:.0f} % saturated); "
                           f"tip Dice with its mean {100 * c['mean']:+.1f} [{100 * c['t_low']:+.1f}, {100 * c['t_high']:+.1f}]")
            c = d["tip_dice_change_with_mean_nodes"]["all_nodes"]
            typer.echo(f"  {g} graph, all nodes at their mean: tip Dice {100 * c['mean']:+.1f} "
                       f"[{100 * c['t_low']:+.1f}, {100 * c['t_high']:+.1f}]")
        if "trust" in r:
            for part, s in r["trust"]["parts"].items():
                rho = "n/a" if s["spearman_with_render_dice"] is None else f"{s['spearman_with_render_dice']:+.2f}"
                typer.echo(f"  skips' trust, {part}: mean {s['mean']:.2f}, std {s['std']:.3f} ({s['min']:.2f}-{s['max']:.2f}); "
                           f"Spearman with R's {part} Dice {rho} (R's Dice {100 * s['render_dice_mean']:.1f})")
            for how, c in r["trust"]["tip_dice_change_with_trust"].items():
                typer.echo(f"  skips' trust at {how}: tip Dice {100 * c['mean']:+.1f} [{100 * c['t_low']:+.1f}, {100 * c['t_high']:+.1f}]")
        if "selection" in r:
            s = r["selection"]
            rho = "n/a" if s["spearman_with_render_dice"] is None else f"{s['spearman_with_render_dice']:+.2f}"
            typer.echo(f"  fallback: R-guided weight s {s['mean']:.2f} over all pixels, {s['mean_on_render']:.2f} on R's "
                       f"parts (std over images {s['std_on_render_over_images']:.3f}); Spearman with R's Dice {rho}")
            for how, c in s["tip_dice_change_with_selection"].items():
                typer.echo(f"  fallback's s at {how}: tip Dice {100 * c['mean']:+.1f} [{100 * c['t_low']:+.1f}, {100 * c['t_high']:+.1f}]")


@bench_app.command("sim-to-real")
def bench_sim_to_real_cmd(
    model_or_dataset: str = typer.Argument(..., help="An image-only checkpoint, or a synthetic dataset to train "
                                           "the image-only U-Net on (all its procedures)."),
    real: str = typer.Argument(..., help="Real part-labelled frames in our format (tipseg import endovis)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
    preset_name: str = typer.Option("cpu", "--preset", help="With a dataset: the model preset trained."),
    epochs: int = typer.Option(None, "--epochs", min=1, help="With a dataset: override the preset's epochs."),
    work: str = typer.Option(None, "--work", help="With a dataset: the training run's folder (WORK/run), resumed "
                             "or reused; default runs/sim-to-real/<dataset>-<preset>-<epochs>ep."),
    procedures: list[str] = typer.Option(None, "--procedure", "-p", help="Procedures of REAL (repeatable; default all)."),
    out: str = typer.Option(None, "--out", help="Also write the JSON to this file."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out file."),
    seed: int = typer.Option(0, "--seed", min=0),
    max_batches: int = typer.Option(None, "--max-batches", min=1, help="Limit training batches per epoch (smoke tests)."),
):
    """Instrument, base, wrist and tip Dice on real frames of a network trained on synthetic data only (BN update on/off).

    \b
    Example: tipseg bench sim-to-real data/small data/endovis17 --json --out docs/results/bench_sim_to_real.json
    """

    from tipseg.bench.sim_to_real import bench_sim_to_real

    _refuse_out(out, overwrite)
    result = bench_sim_to_real(model_or_dataset, real, preset_name, epochs, work, tuple(procedures or ()), seed,
                               max_batches)
    _save_json(result, out)
    if as_json:
        emit_json(result)
        return
    for mode, s in result["modes"].items():
        typer.echo(f"{result['model']['label']} on {result['real']['dataset']} (test-time {mode}): " + ", ".join(
            f"{k} {100 * v['mean']:.1f} [{100 * v['ci_low']:.1f}, {100 * v['ci_high']:.1f}]" for k, v in s["means"].items()))


_LR_SCHEDULE_HELP = "Override the preset's learning-rate schedule: step (the paper's StepLR) or cosine (docs/training.md)."


def _lr_schedule_option():
    """The one ``--lr-schedule`` option of train and cv."""
    return typer.Option(None, "--lr-schedule", help=_LR_SCHEDULE_HELP)


def _backbone_option():
    """The one ``--backbone`` option of train and cv."""
    return typer.Option(None, "--backbone", help="Override the preset's encoder CNN, for every method alike: resnet18, "
                        "resnet34 or efficientnet_lite0 (docs/model.md, 'Pretrained encoders').")


def _refuse_unused_backbone_weights(backbone_weights, methods) -> None:
    """A method whose encoder is not the CNN backbone (Swin's transformer) would leave --backbone-weights unused."""
    if backbone_weights is None:
        return
    from tipseg.errors import TipsegError
    from tipseg.models.registry import METHODS

    for name in {str(m).split("[")[0] for m in methods} & set(METHODS):
        if METHODS[name].no_backbone:
            raise TipsegError(f"--backbone-weights: {name} {METHODS[name].no_backbone}; leave them out for {name}")


def _backbone_weights_option():
    """The one ``--backbone-weights`` option of train and cv."""
    return typer.Option(None, "--backbone-weights", help="Pretrained encoder weights: a local file (a torchvision "
                        "ResNet state dict; EfficientNet-Lite0's), 'imagenet' (EfficientNet-Lite0's packaged "
                        "weights, the cpu preset's) or 'none' (from scratch). A --backbone other than the preset's "
                        "without them trains from scratch.")


# --- training, evaluation, cross-validation (issue 7) -----------------------------------------------
def _train_config(preset_name: str, method: str, variant: str | None, epochs: int | None, batch_size: int | None,
                  seed: int, config: str | None = None, **extra):
    """The TrainConfig of a preset (or of a YAML file) with the command line's overrides."""
    from typing import get_args

    from tipseg.config import (
        VARIANT_MODIFIERS,
        ModelVariant,
        TrainConfig,
        load_yaml_config,
        override_train_config,
        split_variant,
        train_config,
    )
    from tipseg.errors import TipsegError

    fields: dict = {}
    if variant is not None:
        given = variant
        variant, fields = split_variant(variant)
        if variant not in get_args(ModelVariant):
            raise TipsegError(f"unknown --variant {given!r}: a Table III variant ({', '.join(get_args(ModelVariant))}) "
                              f"then optional modifiers (+{', +'.join(VARIANT_MODIFIERS)}), e.g. full+skips+kinaug")
    over = {"method": method, "variant": variant, "epochs": epochs, "batch_size": batch_size, "seed": seed} | fields | extra
    if config:
        return override_train_config(load_yaml_config(TrainConfig, config).model_dump(), config, **over)
    return train_config(preset_name, **over)


_METHOD_HELP = ("vkgl (ours) or a baseline of the method registry (tipseg.models.METHODS; docs/extending.md); "
                "an unknown name is answered with the list.")
_VARIANT_HELP = ("VKGL ablation (Table III): vis, vis+gcn, vis+kin, vis+kin+gcn, full; then modifiers beyond the paper "
                 "(+skips: R at every decoder scale, gated per part; +kinaug: R re-rendered from perturbed kinematics "
                 "in training; +batchneg; +ncframes: contrastive negatives from other frames), e.g. full+skips+kinaug.")


@app.command("train")
def train_cmd(
    dataset: str = typer.Argument(..., help="Dataset folder (holds dataset.yaml)."),
    procedures: list[str] = typer.Option(..., "--procedures", "-p", help="Training procedures (repeatable)."),
    out: str = typer.Option(..., "--out", help="Run folder (checkpoints, logs, curves)."),
    method: str = typer.Option(None, "--method", help=_METHOD_HELP + " Default: vkgl, or the --config file's."),
    variant: str = typer.Option(None, "--variant", help=_VARIANT_HELP),
    preset_name: str = typer.Option("cpu", "--preset", help="paper (960x960, 100 epochs), cpu (160x128, 20), realtime (128x96, 20), tiny."),
    config: str = typer.Option(None, "--config", help="A TrainConfig YAML file instead of a preset."),
    epochs: int = typer.Option(None, "--epochs", min=1, help="Override the preset's epochs."),
    batch_size: int = typer.Option(None, "--batch-size", min=1),
    lr_schedule: str = _lr_schedule_option(),
    backbone: str = _backbone_option(),
    backbone_weights: str = _backbone_weights_option(),
    seed: int = typer.Option(None, "--seed", min=0, help="Training seed (default 0, or the --config file's)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its last.ckpt."),
    devices: str = typer.Option("1", "--devices", help="Devices per node (a number, or 'auto')."),
    num_nodes: int = typer.Option(1, "--num-nodes", min=1, help="Nodes (multi-node DDP; docs/training.md)."),
    accelerator: str = typer.Option("auto", "--accelerator", help="auto, cpu, gpu."),
    strategy: str = typer.Option("auto", "--strategy", help="auto, ddp, ddp_spawn, ... (Lightning)."),
    workers: int = typer.Option(None, "--workers", min=0, help="DataLoader worker processes."),
    cache_dir: str = typer.Option(None, "--cache-dir", help="Where rendered masks R are cached (default DATASET/.tipseg-cache)."),
    max_batches: int = typer.Option(None, "--max-batches", min=1, help="Limit training batches per epoch (smoke tests)."),
    calibration: str = _calibration_option(),
):
    """Train a network on some procedures of a dataset (Lightning; seeded; CSV + TensorBoard logs).

    \b
    Example: tipseg train data/synthetic -p cadaver_tme -p cadaver_fundoplication --out runs/tme --method vkgl
    """
    from tipseg.engine.train import train

    if method is not None:
        _check_method(method)  # before the config, whose name pattern would answer with a less helpful line
    # an option left out keeps the --config file's value (or the preset's): only what is given overrides it
    cfg = _train_config(preset_name, method, variant, epochs, batch_size, seed, config, num_workers=workers,
                        lr_schedule=lr_schedule, backbone=backbone, backbone_weights=backbone_weights)
    _refuse_unused_backbone_weights(backbone_weights, [cfg.method])
    if cfg.method != "vkgl" and variant:
        from tipseg.errors import TipsegError

        raise TipsegError(f"--variant is for vkgl only, not {cfg.method!r}")
    _check_method(cfg.method)
    dev = devices if devices == "auto" else int(devices)
    res = train(_calibrated(dataset, calibration), procedures, out, cfg, preset_name if not config else config,
                resume=resume, devices=dev,
                num_nodes=num_nodes, accelerator=accelerator, strategy=strategy, cache_dir=cache_dir,
                limit_train_batches=max_batches)
    if res.already_finished:
        typer.echo(f"{out}: already finished ({res.epochs} epochs); nothing trained. {res.checkpoint_line()}")
        return
    typer.echo(f"trained {cfg.label} for {res.epochs} epochs in {res.seconds:.0f} s; best checkpoint {res.best}. "
               f"{res.checkpoint_line()}")


def _check_method(method: str) -> None:
    from tipseg.models import check_method  # torch only once a verb needs it: `tipseg --help` stays fast

    check_method(method)


@app.command("evaluate")
def evaluate_cmd(
    checkpoint: str = typer.Argument(..., help="A checkpoint (RUN/checkpoints/best.ckpt)."),
    dataset: str = typer.Argument(..., help="Dataset folder; may be one the network never saw."),
    procedure: str = typer.Option(..., "--procedure", "-p", help="Procedure to score."),
    out: str = typer.Option(None, "--out", help="Folder for per-image CSVs and evaluation.json."),
    test_time: list[str] = typer.Option(None, "--test-time", help="none, bn (default, with none beside it) or tent; repeatable."),
    method: str = typer.Option(None, "--method", help="Refuse a checkpoint of another method."),
    preset_name: str = typer.Option(None, "--preset", help="Refuse a checkpoint of another preset."),
    cache_dir: str = typer.Option(None, "--cache-dir"),
    as_json: bool = typer.Option(False, "--json", help="Print the result as one JSON object."),
    correct_kinematics: bool = typer.Option(False, "--correct-kinematics", help="Close the loop: correct the "
                                            "kinematics from the predictions, re-render R, run the network again "
                                            "(docs/correction.md)."),
    correction_config: str = typer.Option(None, "--correction-config", help="A CorrectionConfig YAML file."),
    calibration: str = _calibration_option(),
):
    """Score a checkpoint on one procedure: Dice / IoU of tip, wrist, base, instrument, with and without test-time BN.

    \b
    Example: tipseg evaluate runs/tme/checkpoints/best.ckpt data/synthetic -p cadaver_tme --correct-kinematics
    """
    from tipseg.engine.evaluate import evaluate_checkpoint
    from tipseg.errors import TipsegError

    modes = test_time or ["bn", "none"]
    for m in modes:
        if m not in ("none", "bn", "tent"):
            raise TipsegError(f"unknown --test-time {m!r}; choose none, bn or tent")
    res = evaluate_checkpoint(checkpoint, _calibrated(dataset, calibration), procedure, modes, out, cache_dir,
                              expect_method=method, expect_preset=preset_name,
                              correction=_correction_config(correct_kinematics, correction_config))
    if as_json:
        emit_json(res)
        return
    for mode, s in res["modes"].items():
        typer.echo(f"{res['label']} on {procedure} (test-time {mode}): tip Dice {100 * s['tip_dice']:.1f}, "
                   f"IoU {100 * s['tip_iou']:.1f}; wrist {100 * s['wrist_dice']:.1f}, base {100 * s['base_dice']:.1f}, "
                   f"instrument {100 * s['instrument_dice']:.1f} ({s['images']} images, "
                   f"{100 * s['tip_empty_share']:.0f} % with no tip in label and prediction)")
        if "correction" in s:
            c, o = s["correction"], s["open_loop"]
            typer.echo(f"  closed loop: tip Dice {100 * o['tip_dice']:.1f} -> {100 * s['tip_dice']:.1f}; rendered tip IoU "
                       f"{c['render_tip_iou_before']} -> {c['render_tip_iou_after']}, median tip offset "
                       f"{c['tip_offset_px_before_median']} -> {c['tip_offset_px_after_median']} px, "
                       f"{c['corrections_per_s']} corrections/s")


def _correction_config(enabled: bool, path: str | None):
    """The CorrectionConfig of ``--correct-kinematics`` [``--correction-config FILE``], or None."""
    if not enabled and path is None:
        return None
    from tipseg.config import CorrectionConfig, load_yaml_config

    return load_yaml_config(CorrectionConfig, path) if path else CorrectionConfig()


@app.command("cv")
def cv_cmd(
    dataset: str = typer.Argument(..., help="Dataset folder (holds dataset.yaml, >= 2 procedures)."),
    methods: list[str] = typer.Option(..., "--methods", "-m", help="Methods (repeatable): vkgl or a baseline of the "
                                      "method registry (e.g. unet, colleoni), or a VKGL ablation such as 'vkgl[vis+gcn]'."),
    out: str = typer.Option(..., "--out", help="Results folder (runs/, tables, figures)."),
    variants: list[str] = typer.Option(None, "--variants", help="Also run these VKGL ablations (Table III)."),
    seeds: list[int] = typer.Option(None, "--seeds", help="Training seeds (repeatable; default 0)."),
    folds: list[str] = typer.Option(None, "--fold", help="Only these held-out procedures (default: all)."),
    preset_name: str = typer.Option("cpu", "--preset", help="paper, cpu, realtime or tiny."),
    config: str = typer.Option(None, "--config", help="A TrainConfig YAML file instead of a preset."),
    epochs: int = typer.Option(None, "--epochs", min=1),
    lr_schedule: str = _lr_schedule_option(),
    backbone: str = _backbone_option(),
    backbone_weights: str = _backbone_weights_option(),
    test_time: str = typer.Option("bn", "--test-time", help="Test-time adaptation for the tables: bn, none, tent."),
    cache_dir: str = typer.Option(None, "--cache-dir"),
    max_batches: int = typer.Option(None, "--max-batches", min=1, help="Limit training batches per epoch (smoke tests)."),
    robustness: list[str] = typer.Option(None, "--robustness", help="SCALE=DATASET: score the fold models on the same "
                                         "images with kinematics errors x SCALE (repeatable)."),
    report_only: bool = typer.Option(False, "--report-only", help="Train nothing: write the tables of finished folds."),
    correct_kinematics: bool = typer.Option(False, "--correct-kinematics", help="Also score the kinematics methods' "
                                            "fold models with the loop closed: closed_loop.md (docs/correction.md); "
                                            "with --robustness, at every scale too."),
    correction_config: str = typer.Option(None, "--correction-config", help="A CorrectionConfig YAML file."),
    allow_dirty: bool = typer.Option(False, "--allow-dirty", help="Train from a git work tree with uncommitted "
                                     "changes (also TIPSEG_ALLOW_DIRTY=1); the diff is recorded beside the results."),
):
    """Leave-one-procedure-out cross-validation; resumable; writes Tables I-III, statistics and figures.

    \b
    Example: tipseg cv data/synthetic --methods vkgl --methods unet --methods colleoni --out results/cv
    """
    from tipseg.engine.cross_validation import cross_validate
    from tipseg.errors import TipsegError
    from tipseg.provenance import dirty_allowed

    if test_time not in ("none", "bn", "tent"):
        raise TipsegError(f"unknown --test-time {test_time!r}; choose none, bn or tent")
    base = _train_config(preset_name, "vkgl", None, epochs, None, 0, config, test_time=test_time,
                         lr_schedule=lr_schedule, backbone=backbone, backbone_weights=backbone_weights)
    specs = list(methods) + [f"vkgl[{v}]" for v in (variants or [])]
    _refuse_unused_backbone_weights(backbone_weights, specs)
    scales = _parse_scales(robustness or [])
    res = cross_validate(dataset, specs, out, base, preset_name if not config else config, seeds or [0], folds,
                         cache_dir, limit_train_batches=max_batches, robustness=scales, report_only=report_only,
                         correction=_correction_config(correct_kinematics, correction_config),
                         allow_dirty=dirty_allowed(allow_dirty))
    not_run = f", {res['folds_missing']} not run yet" if res["folds_missing"] else ""
    typer.echo(f"{res['folds_run']} fold(s) trained, {res['folds_skipped']} already done{not_run}; results in {out}")
    for f in res["files"]:
        if f.endswith((".md", ".png")):
            typer.echo(f"  {f}")


@app.command("predict")
def predict_cmd(
    checkpoint: str = typer.Argument(..., help="A checkpoint (RUN/checkpoints/best.ckpt)."),
    source: str = typer.Argument(..., help="A dataset folder (with -p), a folder of images, or a video file."),
    out: str = typer.Option(..., "--out", help="Folder for labels/, overlays/, overlay.mp4 and predictions.jsonl."),
    procedure: str = typer.Option(None, "--procedure", "-p", help="Procedure, when SOURCE is a dataset."),
    kinematics: str = typer.Option(None, "--kinematics", help="kinematics.csv of a video source."),
    camera: str = typer.Option(None, "--camera", help="camera.yaml of a video source."),
    timestamps: str = typer.Option(None, "--timestamps", help="Frame timestamps of a video (one per line or frame,t)."),
    fps: float = typer.Option(None, "--fps", min=0.001, help="Frame rate, when there are no timestamps."),
    start: float = typer.Option(0.0, "--start", help="Timestamp of the first frame with --fps (s)."),
    instruments: str = typer.Option(None, "--instruments", help="A dataset folder whose instrument models to use."),
    fmt: str = typer.Option("ours", "--format", help="Label values: ours (0/1/2/3) or endovis (0/10/20/30)."),
    match: str = typer.Option("nearest", "--match", help="Frame-kinematics matching: nearest or interpolate (slerp)."),
    tolerance: float = typer.Option(DEFAULT_TOLERANCE_S, "--tolerance", min=0.0, help="Max age of the kinematics for a frame (s)."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    backend: str = typer.Option("torch", "--backend", help="torch, or onnx (with --onnx FILE from tipseg export)."),
    onnx: str = typer.Option(None, "--onnx", help="The ONNX file exported from this checkpoint (--backend onnx)."),
    precision: str = typer.Option(None, "--precision", help="fp32 or bf16 autocast (default: bf16 on cuda, fp32 on cpu)."),
    compile_net: bool = typer.Option(False, "--compile", help="torch.compile the network (PyTorch backend)."),
    correct_kinematics: bool = typer.Option(False, "--correct-kinematics", help="Close the loop: correct the "
                                            "kinematics from each prediction, re-render, segment again; writes "
                                            "corrected_kinematics.csv and hand_eye.csv/png (docs/correction.md)."),
    correction_config: str = typer.Option(None, "--correction-config", help="A CorrectionConfig YAML file."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace the predictions of another checkpoint or "
                                   "other settings in --out (a rerun of the same one resumes)."),
    calibration: str = _calibration_option(),
    calibrate_window: int = typer.Option(0, "--calibrate-window", min=0, help="With --correct-kinematics: keep a "
                                         "calibration of the constant terms up to date over the last N frames' "
                                         "segmentations (refitted every 10 frames); each frame's correction starts "
                                         "from it (docs/correction.md)."),
):
    """Segment every frame: label PNGs, overlays, an MP4 and one JSON line per frame; resumable.

    \b
    Example: tipseg predict runs/a/checkpoints/best.ckpt data/synthetic -p cadaver_tme --out pred/
    """
    from tipseg.errors import TipsegError
    from tipseg.inference.predict import open_source, predict_source

    if match not in ("nearest", "interpolate"):
        raise TipsegError(f"unknown --match {match!r}; choose nearest or interpolate")
    if backend not in ("torch", "onnx") or (backend == "onnx") != (onnx is not None):
        raise TipsegError("--backend onnx needs --onnx FILE (and --onnx needs --backend onnx); backends: torch, onnx")
    if calibrate_window and not correct_kinematics:
        raise TipsegError("--calibrate-window needs --correct-kinematics (it updates the loop's starting point)")
    if calibration is not None and procedure is None:
        raise TipsegError("--calibration applies to a dataset's procedure: give SOURCE as a dataset with -p")
    src = open_source(_calibrated(source, calibration), procedure, kinematics=kinematics, camera=camera,
                      timestamps=timestamps, fps=fps,
                      start=start, instruments=instruments, tolerance_s=tolerance)
    res = predict_source(checkpoint, src, out, fmt, match, tolerance, device, onnx=onnx, precision=precision,
                         compile=compile_net, warn=lambda m: typer.echo(f"warning: {m}", err=True),
                         correction=_correction_config(correct_kinematics, correction_config), overwrite=overwrite,
                         calibration_window=calibrate_window)
    n_problems = len(res["problems"])
    extra = f", {n_problems} frame(s) skipped with a warning" if n_problems else ""
    if res["unassigned_frames"]:
        typer.echo(f"warning: {len(res['unassigned_frames'])} frame(s) show predicted tip pixels far from every arm "
                   "in the kinematics (an instrument in view that the kinematics miss?)", err=True)
    typer.echo(f"wrote {res['written']} frames to {out} ({res['skipped']} already there{extra})")


@app.command("calibrate")
def calibrate_cmd(
    dataset: str = typer.Argument(..., help="Dataset folder (holds dataset.yaml)."),
    procedure: str = typer.Option(..., "--procedure", "-p", help="The procedure to calibrate (its terms stay put "
                                  "over it)."),
    out: str = typer.Option(..., "--out", help="Calibration file to write (YAML); the report (.report.md) and the "
                            "before/after picture (.overlay.png) go beside it."),
    frames: int = typer.Option(20, "--frames", min=1, help="Frames to calibrate from, chosen for tip visibility "
                               "and pose diversity."),
    window: int = typer.Option(None, "--window", min=1, help="Choose among the procedure's first WINDOW frames "
                               "(default: all); the other labelled frames are scored as held out."),
    checkpoint: str = typer.Option(None, "--checkpoint", help="Segment the frames with this trained network "
                                   "instead of reading their labels."),
    device: str = typer.Option("cpu", "--device", help="With --checkpoint: cpu or cuda."),
    config: str = typer.Option(None, "--config", help="A CalibrationConfig YAML file (priors, loss, rounds)."),
    drift: bool = typer.Option(False, "--drift/--no-drift", help=_DRIFT_HELP),
    drift_stage: str = typer.Option("joint", "--drift-stage", help=_DRIFT_STAGE_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing calibration file at --out."),
):
    """Estimate one procedure's constant kinematics errors (hand-eye, per-arm RCM and joint offsets) from frames.

    Fits every term jointly over the chosen frames (docs/correction.md); writes the calibration file that
    validate, render, train, evaluate and predict take with --calibration, a report with the residuals before
    and after on held-out frames, and a picture of both renders.

    \b
    Example: tipseg calibrate data/synthetic -p cadaver_tme --frames 20 --out tme.calib.yaml
    """
    from pathlib import Path

    from tipseg.config import CalibrationConfig, load_yaml_config
    from tipseg.correction.calibration import calibrate_procedure, report_paths, write_outputs
    from tipseg.data import read_dataset

    _refuse_out(out, overwrite)
    prior = _drift_prior(drift, drift_stage)
    for extra in report_paths(out):
        if extra.is_dir():
            raise TipsegError("is a folder; the calibration's report goes there", extra)
    cfg = load_yaml_config(CalibrationConfig, config) if config else CalibrationConfig()
    ds = read_dataset(dataset)
    segment, source = None, "labels"
    if checkpoint is not None:
        from tipseg.inference import Segmenter

        seg = Segmenter.from_checkpoint(checkpoint, device=device, instruments=ds.instrument_models())
        cam = ds.procedures[procedure].camera_left if procedure in ds.procedures else None

        def segment(frame):
            return seg.predict(frame.left, frame.kinematics, cam).labels

        source = f"segmentation of {checkpoint}"
    res = calibrate_procedure(ds, procedure, frames, window, segment, cfg, source=source, progress=None,
                              drift=prior)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    paths = write_outputs(res, out, ds, procedure)
    d, h = res.calibration.to_dict(), res.calibration.meta["report"]["held_out"]
    typer.echo(f"calibrated {procedure} from {len(res.chosen)} frames in {res.fit.seconds:.1f} s: hand-eye "
               f"correction {d['camera']['rotation_deg']:.2f} degrees, {d['camera']['translation_mm']:.2f} mm" +
               (f", drifting {d['camera_drift']['rotation_deg_over_window']:.2f} degrees and "
                f"{d['camera_drift']['translation_mm_over_window']:.2f} mm over the window" if "camera_drift" in d else "")
               + (f"; kinematics latency {d['kinematics_latency_ms']:g} ms" if "kinematics_latency_ms" in d else
                  ("; kinematics latency 0 ms (searched)" if res.fit.latency else "")))
    if h["frames"]:
        typer.echo(f"held-out frames ({h['frames']}): rendered tip IoU {h['tip_iou_before']} -> {h['tip_iou_after']}, "
                   f"median tip offset {h['tip_offset_px_before_median']} -> {h['tip_offset_px_after_median']} px")
    for f in res.calibration.meta["rcm_check"]["flagged"]:
        typer.echo(f"warning: {f['message']}", err=True)
    weak = res.calibration.meta["observability"]["set_by_prior"]
    if weak:
        typer.echo(f"note: set by the prior, not the images: {', '.join(weak)}", err=True)
    typer.echo(f"wrote {', '.join(str(p) for p in paths)}; apply it with --calibration {out}")


@app.command("export")
def export_cmd(
    checkpoint: str = typer.Argument(..., help="A checkpoint (RUN/checkpoints/best.ckpt)."),
    onnx: str = typer.Option(..., "--onnx", help="ONNX file to write."),
    dataset: str = typer.Option(None, "--dataset", help="Check on real frames (and their R) of this dataset."),
    procedure: str = typer.Option(None, "--procedure", "-p", help="Procedure of --dataset to check on."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing ONNX file."),
):
    """Export the network to ONNX (inputs: image and rendered part mask) and check it against PyTorch.

    \b
    Example: tipseg export runs/a/checkpoints/best.ckpt --onnx vkgl.onnx --dataset data/synthetic -p cadaver_tme
    """
    from pathlib import Path

    from tipseg.errors import TipsegError
    from tipseg.inference.export import export_onnx

    if procedure is not None and dataset is None:
        raise TipsegError(f"--procedure {procedure} needs --dataset (the dataset whose frames check the export)")
    if Path(onnx).is_file() and not overwrite:
        raise TipsegError("exists; pass --overwrite to replace it", onnx)
    res = export_onnx(checkpoint, onnx, dataset, procedure)
    typer.echo(f"wrote {res['onnx']} ({res['method']}, preset {res['preset']}, input {res['input_hw']}); onnxruntime "
               f"vs PyTorch on {res['checked_frames']} {'real' if res['real_inputs'] else 'random'} input(s): max abs "
               f"logit difference {res['max_abs_logit_diff']:.2e}, labels agree on {100 * res['label_agreement']:.2f} %")


def _parse_scales(items: list[str]) -> dict[float, str]:
    from tipseg.errors import TipsegError

    scales = {}
    for item in items:
        scale, sep, path = item.partition("=")
        try:
            scales[float(scale)] = path
        except ValueError:
            sep = ""
        if not sep or not path:
            raise TipsegError(f"--robustness {item!r}: expected SCALE=DATASET, e.g. 0.5=data/dev0.5")
    return scales


@app.command("demo")
def demo_cmd(
    out: str = typer.Option("demo-out", "--out", help="Folder for the demo's dataset, runs, pictures and report."),
    frames: int = typer.Option(24, "--frames", min=2, help="Frames per procedure."),
    epochs: int = typer.Option(15, "--epochs", min=1, help="Training epochs of each network."),
    seed: int = typer.Option(0, "--seed", min=0),
):
    """Synthesise a small dataset, train ours and a U-Net on four procedures, test both on the fifth, write a report.

    \b
    Example: tipseg demo --out demo-out
    """
    from tipseg.demo import run_demo

    res = run_demo(out, frames, seed, epochs, log=lambda m: typer.echo(m, err=True))
    typer.echo("\n".join(res.summary))
    for label, s in res.scores.items():
        typer.echo(f"{label}: tip Dice {s['tip_dice']:.1f}, IoU {s['tip_iou']:.1f} on the unseen procedure")
    typer.echo(f"dataset: {res.dataset}\ncontact sheet: {res.sheet}\nreport: {res.report}")
