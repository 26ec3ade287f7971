"""``tipseg demo``: the whole method on a small synthetic dataset, in about ten minutes on two CPU cores.

1. generate 5 procedures x ``frames`` frames (the ``small`` preset's look and size) with ``tipseg synth``;
2. validate it as a user's dataset would be (``tipseg validate``);
3. draw its contact sheet (image, labels, the mask R rendered from the kinematics; ``tipseg show``);
4. train ours (VKGL) and a U-Net on four procedures and test both on the fifth, the procedure neither
   saw (``tipseg cv --fold``, the ``cpu`` preset with ``epochs`` epochs);
5. write ``report.md``: tip Dice and IoU of each, the qualitative grid of the hardest frames, and where
   every file came from.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from tipseg.atomic import write_text_atomic

DEMO_TEST_PROCEDURE = "cadaver_tme"
#: written into a demo's folder, so a rerun into it is known to replace only the demo's own files
DEMO_MARKER = ".tipseg-demo"


def _check_out(out: Path) -> None:
    """The ``--out`` contract of the demo's folder: not a file; new, empty, or an earlier demo's folder (its
    data/ is regenerated, its cv/ resumed). Any other folder is refused: data/ there would be replaced."""
    from tipseg.errors import TipsegError

    if out.exists() and not out.is_dir():
        raise TipsegError("exists and is a file; --out must be a folder for the demo", out)
    if out.is_dir() and any(out.iterdir()) and not ((out / DEMO_MARKER).exists() or (out / "report.md").is_file()):
        raise TipsegError("is a folder that holds other files, not an earlier demo's; choose a new --out (the demo "
                          "writes data/, cv/, sheet.png and report.md there)", out)


@dataclass
class DemoResult:
    dataset: Path
    sheet: Path
    report: Path
    frames: int
    scores: dict  #: label -> {"tip_dice", "tip_iou"} on the held-out procedure
    summary: list[str]


def _tables(files: list[str], cv: Path) -> list[str]:
    """The Markdown tables among the cv files, as paths under ``cv`` (the test-time-BN-off tables sit in a
    subfolder under the same names: by name alone they read as listed twice)."""
    return [Path(f).relative_to(cv).as_posix() for f in files if f.endswith(".md")]


def run_demo(out: str | Path, frames: int = 24, seed: int = 0, epochs: int = 15, preset: str = "cpu",
             progress: bool | None = None, max_batches: int | None = None, log=None) -> DemoResult:
    from tipseg.config import SYNTH_PRESETS, SynthConfig, load_config, train_config
    from tipseg.data.validate import validate_dataset
    from tipseg.engine.cross_validation import cross_validate
    from tipseg.errors import TipsegError
    from tipseg.synth.contact_sheet import contact_sheet
    from tipseg.synth.generator import generate

    out = Path(out)
    _check_out(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / DEMO_MARKER).touch()
    log = log or (lambda msg: None)
    cfg = load_config(SynthConfig, SYNTH_PRESETS["small"].model_dump() | {"frames_per_procedure": frames, "seed": seed})
    dataset = out / "data"
    log(f"[demo] 1/4 synthesising 5 procedures x {frames} frames into {dataset}")
    generate(dataset, cfg, overwrite=True, progress=progress)
    report = validate_dataset(dataset)
    if not report.ok:
        raise TipsegError(f"the generated dataset does not validate: {report.problems[0]}", dataset)
    log("[demo] 2/4 contact sheet")
    sheet = Path(contact_sheet(dataset, out / "sheet.png", overwrite=True))
    log(f"[demo] 3/4 training ours (vkgl) and unet on 4 procedures ({epochs} epochs each), testing on {DEMO_TEST_PROCEDURE}")
    base = train_config(preset, epochs=epochs, seed=seed)
    res = cross_validate(dataset, ["vkgl", "unet"], out / "cv", base, preset, folds=[DEMO_TEST_PROCEDURE],
                         progress=progress, log=log, limit_train_batches=max_batches)
    rows = json.loads((out / "cv" / "table1.json").read_text())["rows"]
    scores = {r["label"]: {"tip_dice": r["tip_dice"], "tip_iou": r["tip_iou"]} for r in rows}
    log("[demo] 4/4 report")
    lines = [
        "# tipseg demo",
        "",
        (f"Synthetic data: 5 procedures x {frames} frames (`small` look, seed {seed}); trained on four procedures, "
         f"tested on **{DEMO_TEST_PROCEDURE}**, which neither network saw. Preset `{preset}`, {epochs} epochs, "
         "test-time BN update on."),
        "",
        "| method | tip Dice | tip IoU |",
        "|---|---|---|",
        *[f"| {lab} | {s['tip_dice']:.1f} | {s['tip_iou']:.1f} |" for lab, s in scores.items()],
        "",
        "Hardest frames (image, label, R rendered from the kinematics, each method's prediction):",
        "",
        "![qualitative](cv/qualitative.png)",
        "",
        "The data: ![contact sheet](sheet.png)",
        "",
        f"Made by `tipseg demo --out {out}`; tables in `cv/` ({', '.join(_tables(res['files'], out / 'cv'))}).",
    ]
    path = out / "report.md"
    write_text_atomic(path, "\n".join(lines) + "\n")
    return DemoResult(dataset, sheet, path, 5 * frames, scores, report.summary_lines())
