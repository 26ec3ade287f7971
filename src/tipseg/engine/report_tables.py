"""The numbers of the cross-validation report: per-image result rows in, table rows (dicts) out.

Input rows are those of :mod:`tipseg.engine.statistics` (one per run and test frame, scores in
[0, 1]); ``info`` is ``{label: {"params_m", "fps", "method"}}``. Our method is label ``vkgl``;
baselines are labels of another method, ablations the other labels of method ``vkgl``. Table rows hold
scores x100 (:func:`pct`); the formatting is :mod:`tipseg.engine.report_markdown`'s.

Means (S: the seeds of a label, F: the held-out procedures, I_{s,f}: the test images of seed s in
fold f, x_i: an image's score)::

    pooled (tables 1 and 3)     m = (1/|S|) sum_s  [ sum_f sum_{i in I_{s,f}} x_i / sum_f |I_{s,f}| ]
    per procedure (table 2)     m_f = (1/|S|) sum_s  [ (1/|I_{s,f}|) sum_{i in I_{s,f}} x_i ]
    mean of procedures (table 2 "mean" row, as in the paper)   M = (1/|F|) sum_f m_f
    std over seeds              sample std (ddof = 1) of the per-seed pooled means, when |S| >= 2

The pooled mean weights procedures by their number of test images, the mean of procedures weights
them equally; the two differ when procedures have different sizes (table 2 gives both).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from tipseg.engine.statistics import (
    ABLATION_LADDER,
    Row,
    compare,
    label_method,
    ordered_labels,
    seed_spread,
)

OURS = "vkgl"
_PARTS = ("wrist_dice", "base_dice", "instrument_dice")

Info = Mapping[str, Mapping[str, Any]]


def pct(x: float | None) -> float | None:
    """A score in [0, 1] as percent (None stays None)."""
    return None if x is None else 100.0 * float(x)


def _seed_aggregate(rows: Iterable[Row], metric: str) -> tuple[float | None, float | None, int]:
    """(mean over seeds of the per-seed image means, their sample std or None, number of seeds)."""
    acc: dict[int, list[float]] = defaultdict(list)
    for r in rows:
        acc[int(r["seed"])].append(float(r[metric]))
    if not acc:
        return None, None, 0
    m = np.array([np.mean(v) for v in acc.values()])
    return float(m.mean()), (float(m.std(ddof=1)) if len(m) >= 2 else None), len(m)


def group(rows: Iterable[Row], *keys: str) -> dict[Any, list[Row]]:
    """Rows grouped by the value of one key, or by the tuple of several keys' values."""
    out: dict[Any, list[Row]] = defaultdict(list)
    for r in rows:
        out[r[keys[0]] if len(keys) == 1 else tuple(r[k] for k in keys)].append(r)
    return out


def _methods(rows: Sequence[Row], info: Info | None) -> dict[str, str]:
    return {lab: label_method(rows, lab, info) for lab in ordered_labels(rows, OURS)}


def _info(info: Info | None, label: str, key: str) -> float | None:
    v = (info or {}).get(label, {}).get(key)
    return None if v is None else float(v)


def _images(rows: Iterable[Row]) -> int:
    return len({(r["fold"], r["frame_id"]) for r in rows})


def main_labels(rows: Sequence[Row], info: Info | None = None) -> list[str]:
    """Our full model and the baselines (not the ablations), in display order."""
    return [lab for lab, m in _methods(rows, info).items() if lab == OURS or m != "vkgl"]


def table1(rows: Sequence[Row], info: Info | None = None) -> list[dict[str, Any]]:
    """Main comparison: per label (``vkgl`` and the baselines), pooled means x100 (module docstring).

    Keys: ``label``, ``method``, ``seeds``, ``folds``, ``images`` (distinct test frames), ``tip_dice``,
    ``tip_dice_std`` and ``tip_iou``, ``tip_iou_std`` (std over seeds, None below 2 seeds),
    ``wrist_dice``, ``base_dice``, ``instrument_dice``, ``fps``, ``params_m``. ``vkgl`` first.
    """
    by_label = group(rows, "label")
    methods = _methods(rows, info)
    out = []
    for label in main_labels(rows, info):
        lr = by_label[label]
        dice, dice_std, n_seeds = _seed_aggregate(lr, "tip_dice")
        iou, iou_std, _ = _seed_aggregate(lr, "tip_iou")
        row = {"label": label, "method": methods[label], "seeds": n_seeds,
               "folds": len({r["fold"] for r in lr}), "images": _images(lr),
               "tip_dice": pct(dice), "tip_dice_std": pct(dice_std),
               "tip_iou": pct(iou), "tip_iou_std": pct(iou_std)}
        for part in _PARTS:
            row[part] = pct(_seed_aggregate(lr, part)[0])
        row["fps"] = _info(info, label, "fps")
        row["params_m"] = _info(info, label, "params_m")
        out.append(row)
    return out


