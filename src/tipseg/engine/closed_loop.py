"""The closed loop (docs/correction.md): network -> kinematics correction -> re-render -> network again.

``correct_procedure`` takes the network's predictions of one procedure (label-size part maps, in frame
order), corrects each frame's kinematics with a :class:`tipseg.correction.StreamCorrector` (warm starts, a
filtered hand-eye), and re-renders R from the corrected kinematics. ``CorrectedRenders`` then stands in
for the render cache in a second pass of the network. The per-frame rendered tip IoU and tip offset
against the labels, before and after, are what the correction is judged by.
"""

from __future__ import annotations

import io
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tipseg.atomic import (
    atomic_open,
    temporary_name,
    write_bytes_atomic,
    write_json_atomic,
    write_text_atomic,
)
from tipseg.config import CorrectionConfig, RenderConfig


@dataclass
class CorrectedRenders:
    """The corrected R of each frame, read like a render cache (``labels(procedure, index)``)."""

    base: object  #: the RenderCache of the logged kinematics (frames not corrected fall back to it)
    renders: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)

    @property
    def tolerance_s(self) -> float:
        return self.base.tolerance_s

    def labels(self, procedure: str, index: int) -> np.ndarray:
        r = self.renders.get((procedure, index))
        return r if r is not None else self.base.labels(procedure, index)


@dataclass
class CorrectionRun:
    renders: CorrectedRenders
    rows: list[dict]  #: per frame: rendered tip IoU and median tip offset before / after, latency
    history: list[dict]  #: the stream corrector's hand-eye estimate per frame
    kinematics: list  #: corrected KinematicsRow objects (kinematics.csv format)
    seconds: float


def correct_procedure(dataset, procedure: str, predictions: dict[int, np.ndarray], base_renders, render: RenderConfig,
                      config: CorrectionConfig | None = None, progress: bool | None = None) -> CorrectionRun:
    """Correct every predicted frame of ``procedure`` (in timestamp order) and re-render it."""
    from tipseg.correction import StreamCorrector, tip_iou, tip_offsets
    from tipseg.instruments import load_instrument
    from tipseg.progress import track
    from tipseg.render import KinematicsRenderer

    proc = dataset.procedures[procedure]
    cam = proc.camera_left
    instruments = {t: load_instrument(s, dataset.root) for t, s in dataset.instruments.items()}
    corrector = StreamCorrector(instruments, config)
    renderer = KinematicsRenderer(render)
    out = CorrectedRenders(base_renders)
    rows, kin_rows = [], []
    order = sorted(predictions, key=lambda i: proc.frames[i].timestamp_s)
    t_all = time.perf_counter()
    for i in track(order, f"correcting {procedure}", enabled=progress):
        frame = proc.load_frame(i, base_renders.tolerance_s, load_right=False, load_labels=True)
        t = time.perf_counter()
        res = corrector.correct(cam, frame.kinematics, predictions[i])
        fixed = res.correction.apply(frame.kinematics)
        after = renderer.render_frame(cam, fixed, instruments)
        latency = time.perf_counter() - t
        out.renders[(procedure, i)] = after.labels
        row = {"frame_id": proc.record(i).frame_id, "correction_ms": round(1000 * latency, 2)}
        if frame.labels is not None:
            before = renderer.render_frame(cam, frame.kinematics, instruments)
            ob = tip_offsets(before.labels, before.arm_ids, frame.labels, frame.instances)
            oa = tip_offsets(after.labels, after.arm_ids, frame.labels, frame.instances)
            row |= {"render_tip_iou_before": round(tip_iou(before.labels, frame.labels), 5),
                    "render_tip_iou_after": round(tip_iou(after.labels, frame.labels), 5),
                    "tip_offset_px_before": round(float(np.median(list(ob.values()))), 3) if ob else "",
                    "tip_offset_px_after": round(float(np.median(list(oa.values()))), 3) if oa else ""}
        rows.append(row)
        kin_rows.append(fixed)
    return CorrectionRun(out, rows, corrector.history, kinematics_rows(kin_rows), time.perf_counter() - t_all)


