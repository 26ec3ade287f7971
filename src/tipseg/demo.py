"""``tipseg demo``: the whole pipeline so far on a small synthetic dataset, in about a minute on a CPU.

1. generate 5 procedures x ``frames`` frames (the ``small`` preset's look and size) with ``tipseg synth``;
2. validate it as a user's dataset would be (``tipseg validate``);
3. render the kinematics of every frame into part masks R (``tipseg render``);
4. draw the contact sheet (``tipseg show``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass
class DemoResult:
    dataset: Path
    renders: Path
    sheet: Path
    frames: int
    summary: list[str]


def run_demo(out: str | Path, frames: int = 4, seed: int = 0, progress: bool | None = None) -> DemoResult:
    from tipseg.config import SYNTH_PRESETS, SynthConfig, load_config
    from tipseg.data.validate import validate_dataset
    from tipseg.errors import TipsegError
    from tipseg.render import render_dataset
    from tipseg.synth.contact_sheet import contact_sheet
    from tipseg.synth.generator import generate

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = load_config(SynthConfig, SYNTH_PRESETS["small"].model_dump() | {"frames_per_procedure": frames, "seed": seed})
    dataset = out / "data"
    generate(dataset, cfg, overwrite=True, progress=progress)
    report = validate_dataset(dataset)
    if not report.ok:
        raise TipsegError(f"the generated dataset does not validate: {report.problems[0]}", dataset)
    n = render_dataset(dataset, out / "renders", progress=progress)
    sheet = contact_sheet(dataset, out / "sheet.png")
    return DemoResult(dataset, out / "renders", Path(sheet), n, report.summary_lines())
