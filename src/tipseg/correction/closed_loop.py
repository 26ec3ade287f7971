"""The closed loop (docs/correction.md): segmentation -> kinematics correction -> re-rendered R.

One :class:`ClosedLoop` serves every caller: ``tipseg evaluate`` / ``cv --correct-kinematics`` (the
network's first-pass predictions of a procedure), :class:`tipseg.inference.Segmenter` (``predict`` and
live streams, frame by frame) and ``tipseg bench correction`` (labels or degraded labels). Frames come
in already loaded (kinematics, and labels when there are any), in time order; per frame
:meth:`ClosedLoop.step`

1. fits a correction of the kinematics to the segmentation with a :class:`StreamCorrector` (warm start
   from the previous frame, camera prior centred on the filtered hand-eye ``E``),
2. applies it (``k' = C(k)``) and re-renders R from ``k'``,
3. scores, when the frame has labels, the render of ``k`` and of ``k'`` against them: rendered tip IoU
   and the median over arms of the tip offset (centroid distance, pixels).

What a robot team feeds back is written by :meth:`ClosedLoop.write`: ``corrected_kinematics.csv`` (the
format of kinematics.csv), ``hand_eye.csv`` and ``hand_eye.png``. A value that is not defined (no arm whose
tip is both rendered and labelled) is ``None`` in the rows, an empty cell in CSV, and left out of the
summary's medians.
"""

from __future__ import annotations

import csv
import io
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tipseg.atomic import atomic_open, temporary_name, write_bytes_atomic
from tipseg.config import CorrectionConfig, RenderConfig
from tipseg.correction.metrics import tip_iou, tip_offsets
from tipseg.correction.stream import StreamCorrector
from tipseg.data.kinematics import KinematicsRow, write_kinematics
from tipseg.geometry import PinholeCamera
from tipseg.render import KinematicsRenderer, RenderResult

#: per-frame columns a closed loop adds to a frame's scores (in this order)
STEP_COLUMNS = ("correction_ms", "render_tip_iou_before", "render_tip_iou_after", "tip_offset_px_before",
                "tip_offset_px_after")


@dataclass
class LoopStep:
    """One frame through the loop."""

    kinematics: object  #: the corrected FrameKinematics
    render: RenderResult  #: R of the corrected kinematics (at the step's camera)
    latency_ms: float  #: fit + apply + re-render, wall clock
    scores: dict = field(default_factory=dict)  #: render_tip_iou_* / tip_offset_px_* before and after (labelled frames)

    def row(self) -> dict:
        """The step's per-frame columns (:data:`STEP_COLUMNS`) as result files hold them: rounded, ``None``
        where a value is not defined."""
        digits = {"render_tip_iou_before": 5, "render_tip_iou_after": 5, "tip_offset_px_before": 3,
                  "tip_offset_px_after": 3}
        return {"correction_ms": round(self.latency_ms, 2),
                **{k: None if v is None else round(v, digits[k]) for k, v in self.scores.items()}}


@dataclass
class CorrectedRenders:
    """The corrected R of each frame, read like a render cache (``labels(procedure, index)``); a frame not
    corrected falls back to ``base`` (the RenderCache of the logged kinematics)."""

    base: object
    renders: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)

    @property
    def tolerance_s(self) -> float:
        return self.base.tolerance_s

    def labels(self, procedure: str, index: int) -> np.ndarray:
        r = self.renders.get((procedure, index))
        return r if r is not None else self.base.labels(procedure, index)


def _median_offset(render: RenderResult, labels: np.ndarray, instances: np.ndarray) -> float | None:
    off = tip_offsets(render.labels, render.arm_ids, labels, instances)
    return float(np.median(list(off.values()))) if off else None