def kinematics_rows(frames: list) -> list:
    """kinematics.csv rows (:class:`tipseg.data.kinematics.KinematicsRow`) of corrected FrameKinematics."""
    from tipseg.data.kinematics import KinematicsRow

    rows = []
    for k in frames:
        rows.append(KinematicsRow(k.timestamp_s, "camera", "endoscope", "camera", k.camera))
        for name, arm in k.arms.items():
            for part, pose in arm.parts.items():
                rows.append(KinematicsRow(k.timestamp_s, name, arm.instrument_type, part, pose,
                                          arm.jaw if part == "tip" else None))
    return rows


def summarise_correction(run: CorrectionRun) -> dict:
    """Means of the rendered tip IoU, medians of the tip offset, before and after; corrections per second."""
    def col(k):
        return np.array([r[k] for r in run.rows if r.get(k, "") != ""], float)

    out = {"frames": len(run.rows), "corrections_per_s": round(len(run.rows) / max(run.seconds, 1e-9), 2),
           "latency_ms_p50": round(float(np.median(col("correction_ms"))), 2) if run.rows else None}
    for k in ("render_tip_iou_before", "render_tip_iou_after"):
        v = col(k)
        out[k] = round(float(v.mean()), 4) if len(v) else None
    for k in ("tip_offset_px_before", "tip_offset_px_after"):
        v = col(k)
        out[k + "_median"] = round(float(np.median(v)), 2) if len(v) else None
    return out


def write_correction_outputs(folder: Path, run: CorrectionRun) -> list[Path]:
    """``corrected_kinematics.csv`` (kinematics.csv's format), ``hand_eye.csv`` and ``hand_eye.png``."""
    import csv

    from tipseg.data.kinematics import write_kinematics

    folder.mkdir(parents=True, exist_ok=True)
    paths = [folder / "corrected_kinematics.csv", folder / "hand_eye.csv", folder / "hand_eye.png"]
    tmp = temporary_name(paths[0])  # each file whole or not at all: temporary file + rename
    try:
        write_kinematics(tmp, run.kinematics)
        os.replace(tmp, paths[0])
    finally:
        tmp.unlink(missing_ok=True)
    with atomic_open(paths[1], "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["timestamp_s", "rx_rad", "ry_rad", "rz_rad", "tx_m", "ty_m", "tz_m", "frame_rx_rad", "frame_ry_rad",
                    "frame_rz_rad", "frame_tx_m", "frame_ty_m", "frame_tz_m"])
        for h in run.history:
            w.writerow([repr(h["timestamp_s"]), *(f"{v:.6g}" for v in h["hand_eye"] + h["frame_camera"])])
    _plot_hand_eye(run.history, paths[2])
    return paths


def _plot_hand_eye(history: list[dict], path: Path) -> None:
    from matplotlib.figure import Figure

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
    write_bytes_atomic(path, buf.getvalue())


