"""How well a render matches the labels: tip IoU and the per-arm tip offset (centroid distance, pixels)."""

from __future__ import annotations

import numpy as np

from tipseg.overlap import iou
from tipseg.parts import TIP_ID


def tip_iou(render_labels: np.ndarray, labels: np.ndarray) -> float:
    """IoU of the tip between a render and a label map of the same size (1 when both are empty)."""
    return iou(render_labels == TIP_ID, labels == TIP_ID)


def tip_offsets(render_labels: np.ndarray, render_arms: np.ndarray, labels: np.ndarray, instances: np.ndarray
                ) -> dict[int, float]:
    """Per arm index seen in both: distance (pixels) between the centroids of its rendered and labelled tip."""
    out = {}
    for arm in np.unique(instances[labels == TIP_ID]):
        if arm < 0:
            continue
        lab = np.argwhere((labels == TIP_ID) & (instances == arm))
        ren = np.argwhere((render_labels == TIP_ID) & (render_arms == arm))
        if len(lab) and len(ren):
            out[int(arm)] = float(np.linalg.norm(lab.mean(axis=0) - ren.mean(axis=0)))
    return out
