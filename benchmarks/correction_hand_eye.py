"""The hand-eye estimate of the closed loop against the generator's true camera error (issue 10).

    .venv/bin/python benchmarks/correction_hand_eye.py [--out docs/results/correction-lopo]

For every fold in correction-lopo, ``<fold>/correction-bn/hand_eye.csv`` holds the filtered hand-eye
estimate ``E`` per frame (and the frame's own camera fit). The correction that would make the logged camera
the true one is ``E* = C_logged^-1 C_true`` (the true pose replayed from dataset.yaml,
tipseg.synth.scenarios). Per frame: the rotation angle and translation of ``E*`` (what there is to
correct), and of ``E^-1 E*`` (what the estimate leaves), for the filtered estimate and the per-frame fit.
Writes hand_eye_vs_truth.json and .md. The camera and the arm terms trade off on one frame (the fit sees
only where the instruments are, relative to the camera), so the camera term is pinned by the priors and by
many frames: this says how much of the true hand-eye error ends up in ``E``.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

from tipseg.correction import Correction
from tipseg.data import read_dataset
from tipseg.synth.scenarios import replay

p = argparse.ArgumentParser()
p.add_argument("--out", default="docs/results/correction-lopo")
p.add_argument("--dataset", default="data/small")
args = p.parse_args()
out = Path(args.out)
ds = read_dataset(args.dataset)


CAMERA_COLUMNS = ("rx_rad", "ry_rad", "rz_rad", "tx_m", "ty_m", "tz_m")  # hand_eye.csv; frame_<column>: the frame's own fit


def size(pose) -> tuple[float, float]:
    """(rotation angle in degrees, translation in mm)."""
    return float(np.degrees(np.linalg.norm(pose.rotation.as_rotvec()))), float(1000 * np.linalg.norm(pose.position))


result, lines = {}, []
for path in sorted(out.glob("*/correction-bn/hand_eye.csv")):
    fold = path.parent.parent.name
    proc, rp = ds.procedures[fold], replay(ds, fold)
    rows = []
    with open(path) as fh:
        for r in csv.DictReader(fh):
            t = float(r["timestamp_s"])
            cam_log = proc.frame_kinematics(t).camera  # the kinematics matched to the frame, no image read
            target = cam_log.inverse() @ rp.truth(t).camera
            est, own = (Correction.camera_from_vector([float(r[prefix + k]) for k in CAMERA_COLUMNS]) for prefix in ("", "frame_"))
            rows.append((*size(target), *size(est.inverse() @ target), *size(own.inverse() @ target)))
    v = np.array(rows)
    last = v[len(v) // 2:]  # the second half of the stream, once the filter has settled
    result[fold] = {"frames": len(v),
                    "true_error_deg_mm": [round(float(np.median(v[:, 0])), 3), round(float(np.median(v[:, 1])), 2)],
                    "left_by_filtered_estimate_deg_mm": [round(float(np.median(v[:, 2])), 3), round(float(np.median(v[:, 3])), 2)],
                    "left_by_filtered_estimate_second_half_deg_mm": [round(float(np.median(last[:, 2])), 3),
                                                                     round(float(np.median(last[:, 3])), 2)],
                    "left_by_frame_fit_deg_mm": [round(float(np.median(v[:, 4])), 3), round(float(np.median(v[:, 5])), 2)]}
    r = result[fold]
    lines.append(f"| {fold} | {r['frames']} | {r['true_error_deg_mm'][0]:.2f} / {r['true_error_deg_mm'][1]:.1f} | "
                 f"{r['left_by_filtered_estimate_deg_mm'][0]:.2f} / {r['left_by_filtered_estimate_deg_mm'][1]:.1f} | "
                 f"{r['left_by_filtered_estimate_second_half_deg_mm'][0]:.2f} / "
                 f"{r['left_by_filtered_estimate_second_half_deg_mm'][1]:.1f} | "
                 f"{r['left_by_frame_fit_deg_mm'][0]:.2f} / {r['left_by_frame_fit_deg_mm'][1]:.1f} |")
md = [("Medians over each fold's frames, rotation (degrees) / translation (mm) of the camera correction still "
      "needed: E* = C_logged^-1 C_true before any correction, and E^-1 E* after the estimate E."), "",
      ("| held-out procedure | frames | to correct | left by the filtered hand-eye | the same, second half of "
      "the stream | left by each frame's own camera fit |"), "|---|---|---|---|---|---|", *lines]
(out / "hand_eye_vs_truth.md").write_text("\n".join(md) + "\n")
(out / "hand_eye_vs_truth.json").write_text(json.dumps({"folds": result, "made_by": "benchmarks/correction_hand_eye.py"},
                                                      indent=2) + "\n")
print("\n".join(md))
