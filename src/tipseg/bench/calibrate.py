"""``tipseg bench calibrate``: the calibration (tipseg.correction.calibration) against the generator's truth.

Per procedure of a dataset written by ``tipseg synth``:

* **hand-eye against the truth**, from the first N frames (``frame_counts``, default 5, 10, 20, 40) with their
  labels (and, with a checkpoint, with the network's segmentation): the estimated correction ``E`` against
  the generator's drawn hand-eye error (``E_true = H^-1``, tipseg.synth.deviation) in mm and degrees,
  against the mean over the same frames of each frame's exact correction ``C_logged^-1 C_true`` (which also
  holds the slow drift and the latency), and against each frame's exact correction at that frame's time
  (``vs_frame_truth_*``: the estimate at the frame's time, with the drift term when it is fitted; median over
  the frames); the estimate's own standard deviations beside them;
* **per-arm terms against the truth**: the roll, insertion, wrist and jaw offsets and the wrist gain against
  the drawn joint offsets and cable stretch (the outer yaw / pitch offsets are a rotation about the pivot and
  are judged through the tip error), and the tip position error (mm, camera frame) of every frame;
* **held out**: calibrated on the first ``calibrate_on`` frames, applied to the rest: rendered tip IoU and
  median tip offset (px, at the dataset's size) of the logged kinematics, of the calibration alone, of
  today's per-frame correction (:class:`tipseg.correction.ClosedLoop` fitted to each held-out frame's
  labels, as ``tipseg bench correction --segmentation labels``) and of the calibration followed by it; the
  hand-eye against each held-out frame's exact correction, with the drift held at the window's end (the
  default), extrapolated, or the window's mid value;
* **observability**: from one frame and from ``calibrate_on`` frames, the terms the images leave to the
  prior and the strongest correlations between camera and arm terms;
* the wall time of each calibration (fit only, and with the frames' reading).
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from tipseg.config import CalibrationConfig, RenderConfig
from tipseg.correction.calibration import (
    DriftPrior,
    calibrate_with_latency,
    camera_error,
    score_frames,
    select_frames,
    shifted_kinematics,
    summarise_scores,
)
from tipseg.correction.closed_loop import ClosedLoop, summarise_steps
from tipseg.correction.parameters import Correction
from tipseg.data.fingerprint import dataset_identity
from tipseg.data.format import read_dataset
from tipseg.data.splits import check_procedures
from tipseg.errors import TipsegError
from tipseg.parts import TIP_ID
from tipseg.progress import track
from tipseg.provenance import provenance
from tipseg.render import KinematicsRenderer
from tipseg.synth.scenarios import replay

TARGETS = {"hand_eye_mm_20_labels": 1.0, "hand_eye_deg_20_labels": 0.3, "hand_eye_mm_20_network": 2.0,
           "hand_eye_deg_20_network": 0.5, "held_out_tip_iou": 0.6, "held_out_tip_offset_px": 6.0,
           "seconds_per_20_frames": 60.0}


def _r(x, d=3):
    return None if x is None else round(float(x), d)


def _tip_errors_mm(kins, truths, cal=None) -> np.ndarray:
    out = []
    for k, t in zip(kins, truths, strict=True):
        kk = cal.apply(k) if cal is not None else k
        out += [1000 * np.linalg.norm(kk.in_camera(n, "tip").position - t.in_camera(n, "tip").position)
                for n in t.arms if n in kk.arms]
    return np.array(out)


def _arm_truth(dev, arm_index: int) -> dict:
    """The drawn errors of one arm in the calibration's terms (the correction that undoes them)."""
    o = dev.joint_offsets[arm_index]
    keep = 1.0 - dev.cable_stretch
    return {"insertion": -o[2], "roll": -o[3], "wrist_pitch": -o[4] / keep, "wrist_yaw": -o[5] / keep,
            "wrist_gain": 1.0 / keep - 1.0, "jaw": -o[6]}


