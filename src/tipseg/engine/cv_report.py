"""``tipseg cv``'s report: the tables, box plot, learning curves and qualitative grid of the finished folds.

Every finished fold of one comparison (:func:`tipseg.engine.cv_runs.collect`) goes into the tables of
:mod:`tipseg.engine.report`, with test-time BN as each run was configured and again without it
(``no-test-time-bn/``); :func:`qualitative` draws the hardest frames (:func:`hardest_frames`) with every
method's prediction.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import cv2

from tipseg.config import TrainConfig
from tipseg.data.format import Dataset
from tipseg.data.render_cache import RenderCache
from tipseg.engine.cv_runs import collect, collect_curves, runs_of
from tipseg.engine.report import boxplot, learning_curves, qualitative_grid, write_tables
from tipseg.engine.statistics import ordered_labels


def hardest_frames(rows: list[dict], n: int = 4) -> list[tuple[str, str]]:
    """(fold, frame_id) of the ``n`` frames with the lowest mean tip Dice over methods, that have a tip."""
    by = defaultdict(list)
    for r in rows:
        if not r["tip_empty"]:
            by[(r["fold"], r["frame_id"])].append(r["tip_dice"])
    ranked = sorted(by, key=lambda k: sum(by[k]) / len(by[k]))
    picked, folds = [], set()
    for k in ranked:  # prefer one frame per procedure
        if k[0] not in folds:
            picked.append(k)
            folds.add(k[0])
        if len(picked) == n:
            break
    return picked + [k for k in ranked if k not in picked][: n - len(picked)]


def qualitative(out: Path, ds: Dataset, rows: list[dict], key: str, render_cfg, cache_dir, made_by: str) -> Path | None:
    """Grid of the hardest frames: image, label, R, and each method's prediction (first seed)."""
    frames = hardest_frames(rows)
    if not frames:
        return None
    labels = ordered_labels(rows)
    pred_dirs: dict[tuple[str, str], Path] = {}
    for rec, run_dir in runs_of(out, key):
        for lab_fold in run_dir.glob("*/predictions"):
            pred_dirs.setdefault((rec["label"], lab_fold.parent.name), lab_fold)
    image_only = not all(p.has_kinematics for p in ds.procedures.values())
    renders = None if image_only else RenderCache(ds, render_cfg, cache_dir)
    grid, titles = [], []
    for fold, frame_id in frames:
        proc = ds.procedures[fold]
        i = next(k for k, rec in enumerate(proc.frames) if rec.frame_id == frame_id)
        frame = proc.load_frame(i, load_right=False)
        cells = [frame.left, frame.labels, None if renders is None else renders.labels(fold, i)]
        for lab in labels:
            p = pred_dirs.get((lab, fold))
            img = cv2.imread(str(p / f"{frame_id}.png"), cv2.IMREAD_UNCHANGED) if p else None
            cells.append(img)
        grid.append(cells)
        titles.append(f"{fold} {frame_id}")
    return qualitative_grid(grid, out / "qualitative.png", ["image", "label (base blue, wrist yellow, tip red)", "R from the kinematics", *labels], titles,
                            made_by=made_by)


def write_report(out: Path, ds: Dataset, key: str, base: TrainConfig, made_by: str, cache_dir=None) -> list[Path]:
    """Write the tables and figures of every finished fold with comparison ``key``; returns the files written."""
    rows, info, ids = collect(out, key)
    if not rows:
        return []
    note = f"{made_by}; runs: {', '.join(ids)}"
    paths = list(write_tables(rows, info, out, note))
    paths.append(boxplot(rows, out / "boxplot_tip_dice.png", made_by=note))
    curves = collect_curves(out, key)
    if curves:
        paths.append(learning_curves(curves, out / "learning_curves.png", made_by=note))
    q = qualitative(out, ds, rows, key, base.render, cache_dir, note)
    if q is not None:
        paths.append(q)
    # the same tables without test-time BN (reported once: the effect of the paper's BN update)
    rows_none, info_none, _ = collect(out, key, test_time="none")
    if rows_none:
        (out / "no-test-time-bn").mkdir(exist_ok=True)
        paths += list(write_tables(rows_none, info_none, out / "no-test-time-bn", note + " (test-time BN off)"))
    return paths