def summarise_steps(rows: list[dict], iou_digits: int = 4, ms_digits: int = 2) -> dict:
    """Over per-frame rows (:meth:`LoopStep.row`, or raw ``scores`` with ``correction_ms``): the mean rendered
    tip IoU and the median tip offset before and after (undefined values left out), the latency's median and
    95th percentile, and corrections per second (1 / the mean latency)."""
    def col(k):
        return np.array([r[k] for r in rows if r.get(k) not in (None, "")], float)

    lat = col("correction_ms")
    out = {"frames": len(rows),
           "corrections_per_s": round(float(1000 / lat.mean()), 2) if len(lat) else None,
           "latency_ms_p50": round(float(np.median(lat)), ms_digits) if len(lat) else None,
           "latency_ms_p95": round(float(np.percentile(lat, 95)), ms_digits) if len(lat) else None}
    for k in ("render_tip_iou_before", "render_tip_iou_after"):
        v = col(k)
        out[k] = round(float(v.mean()), iou_digits) if len(v) else None
    for k in ("tip_offset_px_before", "tip_offset_px_after"):
        v = col(k)
        out[k + "_median"] = round(float(np.median(v)), 2) if len(v) else None
    return out


def _renderer(r: RenderConfig | KinematicsRenderer) -> KinematicsRenderer:
    """A renderer given as one (shared, e.g. warm across procedures) or as its config."""
    return r if isinstance(r, KinematicsRenderer) else KinematicsRenderer(r)