def _arm_errors(cal, dev, arm_names: list[str]) -> dict:
    out = {}
    for i, n in enumerate(arm_names):
        if n not in cal.arms:
            continue
        t, a = _arm_truth(dev, i), cal.arms[n]
        out[n] = {"insertion_mm": _r(1000 * (a.insertion - t["insertion"])),
                  **{f"{k}_deg": _r(np.rad2deg(getattr(a, k) - t[k])) for k in ("roll", "wrist_pitch", "wrist_yaw", "jaw")},
                  "wrist_gain": _r(a.wrist_gain - t["wrist_gain"], 4)}
    return out


def _vs_frames(cal, times, exact_vectors) -> tuple[float, float]:
    """The median over frames of the hand-eye at each frame's time against its exact correction (mm, degrees)."""
    errs = np.array([camera_error(cal.camera_at(t), Correction.camera_from_vector(e))
                     for t, e in zip(times, exact_vectors, strict=True)])
    return float(np.median(errs[:, 0])), float(np.median(errs[:, 1]))


def _truth_floor(times, exact_vectors) -> dict:
    """What a constant and a linear-in-time hand-eye could reach at best on these frames: the median over them
    (mm, degrees) of each frame's exact correction against the frames' mean and against their least-squares
    line in time (vectors: rotation vector, translation)."""
    t, X = np.asarray(times, dtype=np.float64), np.asarray(exact_vectors, dtype=np.float64)
    A = np.stack([np.ones(len(t)), t - t.mean()], axis=1)
    line = A @ np.linalg.lstsq(A, X, rcond=None)[0]
    out = {}
    for k, pred in (("constant", np.tile(X.mean(0), (len(X), 1))), ("linear", line)):
        e = np.array([camera_error(Correction.camera_from_vector(p), Correction.camera_from_vector(x))
                      for p, x in zip(pred, X, strict=True)])
        out[k] = {"mm": _r(np.median(e[:, 0])), "deg": _r(np.median(e[:, 1]), 4)}
    return out


def _fit_row(fit, H, window_truth, kins, truths, dev, arm_names, read_s: float, used: int, frame_truth) -> dict:
    """One calibration against the truth: ``used`` frames calibrated from; the tip error over every frame;
    ``frame_truth``: ``(timestamps, exact correction vectors)`` of the frames used."""
    E = fit.calibration.camera
    mm, deg = camera_error(E, H.inverse())
    wmm, wdeg = camera_error(E, window_truth)
    fmm, fdeg = _vs_frames(fit.calibration, *frame_truth)
    drift = fit.calibration.drift
    sd = np.asarray(fit.calibration.camera_sigma)
    tips = _tip_errors_mm(kins, truths, fit.calibration)
    return {"frames_used": used, "tip_error_frames": len(kins), "hand_eye_mm": _r(mm), "hand_eye_deg": _r(deg, 4),
            "vs_window_truth_mm": _r(wmm), "vs_window_truth_deg": _r(wdeg, 4),
            "vs_frame_truth_mm": _r(fmm), "vs_frame_truth_deg": _r(fdeg, 4),
            "frame_truth_floor": _truth_floor(*frame_truth),
            "drift_over_window": None if drift is None else {
                "mm": _r(1000 * np.linalg.norm(drift.rate[3:]) * (drift.end - drift.start)),
                "deg": _r(np.rad2deg(np.linalg.norm(drift.rate[:3]) * (drift.end - drift.start)), 4)},
            "sigma_mm": _r(1000 * np.linalg.norm(sd[3:]), 4), "sigma_deg": _r(np.rad2deg(np.linalg.norm(sd[:3])), 5),
            "tip_error_mm_median": _r(np.median(tips)), "tip_error_mm_p90": _r(np.percentile(tips, 90)),
            "arm_term_errors": _arm_errors(fit.calibration, dev, arm_names),
            "rcm_flagged": [f["arms"] for f in fit.rcm_check["flagged"]],
            "seconds_fit": _r(fit.seconds, 2), "seconds_with_reading": _r(fit.seconds + read_s, 2),
            "evaluations": fit.evaluations,
            "latency_ms": None if fit.latency is None else fit.latency["estimate_ms"]}