def table2(rows: Sequence[Row]) -> list[dict[str, Any]]:
    """Per procedure (held-out fold) x label: tip Dice and IoU x100, plus two summary rows per label.

    Fold rows: ``m_f`` (seed-averaged mean over the fold's images). Summary rows: fold ``"mean"``, the
    mean of the per-procedure means ``M`` (the paper's convention), and fold ``"pooled"``, the mean
    over all images (as in table 1). Keys: ``fold``, ``label``, ``seeds``, ``folds`` (the procedures
    behind the value), ``images``, ``tip_dice``, ``tip_iou``. All labels, in display order.
    """
    by = group(rows, "label", "fold")
    folds = sorted({r["fold"] for r in rows})
    out = []
    for label in ordered_labels(rows, OURS):
        per_fold = []
        for fold in folds:
            fr = by.get((label, fold))
            if not fr:
                continue
            dice, _, n_seeds = _seed_aggregate(fr, "tip_dice")
            iou = _seed_aggregate(fr, "tip_iou")[0]
            per_fold.append({"fold": fold, "label": label, "seeds": n_seeds, "folds": 1,
                             "images": _images(fr), "tip_dice": pct(dice), "tip_iou": pct(iou)})
        out.extend(per_fold)
        lr = [r for r in rows if r["label"] == label]
        seeds = len({r["seed"] for r in lr})
        out.append({"fold": "mean", "label": label, "seeds": seeds, "folds": len(per_fold),
                    "images": _images(lr),
                    "tip_dice": float(np.mean([p["tip_dice"] for p in per_fold])),
                    "tip_iou": float(np.mean([p["tip_iou"] for p in per_fold]))})
        out.append({"fold": "pooled", "label": label, "seeds": seeds, "folds": len(per_fold),
                    "images": _images(lr), "tip_dice": pct(_seed_aggregate(lr, "tip_dice")[0]),
                    "tip_iou": pct(_seed_aggregate(lr, "tip_iou")[0])})
    return out


def _rung(label: str) -> str:
    if label == OURS:
        return "full"
    return label[label.index("[") + 1:label.rindex("]")] if "[" in label and label.endswith("]") else label


def table3(rows: Sequence[Row], info: Info | None = None) -> list[dict[str, Any]]:
    """Ablation ladder of our method: vis, vis+gcn, vis+kin, vis+kin+gcn, vkgl (= full), then extras.

    Pooled tip Dice / IoU x100 per label of method ``vkgl``, and the step ``delta_* = value - value of
    the row named in vs``: the previous ladder row for the ladder, the full model ``vkgl`` (if run) for
    the extra rows (e.g. ``vkgl[full+batchneg]``), which are variants of it. Every row is pooled over the
    folds that all rows have (``folds``), so a partly run ablation never meets a finished one on different
    test images. Keys: ``label``, ``rung``, ``seeds``, ``folds``, ``tip_dice``, ``tip_dice_std``, ``tip_iou``, ``tip_iou_std``, ``vs``,
    ``delta_tip_dice``, ``delta_tip_iou``, ``params_m``, ``fps``. Labels not run are left out.
    """
    methods = _methods(rows, info)
    present = [lab for lab, m in methods.items() if m == "vkgl"]
    ladder = [lab for lab in ABLATION_LADDER if lab in present]
    extras = sorted(lab for lab in present if lab not in ABLATION_LADDER)
    folds = [{r["fold"] for r in rows if r["label"] == lab} for lab in ladder + extras]
    common = set.intersection(*folds) if folds else set()
    by_label = group([r for r in rows if r["fold"] in common], "label")  # every row on the same folds
    out: list[dict[str, Any]] = []
    values: dict[str, dict[str, Any]] = {}
    for label in ladder + extras:
        dice, dice_std, n_seeds = _seed_aggregate(by_label[label], "tip_dice")
        iou, iou_std, _ = _seed_aggregate(by_label[label], "tip_iou")
        if label in ABLATION_LADDER:
            vs = out[-1]["label"] if out else None
        else:
            vs = OURS if OURS in values else (out[-1]["label"] if out else None)
        row = {"label": label, "rung": _rung(label), "seeds": n_seeds, "folds": len(common),
               "tip_dice": pct(dice), "tip_dice_std": pct(dice_std),
               "tip_iou": pct(iou), "tip_iou_std": pct(iou_std), "vs": vs,
               "delta_tip_dice": None if vs is None else pct(dice) - values[vs]["tip_dice"],
               "delta_tip_iou": None if vs is None else pct(iou) - values[vs]["tip_iou"],
               "params_m": _info(info, label, "params_m"), "fps": _info(info, label, "fps")}
        values[label] = row
        out.append(row)
    return out


