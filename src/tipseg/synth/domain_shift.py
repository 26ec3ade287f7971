"""A cheap check that the procedures differ the way real ones do: an image-only model trained on
four procedures should lose accuracy on the fifth.

The model is deliberately tiny (no training loop): a per-pixel colour classifier, the maximum a
posteriori class of a 32^3-bin RGB histogram per class (instrument vs tissue), estimated on the
first 70 % of the frames of the training procedures. It is scored (instrument IoU) on the last 30 %
of those frames (in-domain) and on the held-out procedure (out-of-domain), leave-one-procedure-out.
A deep network is far stronger, but the direction of the gap is what this checks.
"""

from __future__ import annotations

import numpy as np

from tipseg.overlap import iou

BINS = 32
STRIDE = 3  # every 3rd pixel in each direction (speed)


def _codes(rgb: np.ndarray) -> np.ndarray:
    q = (rgb[::STRIDE, ::STRIDE].astype(np.int32) * BINS) // 256
    return (q[..., 0] * BINS + q[..., 1]) * BINS + q[..., 2]


def _load(proc) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for i in range(len(proc.frames)):
        masks = proc.load_mask(i)
        if masks is None:
            continue
        fr = proc.load_frame(i, load_right=False, load_labels=False)
        out.append((_codes(fr.left).ravel(), (masks[0][::STRIDE, ::STRIDE] > 0).ravel()))
    return out


def _fit(samples) -> np.ndarray:
    counts = np.ones((2, BINS**3))  # Laplace smoothing
    for codes, fg in samples:
        counts[1] += np.bincount(codes[fg], minlength=BINS**3)
        counts[0] += np.bincount(codes[~fg], minlength=BINS**3)
    return counts[1] > counts[0]  # MAP with the empirical prior: counts already include it


def _score(table: np.ndarray, samples) -> float:
    return float(np.mean([iou(table[codes], fg) for codes, fg in samples])) if samples else float("nan")


def leave_one_procedure_out(dataset) -> dict:
    """Per held-out procedure: instrument IoU in-domain vs on the held-out procedure, and the drop."""
    from tipseg.data import read_dataset

    ds = read_dataset(dataset) if not hasattr(dataset, "procedures") else dataset
    data = {name: _load(proc) for name, proc in ds.procedures.items()}
    out = {}
    for held, held_samples in data.items():
        train, test_in = [], []
        for name, samples in data.items():
            if name == held:
                continue
            cut = round(0.7 * len(samples))
            train += samples[:cut]
            test_in += samples[cut:]
        table = _fit(train)
        a, b = _score(table, test_in), _score(table, held_samples)
        out[held] = {"iou_in_domain": round(a, 4), "iou_held_out": round(b, 4), "drop": round(a - b, 4)}
    drops = [v["drop"] for v in out.values()]
    out["mean_drop"] = round(float(np.mean(drops)), 4) if drops else None
    return out