def _mean_correction(vectors) -> object:
    return Correction.camera_from_vector(np.mean(np.asarray(vectors), axis=0))


def _closed_loop(instruments, frames, cfg, fast, exact, calibration=None) -> dict:
    """Today's per-frame correction over held-out frames in time order, from the logged (or calibrated)
    kinematics, fitted to each frame's labels."""
    loop = ClosedLoop(instruments, fast, cfg.correction, score_render=exact)
    rows = []
    for cam, k, lab, inst in frames:
        kk = calibration.apply(k) if calibration is not None else k
        step = loop.step(cam, kk, lab, lab, inst)
        rows.append({"correction_ms": step.latency_ms, **step.scores})
    s = summarise_steps(rows, iou_digits=4)
    return {"tip_iou": s["render_tip_iou_after"], "tip_offset_px_median": s["tip_offset_px_after_median"],
            "start_tip_iou": s["render_tip_iou_before"], "start_tip_offset_px_median": s["tip_offset_px_before_median"]}


def bench_calibrate(dataset: str | Path, procedures: list[str] | tuple[str, ...] | None = None,
                    frame_counts: tuple[int, ...] = (5, 10, 20, 40), calibrate_on: int = 20, checkpoint: str | None = None,
                    config: CalibrationConfig | None = None, progress: bool | None = None,
                    drift: DriftPrior | None = None) -> dict:
    """The benchmark on ``procedures`` of ``dataset`` (default: all); one JSON-ready dict. ``drift``: the
    calibration's hand-eye drift term (None: a constant hand-eye)."""
    cfg = config or CalibrationConfig()
    ds = read_dataset(dataset)
    names = check_procedures(ds, procedures) if procedures else list(ds.procedures)
    instruments = ds.instrument_models()
    fast, exact = KinematicsRenderer(RenderConfig()), KinematicsRenderer(RenderConfig(decimation=10, scale=1))
    segmenter = None
    if checkpoint is not None:
        from tipseg.inference import Segmenter

        segmenter = Segmenter.from_checkpoint(checkpoint, instruments=instruments)
    per = {}
    for name in names:
        rp = replay(ds, name)
        proc = ds.procedures[name]
        cam, dev = proc.camera_left, rp.world.deviation
        H = dev.hand_eye
        t_read = time.perf_counter()
        frames = [proc.load_frame(i, load_left=segmenter is not None, load_right=False)
                  for i in track(range(len(proc.frames)), f"reading {name}", enabled=progress)]
        kins = [proc.frame_kinematics(f.timestamp_s, logged=True) for f in frames]
        read_s = (time.perf_counter() - t_read) / max(len(frames), 1)  # per frame
        truths = [rp.truth(f.timestamp_s) for f in frames]
        exact_E = [Correction.camera_vector(k.camera.inverse() @ t.camera) for k, t in zip(kins, truths, strict=True)]
        times = [k.timestamp_s for k in kins]

        def at(chosen, times=times, table=proc.kinematics):  # the chosen frames' kinematics, clock shifted by dt
            return lambda dt: shifted_kinematics(table, [times[i] for i in chosen], dt)

        def read(fit, kins=kins, times=times, table=proc.kinematics):  # every frame, read at the fit's latency
            lat = fit.calibration.latency_s
            return shifted_kinematics(table, times, lat) if lat else kins
        arm_names = [a.name for a in rp.world.plan.arms]
        # the replay must be the generator that drew these frames: its true kinematics render onto the labels
        truth_iou = np.mean([s["tip_iou_before"] for s in score_frames(
            cam, truths[:5], [f.labels for f in frames[:5]], [f.instances for f in frames[:5]], instruments, None,
            exact)])
        if truth_iou < 0.7:
            raise TipsegError(f"procedure {name}: the replayed true kinematics render the tip at IoU {truth_iou:.2f} "
                              "against the labels: the data were written by other generator code", proc.folder)
        tip_px = [int((f.labels == TIP_ID).sum()) if f.labels is not None else 0 for f in frames]
        row = {"frames": len(frames), "arms": arm_names, "truth_tip_iou": _r(truth_iou),
               "drawn_hand_eye": {"mm": _r(1000 * np.linalg.norm(H.position)),
                                  "deg": _r(np.rad2deg(H.rotation.magnitude()), 4)},
               "drift_over_procedure": {"mm": _r(1000 * np.ptp(np.asarray(exact_E)[:, 3:], axis=0).max()),
                                        "deg": _r(np.rad2deg(np.ptp(np.asarray(exact_E)[:, :3], axis=0).max()), 4)},
               "tip_error_mm_logged_median": _r(np.median(_tip_errors_mm(kins, truths))),
               "latency_true_ms": _r(1000 * dev.latency_s), "jitter_true_ms": _r(1000 * dev.jitter_s),
               "from_labels": {}, "from_network": {}}
        fits = {}
        for n in [c for c in frame_counts if c <= len(frames)] + [1]:
            chosen, _ = select_frames(kins[:n], tip_px[:n], n, cfg.min_tip_px)
            if not chosen:
                continue
            fit = calibrate_with_latency(cam, at(chosen), [frames[i].labels for i in chosen], instruments, cfg,
                                         procedure=name, pivot_kinematics=kins, drift=drift)
            fits[n] = fit
            if n in frame_counts:
                row["from_labels"][str(n)] = _fit_row(fit, H, _mean_correction([exact_E[i] for i in chosen]),
                                                      read(fit), truths, dev, arm_names, read_s * len(chosen),
                                                      len(chosen),
                                                      ([times[i] for i in chosen], [exact_E[i] for i in chosen]))
        if segmenter is not None:
            segs = [segmenter.predict(f.left, k, cam).labels for f, k in zip(frames, kins, strict=True)]
            for n in [c for c in frame_counts if c <= len(frames)]:
                chosen, _ = select_frames(kins[:n], [int((s == TIP_ID).sum()) for s in segs[:n]], n, cfg.min_tip_px)
                if chosen:
                    fit = calibrate_with_latency(cam, at(chosen), [segs[i] for i in chosen], instruments, cfg,
                                                 procedure=name, pivot_kinematics=kins, drift=drift)
                    row["from_network"][str(n)] = _fit_row(fit, H, _mean_correction([exact_E[i] for i in chosen]),
                                                           read(fit), truths, dev, arm_names, read_s * len(chosen),
                                                           len(chosen),
                                                           ([times[i] for i in chosen], [exact_E[i] for i in chosen]))
        # held out: calibrate on the first frames, apply to the rest
        fit = fits.get(calibrate_on)
        held = [i for i in range(calibrate_on, len(frames)) if frames[i].labels is not None]
        if fit is not None and held:
            cal, ck = fit.calibration, read(fit)
            s = summarise_scores(score_frames(cam, [kins[i] for i in held], [frames[i].labels for i in held],
                                              [frames[i].instances for i in held], instruments, cal, exact,
                                              calibrated_from=[ck[i] for i in held]))
            loop_frames = [(cam, kins[i], frames[i].labels, frames[i].instances) for i in held]
            cal_frames = [(cam, ck[i], frames[i].labels, frames[i].instances) for i in held]
            row["held_out"] = {"calibrated_on": calibrate_on, "frames": len(held),
                               "logged": {"tip_iou": s["tip_iou_before"],
                                          "tip_offset_px_median": s["tip_offset_px_before_median"]},
                               "calibration": {"tip_iou": s["tip_iou_after"],
                                               "tip_offset_px_median": s["tip_offset_px_after_median"]},
                               "per_frame_correction": _closed_loop(instruments, loop_frames, cfg, fast, exact),
                               "calibration_then_per_frame": _closed_loop(instruments, cal_frames, cfg, fast, exact,
                                                                          cal),
                               "tip_error_mm_median": {"logged": _r(np.median(_tip_errors_mm(
                                   [kins[i] for i in held], [truths[i] for i in held]))),
                                   "calibration": _r(np.median(_tip_errors_mm(
                                       [ck[i] for i in held], [truths[i] for i in held], cal)))},
                               "hand_eye_vs_frame_truth": _held_out_hand_eye(cal, [times[i] for i in held],
                                                                             [exact_E[i] for i in held])}
            if cal.drift is not None:  # the alternative beyond the window: the line extrapolated
                ext = replace(cal, drift=replace(cal.drift, beyond="extrapolate"))
                s = summarise_scores(score_frames(cam, [kins[i] for i in held], [frames[i].labels for i in held],
                                                  [frames[i].instances for i in held], instruments, ext, exact,
                                                  calibrated_from=[ck[i] for i in held]))
                row["held_out"]["calibration_extrapolated"] = {"tip_iou": s["tip_iou_after"],
                                                               "tip_offset_px_median": s["tip_offset_px_after_median"]}
        row["observability"] = {str(n): fits[n].observability for n in (1, calibrate_on) if n in fits}
        per[name] = row
    return {"benchmark": "calibrate", "dataset": str(ds.root), **dataset_identity(ds), "frame_counts": list(frame_counts),
            "calibrate_on": calibrate_on, "checkpoint": checkpoint,
            "drift": drift.as_dict() if drift is not None else None, "targets": TARGETS,
            "summary": _summary(per, frame_counts, calibrate_on), "per_procedure": per,
            "provenance": provenance(cfg.model_dump(mode="json") | {"drift": drift.as_dict() if drift else None},
                                     cfg.seed)}


