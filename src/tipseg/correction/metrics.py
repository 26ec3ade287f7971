"""How well a render matches the labels: tip IoU and the per-arm tip offset (centroid distance, pixels)."""

from __future__ import annotations

import numpy as np


def tip_iou(render_labels: np.ndarray, labels: np.ndarray) -> float:
    """IoU of the tip (label 3) between a render and a label map of the same size (1 when both are empty)."""
    a, b = render_labels == 3, labels == 3
    union = (a | b).sum()
    return 1.0 if union == 0 else float((a & b).sum() / union)


def tip_offsets(render_labels: np.ndarray, render_arms: np.ndarray, labels: np.ndarray, instances: np.ndarray
                ) -> dict[int, float]:
    """Per arm index seen in both: distance (pixels) between the centroids of its rendered and labelled tip."""
    out = {}
    for arm in np.unique(instances[labels == 3]):
        if arm < 0:
            continue
        lab = np.argwhere((labels == 3) & (instances == arm))
        ren = np.argwhere((render_labels == 3) & (render_arms == arm))
        if len(lab) and len(ren):
            out[int(arm)] = float(np.linalg.norm(lab.mean(axis=0) - ren.mean(axis=0)))
    return out
