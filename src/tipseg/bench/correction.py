"""``tipseg bench correction``: kinematics correction on a fixed set of frames, and the labels it is fitted to."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import cv2
import numpy as np

from tipseg.config import SYNTH_PRESETS, CorrectionConfig, RenderConfig
from tipseg.correction.closed_loop import ClosedLoop, summarise_steps
from tipseg.data.format import read_dataset
from tipseg.data.splits import check_procedures
from tipseg.errors import TipsegError
from tipseg.parts import PART_IDS, TIP_ID
from tipseg.provenance import provenance
from tipseg.render import KinematicsRenderer
from tipseg.synth.generator import generate


def degrade_segmentation(labels, rng, tip_drop: float = 0.2):
    """A label map made as wrong as a network's: eroded or dilated by a pixel (one or the other per frame),
    and ``tip_drop`` of the tip pixels removed on one side (a random direction), as a missed jaw is."""
    out = labels.copy()
    kernel = np.ones((3, 3), np.uint8)
    grow = rng.random() < 0.5
    for k in PART_IDS.values():
        m = (labels == k).astype(np.uint8)
        m2 = cv2.dilate(m, kernel) if grow else cv2.erode(m, kernel)
        out[(m2 == 0) & (m == 1)] = 0
        out[(m2 == 1) & (out == 0)] = k
    ys, xs = np.nonzero(out == TIP_ID)
    if len(xs):
        d = rng.normal(size=2)
        proj = xs * d[0] + ys * d[1]
        cut = proj >= np.quantile(proj, 1 - tip_drop)
        out[ys[cut], xs[cut]] = 0
    return out


DEFAULT_CORRECTION_DATASET = "data/small"


def default_dataset(path: str | Path = DEFAULT_CORRECTION_DATASET, preset: str = "small", seed: int = 0) -> Path:
    """The synthetic dataset at ``path``, generated there (``preset``, ``seed``) when it does not exist yet.

    A fresh clone holds no data (``data/`` is ignored by git): a benchmark that defaults to ``data/small``
    makes it on first use instead of failing, and later runs reuse it.
    """
    path = Path(path)
    if not (path / "dataset.yaml").is_file():
        if path.exists() and any(path.iterdir()):
            raise TipsegError("exists but holds no dataset.yaml; pass --dataset or remove the folder", path)
        print(f"{path}: no dataset yet; synthesising the {preset!r} preset, seed {seed} (once)", file=sys.stderr)
        generate(path, SYNTH_PRESETS[preset].model_copy(update={"seed": seed}), overwrite=path.exists())
    return path


def bench_correction(dataset: str | None = None, procedures: tuple[str, ...] | None = None, frames: int = 7,
                     width: int = 1280, height: int = 960, segmentation: str = "degraded", seed: int = 0,
                     config=None) -> dict:
    """Kinematics correction on a fixed set: ``frames`` evenly spaced frames of each procedure (default: the
    first three), the camera scaled to ``width x height``.

    Per frame, as in a stream (:class:`tipseg.correction.ClosedLoop`, frames in time order): fit the
    correction to the segmentation (``labels``, or ``degraded`` labels: :func:`degrade_segmentation`), then
    re-render R at ``width x height`` (decimation 10, s = 2). ``latency_ms``: that fit + re-render, wall
    clock, after one untimed warm-up frame per procedure (mesh decimation is cached per instrument);
    ``corrections_per_s`` = 1 / its mean. The rendered tip IoU and the median per-arm tip offset
    against the labels are measured at the dataset's own size (640x480 for ``small``), before and after.
    """
    if segmentation not in ("labels", "degraded"):
        raise TipsegError(f"unknown segmentation {segmentation!r}; choose labels or degraded")
    cfg = config or CorrectionConfig()
    ds = read_dataset(default_dataset() if dataset is None else dataset)
    names = check_procedures(ds, procedures) if procedures else list(ds.procedures)[:3]
    instruments = ds.instrument_models()
    # one renderer of each kind for every procedure: the re-render (the timed step's) and the exact one the
    # scores are rendered with
    fast, exact = KinematicsRenderer(RenderConfig()), KinematicsRenderer(RenderConfig(decimation=10, scale=1))
    rng = np.random.default_rng(seed)

    def big_camera(proc):
        return proc.camera_left.scaled(width / proc.camera_left.width)

    def resized(seg, big):
        return cv2.resize(seg, (big.width, big.height), interpolation=cv2.INTER_NEAREST)

    # one untimed step first: each instrument's decimated meshes are built once and cached, so the steady
    # state of a stream is what is timed
    for name in names:
        proc = ds.procedures[name]
        fr = proc.load_frame(0, load_left=False, load_right=False)
        big = big_camera(proc)
        ClosedLoop(instruments, fast, cfg).step(big, fr.kinematics, resized(fr.labels, big))
    rows, by_procedure = [], {}
    for name in names:
        proc = ds.procedures[name]
        cam, big = proc.camera_left, big_camera(proc)
        loop = ClosedLoop(instruments, fast, cfg, score_render=exact)
        for i in np.linspace(0, len(proc.frames) - 1, frames).round().astype(int):
            fr = proc.load_frame(int(i), load_left=False, load_right=False)
            seg = fr.labels if segmentation == "labels" else degrade_segmentation(fr.labels, rng)
            step = loop.step(big, fr.kinematics, resized(seg, big), fr.labels, fr.instances, score_camera=cam)
            by_procedure.setdefault(name, []).append({"correction_ms": step.latency_ms, **step.scores})
        rows += by_procedure[name]

    def summary(rs):
        s = summarise_steps(rs, iou_digits=3, ms_digits=1)
        return {"frames": s["frames"], "tip_iou_before": s["render_tip_iou_before"],
                "tip_iou_after": s["render_tip_iou_after"],
                "tip_offset_px_before_median": s["tip_offset_px_before_median"],
                "tip_offset_px_after_median": s["tip_offset_px_after_median"], "latency_ms_p50": s["latency_ms_p50"],
                "latency_ms_p95": s["latency_ms_p95"], "corrections_per_s": s["corrections_per_s"]}

    return {"benchmark": "correction", "dataset": str(ds.root), "segmentation": segmentation,
            "camera": f"{width}x{height}", "evaluated_at": f"{ds.procedures[names[0]].camera_left.width}x"
            f"{ds.procedures[names[0]].camera_left.height}", **summary(rows),
            "per_procedure": {n: summary(by_procedure[n]) for n in names},
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
            "provenance": provenance(cfg.model_dump(mode="json"), seed)}