def _held_out_hand_eye(cal, times, exact_vectors) -> dict:
    """The hand-eye against each held-out frame's exact correction (median mm, degrees): as applied (the drift
    held at the window's end, or no drift), with the drift extrapolated, and the window's mid value ``E0``."""
    ways = {"as_applied": cal, "mid_window": replace(cal, drift=None)}
    if cal.drift is not None:
        ways["extrapolated"] = replace(cal, drift=replace(cal.drift, beyond="extrapolate"))
    out = {}
    for k, c in ways.items():
        mm, deg = _vs_frames(c, times, exact_vectors)
        out[k] = {"mm": _r(mm), "deg": _r(deg, 4)}
    return out


def _summary(per: dict, frame_counts, calibrate_on: int) -> dict:
    out = {}
    for src in ("from_labels", "from_network"):
        by_n = {}
        for n in frame_counts:
            rows = [p[src][str(n)] for p in per.values() if str(n) in p[src]]
            if rows:
                mm, deg = [r["hand_eye_mm"] for r in rows], [r["hand_eye_deg"] for r in rows]
                fmm, fdeg = [r["vs_frame_truth_mm"] for r in rows], [r["vs_frame_truth_deg"] for r in rows]
                by_n[str(n)] = {"procedures": len(rows), "hand_eye_mm_median": _r(np.median(mm)),
                                "hand_eye_mm_max": _r(max(mm)), "hand_eye_deg_median": _r(np.median(deg), 4),
                                "hand_eye_deg_max": _r(max(deg), 4),
                                "vs_frame_truth_mm_median": _r(np.median(fmm)), "vs_frame_truth_mm_max": _r(max(fmm)),
                                "vs_frame_truth_deg_median": _r(np.median(fdeg), 4),
                                "vs_frame_truth_deg_max": _r(max(fdeg), 4),
                                "seconds_fit_max": _r(max(r["seconds_fit"] for r in rows), 2)}
        if by_n:
            out[src] = by_n
    held = [p["held_out"] for p in per.values() if "held_out" in p]
    if held:
        out["held_out"] = {k: {"tip_iou_mean": _r(np.mean([h[k]["tip_iou"] for h in held]), 4),
                               "tip_iou_min": _r(min(h[k]["tip_iou"] for h in held), 4),
                               "tip_offset_px_median_max": _r(max(h[k]["tip_offset_px_median"] for h in held), 2)}
                           for k in ("logged", "calibration", "per_frame_correction", "calibration_then_per_frame",
                                     "calibration_extrapolated") if all(k in h for h in held)}
    return out
