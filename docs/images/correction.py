"""Before/after pictures of the kinematics correction (docs/correction.md).

    .venv/bin/python docs/images/correction.py [--dataset data/small] [--out docs/images/correction.png]

Three frames of the ``small`` synthetic data (one per procedure). Columns: the frame with its label's tip
outline (white); the part mask R rendered from the logged kinematics; R after the correction fitted to a
degraded copy of the label (eroded or dilated, 20 % of the tip removed: tipseg.bench.degrade_segmentation),
each with the label's tip outline, and the rendered tip IoU.
"""

import argparse
from pathlib import Path

import cv2
import numpy as np
from matplotlib.figure import Figure

from tipseg.bench import degrade_segmentation
from tipseg.config import CorrectionConfig, RenderConfig
from tipseg.correction import CorrectionFitter, tip_iou
from tipseg.data import read_dataset
from tipseg.instruments import load_instrument
from tipseg.render import KinematicsRenderer, colour_labels

p = argparse.ArgumentParser()
p.add_argument("--dataset", default="data/small")
p.add_argument("--out", default="docs/images/correction.png")
args = p.parse_args()
ds = read_dataset(args.dataset)
inst = {t: load_instrument(s, ds.root) for t, s in ds.instruments.items()}
render = KinematicsRenderer(RenderConfig(decimation=10, scale=1))
fitter = CorrectionFitter(CorrectionConfig())
rng = np.random.default_rng(0)
picks = [("porcine_distal_gastrectomy", 16), ("cadaver_tme", 8), ("cadaver_prostatectomy", 24)]
fig = Figure(figsize=(12, 3.2 * len(picks)))
for row, (name, i) in enumerate(picks):
    proc = ds.procedures[name]
    fr = proc.load_frame(i, load_right=False)
    cam = proc.camera_left
    fixed = fitter.fit(cam, fr.kinematics, inst, degrade_segmentation(fr.labels, rng)).correction.apply(fr.kinematics)
    outline = cv2.dilate((fr.labels == 3).astype(np.uint8), np.ones((3, 3), np.uint8)) - (fr.labels == 3)
    panels = [(fr.left, f"{name}, frame {i}: label's tip outlined")]
    for kin, what in ((fr.kinematics, "logged kinematics"), (fixed, "corrected")):
        r = render.render_frame(cam, kin, inst).labels
        panels.append((colour_labels(r, fr.left, 0.6), f"R from {what}: tip IoU {tip_iou(r, fr.labels):.2f}"))
    for col, (img, title) in enumerate(panels):
        img = img.copy()
        img[outline > 0] = 255
        ax = fig.add_subplot(len(picks), 3, 3 * row + col + 1)
        ax.imshow(img)
        ax.set_title(title, fontsize=9)
        ax.axis("off")
fig.tight_layout()
fig.savefig(args.out, dpi=90)
print(f"wrote {args.out}")