class ClosedLoop:
    """``loop.step(camera, kinematics, segmentation, labels, instances)`` frame after frame (time order).

    ``render``: the RenderConfig (or a renderer) of the re-rendered R; ``score_render``: the one the
    before/after scores are rendered with (default: the same, and the re-rendered R itself is scored).
    ``instruments``: ``{type: InstrumentModel}``.
    """

    def __init__(self, instruments: dict, render: RenderConfig | KinematicsRenderer | None = None,
                 config: CorrectionConfig | None = None, score_render: RenderConfig | KinematicsRenderer | None = None,
                 calibration_window: int = 0, calibration_every: int = 10):
        self.instruments = instruments
        #: with ``calibration_window`` frames: the constant terms, re-estimated over a sliding window of the frames'
        #: segmentations (tipseg.correction.calibration.OnlineCalibration); each frame's correction then starts from
        #: the calibrated kinematics
        self.online = None
        if calibration_window:
            from tipseg.correction.calibration import OnlineCalibration

            self.online = OnlineCalibration(instruments, calibration_window, calibration_every)
        self.config = config or CorrectionConfig()
        self.corrector = StreamCorrector(instruments, self.config)
        self.renderer = _renderer(render or RenderConfig())
        self.scorer = _renderer(score_render) if score_render is not None else self.renderer
        self.steps: list[LoopStep] = []
        self.corrected: list = []  #: the corrected FrameKinematics of every frame corrected

    @property
    def history(self) -> list[dict]:
        """The stream corrector's filtered hand-eye and per-frame camera correction, one row per frame."""
        return self.corrector.history

    def correct(self, camera: PinholeCamera, kinematics, segmentation: np.ndarray):
        """Fit the correction to ``segmentation`` (a label map of ``camera``'s size) and apply it: ``C(k)`` (from the
        online calibration's kinematics, when there is one)."""
        start = kinematics
        if self.online is not None and self.online.calibration is not None:
            start = self.online.calibration.apply(kinematics)
        fixed = self.corrector.correct(camera, start, segmentation).correction.apply(start)
        self.corrected.append(fixed)
        if self.online is not None and self.online.add(camera, kinematics, segmentation):
            # the per-frame state was relative to the old calibration: start the filter and warm start afresh
            old = self.corrector
            self.corrector = StreamCorrector(self.instruments, self.config, old.fitter)
            self.corrector.history = old.history
        return fixed

    def step(self, camera: PinholeCamera, kinematics, segmentation: np.ndarray, labels: np.ndarray | None = None,
             instances: np.ndarray | None = None, score_camera: PinholeCamera | None = None) -> LoopStep:
        """Correct one frame and re-render R at ``camera``'s size (the segmentation's); with ``labels`` (and
        ``instances``, the arm index per pixel, -1 for none) also score the renders of the logged and the
        corrected kinematics against them, at ``score_camera`` (the labels' camera; default ``camera``)."""
        t = time.perf_counter()
        fixed = self.correct(camera, kinematics, segmentation)
        after = self.renderer.render_frame(camera, fixed, self.instruments)
        step = LoopStep(fixed, after, 1000 * (time.perf_counter() - t))
        if labels is not None:
            cam = score_camera or camera
            scored = after if self.scorer is self.renderer and cam is camera else \
                self.scorer.render_frame(cam, fixed, self.instruments)
            before = self.scorer.render_frame(cam, kinematics, self.instruments)
            step.scores = {"render_tip_iou_before": tip_iou(before.labels, labels),
                           "render_tip_iou_after": tip_iou(scored.labels, labels),
                           "tip_offset_px_before": _median_offset(before, labels, instances),
                           "tip_offset_px_after": _median_offset(scored, labels, instances)}
        self.steps.append(step)
        return step

    def kinematics_rows(self) -> list[KinematicsRow]:
        """The corrected kinematics as kinematics.csv rows."""
        rows = []
        for k in self.corrected:
            rows.append(KinematicsRow(k.timestamp_s, "camera", "endoscope", "camera", k.camera))
            for name, arm in k.arms.items():
                for part, pose in arm.parts.items():
                    rows.append(KinematicsRow(k.timestamp_s, name, arm.instrument_type, part, pose,
                                              arm.jaw if part == "tip" else None))
        return rows

    def write(self, folder: str | Path) -> list[Path]:
        """``corrected_kinematics.csv`` (kinematics.csv's format), ``hand_eye.csv`` and ``hand_eye.png``; each
        file whole or not at all (temporary file + rename)."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        paths = [folder / "corrected_kinematics.csv", folder / "hand_eye.csv", folder / "hand_eye.png"]
        tmp = temporary_name(paths[0])
        try:
            write_kinematics(tmp, self.kinematics_rows())
            os.replace(tmp, paths[0])
        finally:
            tmp.unlink(missing_ok=True)
        with atomic_open(paths[1], "w", newline="") as fh:
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(["timestamp_s", "rx_rad", "ry_rad", "rz_rad", "tx_m", "ty_m", "tz_m", "frame_rx_rad",
                        "frame_ry_rad", "frame_rz_rad", "frame_tx_m", "frame_ty_m", "frame_tz_m"])
            for h in self.history:
                w.writerow([repr(h["timestamp_s"]), *(f"{v:.6g}" for v in h["hand_eye"] + h["frame_camera"])])
        write_bytes_atomic(paths[2], hand_eye_figure(self.history))
        return paths


def hand_eye_figure(history: list[dict]) -> bytes:
    """PNG bytes: the filtered hand-eye estimate (lines) and the per-frame fits (dots), rotation and translation."""
    from matplotlib.figure import Figure  # matplotlib only when a figure is drawn

    t = np.array([h["timestamp_s"] for h in history])
    he = np.array([h["hand_eye"] for h in history]).reshape(-1, 6)
    fr = np.array([h["frame_camera"] for h in history]).reshape(-1, 6)
    fig = Figure(figsize=(9, 4.5))
    for k, (sl, unit, scale, title) in enumerate([(slice(0, 3), "degrees", np.rad2deg(1.0), "rotation"),
                                                  (slice(3, 6), "mm", 1000.0, "translation")]):
        ax = fig.add_subplot(1, 2, k + 1)
        for j, c in zip(range(sl.start, sl.stop), ("tab:red", "tab:green", "tab:blue")):
            ax.plot(t, fr[:, j] * scale, ".", color=c, alpha=0.35, ms=3)
            ax.plot(t, he[:, j] * scale, "-", color=c, label="xyz"[j - sl.start])
        ax.set(xlabel="time (s)", ylabel=unit, title=f"hand-eye correction: {title}")
        ax.legend(fontsize=8)
    fig.suptitle("filtered estimate (lines) and per-frame fits (dots), camera frame", fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return buf.getvalue()