def cv_closed_loop(out: Path, ds, runs: list, folds, correction: CorrectionConfig, made_by: str, cache_dir=None,
                   log=print) -> list[Path]:
    """``tipseg cv --correct-kinematics``: score each kinematics method's fold models again with the loop
    closed, and pair every image with its open-loop score from the same checkpoint.

    Per fold the per-image rows and the correction's figures go to ``runs/<run>/<fold>/closed-loop-<hash>/``
    (``hash``: of the CorrectionConfig, so configs never mix; small, committed, never recomputed; a fold
    whose checkpoint is not on disk is skipped). ``closed_loop.md`` / ``.json``: per fold and pooled, the
    open- and closed-loop tip Dice, their paired bootstrap difference, and the rendered tip IoU and tip
    offset before and after.
    """
    import hashlib
    import json

    from tipseg.data.render_cache import RenderCache
    from tipseg.engine.checkpoint import build_from_checkpoint, load_checkpoint
    from tipseg.engine.evaluate import evaluate_network, read_rows, write_rows
    from tipseg.engine.statistics import paired_bootstrap
    from tipseg.models import uses_kinematics

    key = hashlib.sha256(json.dumps(correction.model_dump(mode="json"), sort_keys=True).encode()).hexdigest()[:8]
    table, pooled = [], {}
    for run in runs:
        if not uses_kinematics(run.cfg.method, run.cfg.model):
            continue
        mode = run.cfg.test_time
        for fold in folds:
            fdir = out / "runs" / run.run_id / fold.test
            cdir = fdir / f"closed-loop-{key}"
            rows_path, summary_path = cdir / f"per_image_tt-{mode}.csv", cdir / "summary.json"
            if not summary_path.is_file():
                best = fdir / "checkpoints" / "best.ckpt"
                if not (fdir / "metrics.json").is_file() or not best.is_file():
                    log(f"[closed loop] {run.run_id}/{fold.test}: no finished checkpoint here, skipped")
                    continue
                ckpt = load_checkpoint(best)
                log(f"[closed loop] {run.cfg.label} seed {run.cfg.seed} {fold.test}")
                rows, summary = evaluate_network(build_from_checkpoint(ckpt), ckpt.config, ds, fold.test,
                                                 RenderCache(ds, run.cfg.render, cache_dir), mode,
                                                 correction=correction, correction_out=cdir)
                write_rows(rows_path, rows)
                write_json_atomic(summary_path, summary | {"made_by": made_by})  # the fold's "done" marker: last
            closed = {r["frame_id"]: float(r["tip_dice"]) for r in read_rows(rows_path)}
            opened = {r["frame_id"]: float(r["tip_dice"]) for r in read_rows(fdir / f"per_image_tt-{mode}.csv")}
            ids = sorted(set(closed) & set(opened))
            a, b = [closed[i] for i in ids], [opened[i] for i in ids]
            c = json.loads(summary_path.read_text())["correction"]
            table.append({"label": run.cfg.label, "seed": run.cfg.seed, "fold": fold.test, "images": len(ids),
                          "open": sum(b) / len(b), "closed": sum(a) / len(a), "diff": paired_bootstrap(a, b),
                          "correction": {k: v for k, v in c.items() if k != "config"}})
            pooled.setdefault(run.cfg.label, ([], []))
            pooled[run.cfg.label][0].extend(a)
            pooled[run.cfg.label][1].extend(b)
    if not table:
        return []
    pooled_stats = {lab: paired_bootstrap(a, b) for lab, (a, b) in pooled.items()}
    payload = {"made_by": made_by, "correction_config": correction.model_dump(mode="json"), "config_hash": key,
               "folds": table, "pooled": pooled_stats}
    write_json_atomic(out / "closed_loop.json", payload)
    head = (f"# Closed loop (--correct-kinematics) against open loop, tip Dice x100\n\nMade by `{made_by}`; "
            f"correction config `{key}` (closed_loop.json). Each image is paired with its open-loop score from the "
            "same checkpoint; 95 % bootstrap CI over images.\n")
    columns = ("| method | held-out procedure | images | open loop | closed loop | closed - open | rendered tip IoU | "
               "median tip offset (px) |")
    lines = [head, columns, "|---|---|---|---|---|---|---|---|"]
    for t in table:
        d, c = t["diff"], t["correction"]
        lines.append(f"| {t['label']} (seed {t['seed']}) | {t['fold']} | {t['images']} | {100 * t['open']:.1f} | "
                     f"{100 * t['closed']:.1f} | {100 * d['mean_diff']:+.1f} [{100 * d['ci_low']:+.1f}, "
                     f"{100 * d['ci_high']:+.1f}] | {c['render_tip_iou_before']} -> {c['render_tip_iou_after']} | "
                     f"{c['tip_offset_px_before_median']} -> {c['tip_offset_px_after_median']} |")
    for lab, d in pooled_stats.items():
        lines.append(f"| {lab} | **pooled** | {d['n']} | {100 * d['mean_theirs']:.1f} | {100 * d['mean_ours']:.1f} | "
                     f"**{100 * d['mean_diff']:+.1f} [{100 * d['ci_low']:+.1f}, {100 * d['ci_high']:+.1f}]** | | |")
    write_text_atomic(out / "closed_loop.md", "\n".join(lines) + "\n")
    return [out / "closed_loop.json", out / "closed_loop.md"]
