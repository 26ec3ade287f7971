"""How far the kinematics correction can go, and what holds it back (issue 10, docs/correction.md).

    .venv/bin/python benchmarks/correction_ceiling.py [--dataset data/small] [--out docs/results/correction_ceiling.json]

On the frames of ``tipseg bench correction`` (7 evenly spaced frames of each of the first three
procedures), with the labels as the segmentation (no network error), the rendered tip against the labels:

* ``logged``: the kinematics as logged;
* ``truth_in_model``: the true kinematics (replayed from dataset.yaml, tipseg.synth.scenarios) expressed
  in the correction's own terms (camera, per-arm base rotation and shift, wrist pitch and yaw, jaw). The
  best any fit of this model can do; ``truth_jaw_as_logged`` the same with the logged jaw (what the first
  version of the correction, without a jaw term, could at best reach);
* ``fit``: the fit from the logged kinematics (one frame at a time, no stream);
* ``fit_from_truth``: the same fit started at ``truth_in_model``. If it walks away from the truth, the cost
  function, not the solver, is what limits the fit.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from tipseg.config import CorrectionConfig, RenderConfig
from tipseg.correction import ArmCorrection, Correction, CorrectionFitter, tip_iou, tip_offsets
from tipseg.data import read_dataset
from tipseg.instruments import load_instrument
from tipseg.provenance import provenance
from tipseg.render import KinematicsRenderer
from tipseg.synth.scenarios import replay

p = argparse.ArgumentParser()
p.add_argument("--dataset", default="data/small")
p.add_argument("--out", default="docs/results/correction_ceiling.json")
p.add_argument("--frames", type=int, default=7)
args = p.parse_args()


def as_correction(logged, truth) -> Correction:
    """The correction that turns ``logged`` into ``truth`` (exact for camera, base and wrist angles; the
    relative transforms along the chain differ only by the wrist joints, so the pitch and yaw are read off)."""
    arms = {}
    for n, a in logged.arms.items():
        B, W, T = (a.parts[q].matrix for q in ("base", "wrist", "tip"))
        Bt, Wt, Tt = (truth.arms[n].parts[q].matrix for q in ("base", "wrist", "tip"))
        omega = Rotation.from_matrix(B[:3, :3].T @ Bt[:3, :3]).as_rotvec()
        tau = logged.camera.rotation.inv().apply(Bt[:3, 3] - B[:3, 3])
        Rp = np.linalg.solve(np.linalg.solve(B, W), np.linalg.solve(Bt, Wt))
        Ry = np.linalg.solve(np.linalg.solve(W, T), np.linalg.solve(Wt, Tt))
        jaw = (truth.arms[n].jaw - a.jaw) if a.jaw is not None and truth.arms[n].jaw is not None else 0.0
        arms[n] = ArmCorrection(tuple(omega), tuple(tau), float(np.arctan2(Rp[1, 0], Rp[0, 0])),
                                float(np.arctan2(Ry[2, 1], Ry[1, 1])), float(jaw))
    return Correction(logged.camera.inverse() @ truth.camera, arms)


ds = read_dataset(args.dataset)
instruments = {t: load_instrument(s, ds.root) for t, s in ds.instruments.items()}
exact = KinematicsRenderer(RenderConfig(decimation=10, scale=1))
cfg = CorrectionConfig()
fitter = CorrectionFitter(cfg)
rows = []
for name in list(ds.procedures)[:3]:
    rp, proc = replay(ds, name), ds.procedures[name]
    cam = proc.camera_left
    for i in np.linspace(0, len(proc.frames) - 1, args.frames).round().astype(int):
        fr = proc.load_frame(int(i), load_right=False)
        big = cam.scaled(2.0)
        seg = cv2.resize(fr.labels, (big.width, big.height), interpolation=cv2.INTER_NEAREST)
        best = as_correction(fr.kinematics, rp.truth(fr.timestamp_s))
        variants = {"logged": Correction(), "truth_in_model": best,
                    "truth_jaw_as_logged": Correction(best.camera, {n: replace(c, jaw=0.0) for n, c in best.arms.items()}),
                    "fit": fitter.fit(big, fr.kinematics, instruments, seg).correction,
                    "fit_from_truth": fitter.fit(big, fr.kinematics, instruments, seg, init=best).correction}
        row = {"procedure": name, "frame": int(i)}
        for v, c in variants.items():
            r = exact.render_frame(cam, c.apply(fr.kinematics), instruments)
            off = tip_offsets(r.labels, r.arm_ids, fr.labels, fr.instances)
            row[v] = (tip_iou(r.labels, fr.labels), float(np.median(list(off.values()))) if off else float("nan"))
        rows.append(row)
        print(name, i, {v: (round(row[v][0], 3), round(row[v][1], 1)) for v in variants}, flush=True)

summary = {v: {"tip_iou_mean": round(float(np.mean([r[v][0] for r in rows])), 3),
               "tip_offset_px_median": round(float(np.nanmedian([r[v][1] for r in rows])), 2)}
           for v in ("logged", "truth_in_model", "truth_jaw_as_logged", "fit", "fit_from_truth")}
result = {"benchmark": "correction_ceiling", "dataset": str(ds.root), "segmentation": "labels",
          "frames": len(rows), "evaluated_at": f"{cam.width}x{cam.height}", "summary": summary, "rows": rows,
          "made_by": "benchmarks/correction_ceiling.py", "provenance": provenance(cfg.model_dump(mode="json"), cfg.seed)}
Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
print(json.dumps(summary, indent=1))
