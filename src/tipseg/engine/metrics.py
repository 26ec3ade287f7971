"""Per-image Dice and IoU of each part and of the whole instrument.

For a part c the masks are A = {pred == c} (predicted) and B = {label == c} (labelled); for the whole
instrument A = {pred > 0}, B = {label > 0}. Dice, IoU and the empty-mask convention are
:mod:`tipseg.overlap`'s: when both A and B are empty the image scores 1 for that part (a correct "no
tip"); when only one is empty it scores 0. ``tip_empty`` flags the images scored 1 that way, so the
share of such images is reported next to every mean (docs/training.md).
"""

from __future__ import annotations

import numpy as np

from tipseg.overlap import dice_iou
from tipseg.parts import PART_IDS

SCORE_KEYS = tuple(f"{p}_{m}" for p in ("tip", "wrist", "base", "instrument") for m in ("dice", "iou"))


def image_scores(pred: np.ndarray, label: np.ndarray) -> dict:
    """Scores of one image: ``tip_dice``, ``tip_iou``, ... ``instrument_iou`` and ``tip_empty``."""
    if pred.shape != label.shape:
        raise ValueError(f"prediction {pred.shape} and label {label.shape} differ in size")
    out: dict = {}
    for part, c in PART_IDS.items():
        d, i, empty = dice_iou(pred == c, label == c)
        out[f"{part}_dice"], out[f"{part}_iou"] = d, i
        if part == "tip":
            out["tip_empty"] = empty
    out["instrument_dice"], out["instrument_iou"], _ = dice_iou(pred > 0, label > 0)
    return out


def summarise(rows: list[dict]) -> dict:
    """Means of every score over the images, the image count and the share of empty-tip images."""
    if not rows:
        return {"images": 0}
    out = {k: round(float(np.mean([r[k] for r in rows])), 4) for k in SCORE_KEYS}
    out["images"] = len(rows)
    out["tip_empty_share"] = round(float(np.mean([bool(r["tip_empty"]) for r in rows])), 4)
    return out
