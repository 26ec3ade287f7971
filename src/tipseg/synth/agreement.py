"""How far the kinematics-rendered masks land from the labels (the deviation model's visible effect).

For each frame the logged kinematics are rendered with the project's renderer
(:class:`tipseg.render.KinematicsRenderer`, the paper's settings) and compared with the labelled
visible parts: tip IoU (rendered tip vs labelled tip, all arms) and, per arm whose tip is both
labelled and rendered, the distance between the two tips' centroids in pixels.
"""

from __future__ import annotations

import numpy as np

from tipseg.overlap import iou
from tipseg.parts import TIP_ID

#: The paper's image size; figures of smaller datasets are also given scaled to it.
REF_SIZE = (1280, 960)


def _centroid(mask: np.ndarray):
    ys, xs = np.nonzero(mask)
    return (float(xs.mean()), float(ys.mean())) if len(xs) else None


def frame_agreement(labels: np.ndarray, arms: np.ndarray | None, rendered_labels: np.ndarray,
                    rendered_arms: np.ndarray) -> dict:
    """Tip IoU, per-arm tip centroid offsets (px) and labelled tip areas of one frame."""
    tip_l, tip_r = labels == TIP_ID, rendered_labels == TIP_ID
    out = {"tip_iou": float(iou(tip_l, tip_r)) if (tip_l.any() or tip_r.any()) else None,
           "tip_offset_px": [], "tip_area_px": []}
    if arms is not None:
        for a in np.unique(arms[tip_l]):
            mine = tip_l & (arms == a)
            out["tip_area_px"].append(int(mine.sum()))
            c_l, c_r = _centroid(mine), _centroid(tip_r & (rendered_arms == a))
            if c_l and c_r:
                out["tip_offset_px"].append(float(np.hypot(c_l[0] - c_r[0], c_l[1] - c_r[1])))
    return out


def dataset_agreement(dataset, frames_per_procedure: int | None = None, render_config=None) -> dict:
    """Per procedure: mean tip IoU, median / mean tip offset (px), mean visible tip area (px), frames used."""
    from tipseg.data import read_dataset
    from tipseg.instruments import load_instrument
    from tipseg.render import KinematicsRenderer

    ds = read_dataset(dataset) if not hasattr(dataset, "procedures") else dataset
    instruments = {t: load_instrument(spec, ds.root) for t, spec in ds.instruments.items()}
    renderer = KinematicsRenderer(render_config)
    out = {}
    for name, proc in ds.procedures.items():
        n = len(proc.frames)
        idx = range(n) if not frames_per_procedure else np.linspace(0, n - 1, min(n, frames_per_procedure)).round().astype(int)
        ious, offsets, areas = [], [], []
        for i in sorted({int(k) for k in idx}):
            fr = proc.load_frame(i, load_right=False)
            res = renderer.render_frame(proc.camera_left, fr.kinematics, instruments)
            a = frame_agreement(fr.labels, fr.instances, res.labels, res.arm_ids)
            if a["tip_iou"] is not None:
                ious.append(a["tip_iou"])
            offsets += a["tip_offset_px"]
            areas += a["tip_area_px"]
        cam = proc.camera_left
        area_to_ref, px_to_ref = (REF_SIZE[0] * REF_SIZE[1]) / (cam.width * cam.height), REF_SIZE[0] / cam.width
        out[name] = {
            "frames": len({int(k) for k in idx}),
            "image_size": [cam.width, cam.height],
            "tip_iou_mean": round(float(np.mean(ious)), 4) if ious else None,
            "tip_offset_px_median": round(float(np.median(offsets)), 1) if offsets else None,
            "tip_offset_px_mean": round(float(np.mean(offsets)), 1) if offsets else None,
            "visible_tip_area_px_mean": round(float(np.mean(areas)), 1) if areas else None,
            # the same figures scaled to a 1280x960 image (the paper's size), for datasets made smaller
            "tip_offset_px_median_at_1280x960": round(float(np.median(offsets)) * px_to_ref, 1) if offsets else None,
            "visible_tip_area_px_mean_at_1280x960": round(float(np.mean(areas)) * area_to_ref, 1) if areas else None,
        }
    return out
