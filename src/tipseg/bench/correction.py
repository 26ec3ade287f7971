"""``tipseg bench correction``: kinematics correction on a fixed set of frames, and the labels it is fitted to."""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path

from tipseg.errors import TipsegError


def degrade_segmentation(labels, rng, tip_drop: float = 0.2):
    """A label map made as wrong as a network's: eroded or dilated by a pixel (one or the other per frame),
    and ``tip_drop`` of the tip pixels removed on one side (a random direction), as a missed jaw is."""
    import cv2
    import numpy as np

    out = labels.copy()
    kernel = np.ones((3, 3), np.uint8)
    grow = rng.random() < 0.5
    for k in (1, 2, 3):
        m = (labels == k).astype(np.uint8)
        m2 = cv2.dilate(m, kernel) if grow else cv2.erode(m, kernel)
        out[(m2 == 0) & (m == 1)] = 0
        out[(m2 == 1) & (out == 0)] = k
    ys, xs = np.nonzero(out == 3)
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
    from tipseg.config import SYNTH_PRESETS
    from tipseg.synth.generator import generate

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

    Per frame, as in a stream (:class:`tipseg.correction.StreamCorrector`, frames in time order): fit the
    correction to the segmentation (``labels``, or ``degraded`` labels: :func:`degrade_segmentation`), then
    re-render R at ``width x height`` (decimation 10, s = 2). ``latency_ms``: that fit + re-render, wall
    clock, after one untimed warm-up frame per procedure (mesh decimation is cached per instrument);
    ``corrections_per_s`` = 1 / its mean. The rendered tip IoU and the median per-arm tip offset
    against the labels are measured at the dataset's own size (640x480 for ``small``), before and after.
    """
    import cv2
    import numpy as np

    from tipseg.config import CorrectionConfig, RenderConfig
    from tipseg.correction import StreamCorrector, tip_iou, tip_offsets
    from tipseg.data import read_dataset
    from tipseg.errors import TipsegError
    from tipseg.instruments import load_instrument
    from tipseg.provenance import provenance
    from tipseg.render import KinematicsRenderer

    if segmentation not in ("labels", "degraded"):
        raise TipsegError(f"unknown segmentation {segmentation!r}; choose labels or degraded")
    cfg = config or CorrectionConfig()
    ds = read_dataset(default_dataset() if dataset is None else dataset)
    from tipseg.data.splits import check_procedures

    names = check_procedures(ds, procedures) if procedures else list(ds.procedures)[:3]
    instruments = {t: load_instrument(s, ds.root) for t, s in ds.instruments.items()}
    fast, exact = KinematicsRenderer(RenderConfig()), KinematicsRenderer(RenderConfig(decimation=10, scale=1))
    rng = np.random.default_rng(seed)

    def correct(corrector, big, fr, seg):
        """The timed step: fit the correction to ``seg`` (resized to ``big``) and re-render R at ``big``."""
        seg_big = cv2.resize(seg, (big.width, big.height), interpolation=cv2.INTER_NEAREST)
        t = time.perf_counter()
        fixed = corrector.correct(big, fr.kinematics, seg_big).correction.apply(fr.kinematics)
        fast.render_frame(big, fixed, instruments)
        return fixed, time.perf_counter() - t

    # one untimed step first: each instrument's decimated meshes are built once and cached, so the steady
    # state of a stream is what is timed
    for name in names:
        proc = ds.procedures[name]
        fr = proc.load_frame(0, load_right=False)
        correct(StreamCorrector(instruments, cfg), proc.camera_left.scaled(width / proc.camera_left.width), fr, fr.labels)
    rows = []
    for name in names:
        proc = ds.procedures[name]
        cam = proc.camera_left
        big = cam.scaled(width / cam.width)
        corrector = StreamCorrector(instruments, cfg)
        for i in np.linspace(0, len(proc.frames) - 1, frames).round().astype(int):
            fr = proc.load_frame(int(i), load_right=False)
            seg = fr.labels if segmentation == "labels" else degrade_segmentation(fr.labels, rng)
            fixed, latency = correct(corrector, big, fr, seg)
            before, after = exact.render_frame(cam, fr.kinematics, instruments), exact.render_frame(cam, fixed, instruments)
            ob = tip_offsets(before.labels, before.arm_ids, fr.labels, fr.instances)
            oa = tip_offsets(after.labels, after.arm_ids, fr.labels, fr.instances)
            rows.append({"procedure": name, "frame": int(i), "latency_ms": 1000 * latency,
                         "tip_iou_before": tip_iou(before.labels, fr.labels), "tip_iou_after": tip_iou(after.labels, fr.labels),
                         "offset_before": float(np.median(list(ob.values()))) if ob else math.nan,
                         "offset_after": float(np.median(list(oa.values()))) if oa else math.nan})

    def summary(rs):
        lat = np.array([r["latency_ms"] for r in rs])
        return {"frames": len(rs),
                "tip_iou_before": round(float(np.mean([r["tip_iou_before"] for r in rs])), 3),
                "tip_iou_after": round(float(np.mean([r["tip_iou_after"] for r in rs])), 3),
                "tip_offset_px_before_median": round(float(np.nanmedian([r["offset_before"] for r in rs])), 2),
                "tip_offset_px_after_median": round(float(np.nanmedian([r["offset_after"] for r in rs])), 2),
                "latency_ms_p50": round(float(np.percentile(lat, 50)), 1),
                "latency_ms_p95": round(float(np.percentile(lat, 95)), 1),
                "corrections_per_s": round(float(1000 / lat.mean()), 2)}

    return {"benchmark": "correction", "dataset": str(ds.root), "segmentation": segmentation,
            "camera": f"{width}x{height}", "evaluated_at": f"{ds.procedures[names[0]].camera_left.width}x"
            f"{ds.procedures[names[0]].camera_left.height}", **summary(rows),
            "per_procedure": {n: summary([r for r in rows if r["procedure"] == n]) for n in names},
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
            "provenance": provenance(cfg.model_dump(mode="json"), seed)}
