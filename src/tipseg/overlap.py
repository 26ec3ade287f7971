"""Overlap of two masks: Dice and IoU, with one convention for empty masks.

For masks A and B::

    Dice = 2 |A n B| / (|A| + |B|)        IoU = |A n B| / |A u B| = |A n B| / (|A| + |B| - |A n B|)

When both masks are empty the overlap is 1 (EndoVis 2017 practice: a correct "no tip"); when only one
is empty it is 0. Every score in tipseg (per-image metrics, the validation tip Dice, the closed loop's
rendered tip IoU, the synthetic data's agreement figures) is computed here.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def overlap_of_counts(inter: Any, size_a: Any, size_b: Any) -> tuple[Any, Any]:
    """(Dice, IoU) from the pixel counts ``|A n B|``, ``|A|`` and ``|B|``.

    Elementwise on Python numbers, NumPy arrays and torch tensors alike (a batch of counts gives a batch
    of scores, in the counts' floating type): a pair with ``|A| + |B| = 0`` scores 1 without a division
    by zero (the ``empty`` term is 0 everywhere else, so those scores are exactly the formulas above).
    """
    total = size_a + size_b
    empty = total == 0
    return (2 * inter + empty) / (total + empty), (inter + empty) / (total - inter + empty)


def dice_iou(a: np.ndarray, b: np.ndarray) -> tuple[float, float, bool]:
    """(Dice, IoU, both empty) of two boolean masks of the same shape."""
    inter = int(np.count_nonzero(a & b))
    size_a, size_b = int(np.count_nonzero(a)), int(np.count_nonzero(b))
    dice, iou_ = overlap_of_counts(inter, size_a, size_b)
    return dice, iou_, size_a + size_b == 0


def iou(a: Any, b: Any) -> float:
    """IoU of two masks (anything NumPy reads as booleans, same shape); 1.0 when both are empty."""
    return dice_iou(np.asarray(a, bool), np.asarray(b, bool))[1]


__all__ = ["dice_iou", "iou", "overlap_of_counts"]
