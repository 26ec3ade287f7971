"""``tipseg render``: the rendered part mask R of every frame of a dataset, written to a folder.

Rendering itself (kinematics -> R) is :mod:`tipseg.render`, which knows nothing of datasets; this module
reads the dataset, checks the output folder and writes ``<out>/<procedure>/<frame>.png`` (labels 0-3) and
``<frame>_preview.png`` (R blended over the left image).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from tipseg.atomic import write_png_atomic
from tipseg.config import RenderConfig
from tipseg.data.format import KINEMATICS_CSV, Dataset, read_dataset
from tipseg.data.kinematics import DEFAULT_TOLERANCE_S
from tipseg.errors import TipsegError
from tipseg.instruments.cad import load_instrument
from tipseg.progress import track
from tipseg.render import KinematicsRenderer


def render_dataset(dataset: str | Path | Dataset, out: str | Path, procedures: Sequence[str] | None = None,
                   config: RenderConfig | None = None, tolerance_s: float | None = None,
                   progress: bool | None = None, instrument_pixels: dict[str, int] | None = None,
                   overwrite: bool = False) -> int:
    """Write R for every frame: ``<out>/<procedure>/<frame>.png`` (labels 0-3) and ``<frame>_preview.png``.

    The preview is the rendered mask blended over the left image. Each file is written to a temporary
    name and renamed, so an interrupted run leaves only whole files. Returns the number of frames;
    ``instrument_pixels``, if given, receives each procedure's total of rendered instrument pixels.

    ``out`` is a folder: a file there is an error, and so is a folder that holds anything unless
    ``overwrite`` (then the old renders of the procedures rendered, ``<frame>[_preview].png``, are removed
    first; nothing else is touched); the dataset folder itself is refused.
    Procedures without kinematics (an image-only dataset) are refused: there is nothing to render.
    """
    ds = read_dataset(dataset) if not hasattr(dataset, "procedures") else dataset
    names = list(procedures) if procedures else list(ds.procedures)
    for n in names:
        if n not in ds.procedures:
            raise TipsegError(f"no procedure {n!r}; the dataset has {list(ds.procedures)}", Path(ds.root) / "dataset.yaml")
    _check_kinematics(ds, names)
    out = Path(out)
    if out.resolve() == Path(ds.root).resolve():
        raise TipsegError("is the dataset folder itself; choose another --out for the renders", out)
    _check_out_folder(out, overwrite)
    if overwrite:  # what a render writes, <frame>.png and <frame>_preview.png (frame ids are digits by default)
        for n in names:
            ids = {r.frame_id for r in ds.procedures[n].frames}
            for old in (out / n).glob("*.png") if (out / n).is_dir() else ():
                stem = old.stem.removesuffix("_preview")
                if stem in ids or stem.isdigit():
                    old.unlink()
    instruments = {t: load_instrument(spec, ds.root) for t, spec in ds.instruments.items()}
    renderer = KinematicsRenderer(config)
    tol = DEFAULT_TOLERANCE_S if tolerance_s is None else tolerance_s
    jobs = [(ds.procedures[n], i) for n in names for i in range(len(ds.procedures[n].frames))]
    for proc, i in track(jobs, "rendering kinematics", enabled=progress):
        frame = proc.load_frame(i, tol, load_right=False, load_labels=False)
        res = renderer.render_frame(proc.camera_left, frame.kinematics, instruments)
        if instrument_pixels is not None:
            instrument_pixels[proc.name] = instrument_pixels.get(proc.name, 0) + int(np.count_nonzero(res.labels))
        folder = out / proc.name
        folder.mkdir(parents=True, exist_ok=True)
        write_png_atomic(folder / f"{frame.frame_id}.png", res.labels)
        write_png_atomic(folder / f"{frame.frame_id}_preview.png", res.preview(frame.left)[..., ::-1])
    return len(jobs)


def _check_kinematics(ds: Dataset, names: Sequence[str]) -> None:
    """Refuse procedures that have no kinematics.csv (an image-only dataset, e.g. from ``import endovis``)."""
    missing = [n for n in names if not ds.procedures[n].has_kinematics]
    if not missing:
        return
    others = [n for n in ds.procedures if ds.procedures[n].has_kinematics]
    hint = f"; render the others with -p {' -p '.join(others)}" if others else " (an image-only dataset)"
    raise TipsegError(f"no kinematics to render: {', '.join(missing)} {'has' if len(missing) == 1 else 'have'} "
                      f"no {KINEMATICS_CSV}{hint}", Path(ds.root) / missing[0] / KINEMATICS_CSV)


def _check_out_folder(out: Path, overwrite: bool) -> None:
    """The ``--out`` contract of a folder output: not a file; empty or new unless ``overwrite``."""
    if out.exists() and not out.is_dir():
        raise TipsegError("exists and is a file; --out must be a folder for the renders", out)
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise TipsegError("is not empty (renders of an earlier run?); pass --overwrite to render over them, "
                          "or choose a new --out", out)