def empty_share(rows: Sequence[Row]) -> list[dict[str, Any]]:
    """Per label: the share of test images (all seeds) with ``tip_empty`` (no tip in label nor in
    prediction, scored 1 by convention), overall and per fold. Keys: ``label``, ``images`` (rows),
    ``tip_empty`` (count), ``share``, ``per_fold`` (``{fold: share}``)."""
    by = group(rows, "label")
    out = []
    for label in ordered_labels(rows, OURS):
        lr = by[label]
        per_fold = {f: float(np.mean([bool(r["tip_empty"]) for r in fr]))
                    for f, fr in sorted(group(lr, "fold").items())}
        n_empty = sum(bool(r["tip_empty"]) for r in lr)
        out.append({"label": label, "images": len(lr), "tip_empty": n_empty,
                    "share": n_empty / len(lr), "per_fold": per_fold})
    return out


def has_modifiers(label: str) -> bool:
    """Whether a run label names a change beyond the paper (``vkgl[full+skips]``, ``colleoni[kinaug]``)."""
    from tipseg.config import VARIANT_MODIFIERS

    inner = label.partition("[")[2].rstrip("]")
    return any(t in VARIANT_MODIFIERS for t in inner.split("+"))


def statistics_anchors(rows: Iterable[Row]) -> list[str]:
    """The labels compared against every other: ours as the paper writes it, then each label beyond the paper."""
    labels = ordered_labels(rows, OURS)
    return [lab for lab in labels if lab == OURS] + [lab for lab in labels if lab != OURS and has_modifiers(lab)]


_PCT_KEYS = ("mean_ours", "mean_theirs", "mean_diff", "ci_low", "ci_high", "boot_std", "fold_mean_diff", "fold_t_low",
             "fold_t_high", "proc_boot_low", "proc_boot_high")


def statistics_rows(rows: Sequence[Row], metric: str = "tip_dice", n_boot: int = 10000,
                    seed: int = 0) -> list[dict[str, Any]]:
    """:func:`~tipseg.engine.statistics.compare` rows of every :func:`statistics_anchors` label, in percent, each with the seed spread
    (``seed_spread_ours`` / ``_theirs``, None below 2 seeds) and the empty-mask share
    (``empty_share_ours`` / ``_theirs``, a fraction) of both labels over all their rows in the same
    fold ("all": pooled)."""
    out = []
    spread_cache: dict[str, dict[str, float]] = {}
    empty_cache: dict[str, dict[str, float]] = {}
    for fold in {r["fold"] for r in rows} | {"all"}:
        sub = rows if fold == "all" else [r for r in rows if r["fold"] == fold]
        spread_cache[fold] = {s["label"]: s["spread"] for s in seed_spread(sub, metric)}
        empty_cache[fold] = {e["label"]: e["share"] for e in empty_share(sub)}
    anchors = statistics_anchors(rows)
    comparisons = (c for i, anchor in enumerate(anchors) for c in compare(rows, anchor, metric, n_boot=n_boot, seed=seed)
                   if c["theirs"] not in anchors[:i])  # a pair of two anchors once, from the earlier one
    for c in comparisons:
        row = dict(c)
        for k in _PCT_KEYS:
            if k in row:
                row[k] = pct(row[k])
        if "fold_diffs" in row:
            row["fold_diffs"] = {f: pct(v) for f, v in row["fold_diffs"].items()}
        f = row["fold"]
        row["seed_spread_ours"] = pct(spread_cache[f].get(row["ours"]))
        row["seed_spread_theirs"] = pct(spread_cache[f].get(row["theirs"]))
        row["empty_share_ours"] = empty_cache[f].get(row["ours"])
        row["empty_share_theirs"] = empty_cache[f].get(row["theirs"])
        out.append(row)
    return out


def seed_spread_pct(spreads: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """:func:`~tipseg.engine.statistics.seed_spread` rows with their mean, std, spread and per-seed means
    in percent."""
    return [{**s, "mean": pct(s["mean"]), "std": pct(s["std"]), "spread": pct(s["spread"]),
             "per_seed": {k: pct(v) for k, v in s["per_seed"].items()}} for s in spreads]


def check_robustness_points(points: Sequence[Mapping[str, Any]]) -> None:
    """Raise ValueError for two points of one label and scale, or a score outside [0, 1] (percent given)."""
    seen = set()
    for p in points:
        key = (p["label"], float(p["scale"]))
        if key in seen:
            raise ValueError(f"two robustness points for label {key[0]!r} at scale {key[1]:g}")
        seen.add(key)
        for k in ("tip_dice", "tip_dice_ci_low", "tip_dice_ci_high"):
            v = p.get(k)
            if v is not None and not 0.0 <= float(v) <= 1.0:
                raise ValueError(f"robustness point {k} must be in [0, 1] (a score, not percent); got {v}")
