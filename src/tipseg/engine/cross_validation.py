"""``tipseg cv``: leave-one-procedure-out cross-validation of several methods, resumable.

Layout of ``out``::

    runs/<label>-seed<seed>-<hash>/run.json          the run's config, preset, dataset fingerprint
    runs/<label>-seed<seed>-<hash>/<fold>/           one held-out procedure: the `tipseg train` folder,
        metrics.json                                 written last: its presence means "fold done"
        per_image_tt-bn.csv, per_image_tt-none.csv   per test image scores, with / without test-time BN
        curves.csv, train.json                       learning curve, training record
        checkpoints/, logs/, predictions/            local only (.gitignore): weights, logs, label PNGs
    table1.md/.csv/.json ... statistics.*, boxplot_tip_dice.png, learning_curves.png, qualitative.png,
    [robustness.*]

``<hash>`` covers the whole training config (method, variant, preset, schedule, augmentation, render
settings, seed) and the dataset's fingerprint, so results of different configs or data never mix. A
fold with ``metrics.json`` is never rerun: the small committed files are enough to skip it on a fresh
clone. A fold interrupted mid-training resumes from its ``last.ckpt`` (same config by construction);
one interrupted before its first checkpoint starts again. Tables gather every finished run in
``out/runs`` that shares this invocation's comparison key (everything but method, variant and seed),
so a later call with ``--seeds 1`` adds to the same tables.

This module runs the folds (:func:`cross_validate`); the runs' identity, fold locks, one fold's training
and the finished folds' reading are :mod:`tipseg.engine.cv_runs`, the tables and figures
:mod:`tipseg.engine.cv_report`, the robustness study :mod:`tipseg.engine.robustness`, the closed loop
:mod:`tipseg.engine.cv_closed_loop`, and the dataset's fingerprint :mod:`tipseg.data.fingerprint`.
"""

from __future__ import annotations

import shlex
import sys
import time
from pathlib import Path

from tipseg.atomic import write_json_atomic
from tipseg.config import TrainConfig, override_train_config
from tipseg.data.fingerprint import dataset_fingerprint, generator_version
from tipseg.data.format import read_dataset, require_kinematics
from tipseg.data.splits import check_procedures, lopo_folds
from tipseg.engine.cv_closed_loop import cv_closed_loop
from tipseg.engine.cv_report import hardest_frames, qualitative, write_report
from tipseg.engine.cv_runs import (
    Run,
    claim_fold,
    collect,
    collect_curves,
    comparison_key,
    parse_method,
    release_fold,
    run_fold,
)
from tipseg.engine.robustness import check_scale_datasets, run_robustness
from tipseg.errors import TipsegError
from tipseg.models.registry import IMAGE_ONLY_LABELS, uses_kinematics
from tipseg.provenance import require_clean_tree

# the names this module had before it was split keep working from here (callers' scripts)
__all__ = ["WAIT_POLL_S", "Run", "collect", "collect_curves", "comparison_key", "cross_validate", "dataset_fingerprint",
           "hardest_frames", "parse_method", "qualitative", "run_fold", "run_robustness", "write_report"]

#: seconds between looks at a fold another process of this host is training (tests make it short)
WAIT_POLL_S = 10.0


def cross_validate(dataset, methods: list[str], out, base: TrainConfig, preset: str, seeds=(0,),
                   folds: list[str] | None = None, cache_dir=None, progress: bool | None = None,
                   log=None, limit_train_batches=None, robustness: dict[float, str] | None = None,
                   report_only: bool = False, correction=None, allow_dirty: bool = True) -> dict:
    """Run every (method, seed, fold) not finished yet, then write the tables and figures.

    ``report_only``: train nothing; write the tables and figures of the folds already finished.
    ``correction`` (a CorrectionConfig): also score the kinematics methods' fold models with the loop
    closed (:func:`tipseg.engine.cv_closed_loop.cv_closed_loop`: closed_loop.md / .json), and with ``robustness``
    at every scale too (a "<label> + closed loop" row of robustness.md).
    ``allow_dirty=False`` (``tipseg cv`` without ``--allow-dirty``): refuse to train from a git work tree
    with uncommitted changes (:func:`tipseg.provenance.require_clean_tree`); either way the diff is
    recorded beside each fold's metrics.json.

    Folds another process holds (its ``.lock``) are skipped at first; then a live process of this host is
    waited for (its fold is taken over if it dies), while a fold held on another host is respected and
    ends the call with a TipsegError after the tables of the finished folds are written."""
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    ds = read_dataset(dataset) if not hasattr(dataset, "procedures") else dataset
    all_folds = lopo_folds(ds)
    if folds:
        check_procedures(ds, folds)
        all_folds = [f for f in all_folds if f.test in folds]
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise TipsegError("exists and is a file; --out must be a folder", out)
    if not methods:
        raise TipsegError("no methods given (e.g. --methods vkgl unet colleoni)")
    configs = [parse_method(m, override_train_config(base.model_dump(), f"seed {s!r}", seed=s))
               for s in seeds for m in methods]
    for c in configs:  # before anything trains: an image-only dataset refuses kinematics methods at once
        if uses_kinematics(c.method, c.model):
            require_kinematics(ds, list(ds.procedures), c.label, IMAGE_ONLY_LABELS)
    scale_sets = check_scale_datasets(ds, robustness, [f.test for f in all_folds]) if robustness else None
    fingerprint = dataset_fingerprint(ds)
    runs = [Run(c, preset, fingerprint, generator_version(ds)) for c in configs]
    key = comparison_key(base, preset, fingerprint)
    made_by = "tipseg " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else "tipseg.engine.cross_validation"
    done, ran, busy, missing = 0, 0, 0, 0
    checked_tree = False
    pending: list[tuple[Run, object, object]] = []  # folds another process held when we came to them

    def train_fold(run: Run, fold) -> None:
        nonlocal ran, checked_tree
        fdir = out / "runs" / run.run_id / fold.test
        if not checked_tree:  # before the first fold trains (bad input is refused first, even from a dirty tree)
            try:
                require_clean_tree("tipseg cv", allow_dirty)
            except TipsegError:
                release_fold(fdir)
                raise
            checked_tree = True
        log(f"[cv] {run.cfg.label} seed {run.cfg.seed}: train on {len(fold.train)} procedures, test {fold.test}")
        try:
            m = run_fold(run, ds, fold, fdir, cache_dir, progress, log, limit_train_batches)
        finally:
            release_fold(fdir)
        ran += 1
        s = m["modes"][run.cfg.test_time]
        log(f"[cv] {run.cfg.label} seed {run.cfg.seed} {fold.test}: tip Dice {100 * s['tip_dice']:.1f} "
            f"IoU {100 * s['tip_iou']:.1f} ({m['wall_seconds']:.0f} s)")
        write_report(out, ds, key, base, made_by, cache_dir)

    for run in runs:
        folder = out / "runs" / run.run_id
        folder.mkdir(parents=True, exist_ok=True)
        write_json_atomic(folder / "run.json", run.record())
        for fold in all_folds:
            fdir = folder / fold.test
            if (fdir / "metrics.json").is_file():
                done += 1
                continue
            if report_only:
                missing += 1
                continue
            holder = claim_fold(fdir, log)
            if holder is not None:
                log(f"[cv] {run.cfg.label} seed {run.cfg.seed} {fold.test}: {holder.describe()} is running it "
                    f"({holder.why}); skipped for now")
                pending.append((run, fold, holder))
                continue
            if (fdir / "metrics.json").is_file():  # finished by another process between our two looks
                release_fold(fdir)
                done += 1
                continue
            train_fold(run, fold)
    # folds held by live processes of this host: wait for them (take over if they die); another host's: respected
    elsewhere: list[str] = []
    for run, fold, _ in pending:
        fdir = out / "runs" / run.run_id / fold.test
        said = False
        while True:
            if (fdir / "metrics.json").is_file():
                busy += 1
                break
            holder = claim_fold(fdir, log)
            if holder is None:  # released or stale: ours now
                if (fdir / "metrics.json").is_file():
                    release_fold(fdir)
                    busy += 1
                else:
                    train_fold(run, fold)
                break
            if holder.state == "remote":
                log(f"[cv] {run.cfg.label} seed {run.cfg.seed} {fold.test}: left to {holder.describe()} "
                    "(another host); not finished yet")
                elsewhere.append(f"{run.run_id}/{fold.test} ({holder.describe()})")
                break
            if not said:
                log(f"[cv] {run.cfg.label} seed {run.cfg.seed} {fold.test}: waiting for {holder.describe()} "
                    "to finish it")
                said = True
            time.sleep(WAIT_POLL_S)
    paths = write_report(out, ds, key, base, made_by, cache_dir)
    if robustness:
        rows, _, _ = collect(out, key)
        paths += run_robustness(out, runs, all_folds, scale_sets, rows, made_by, cache_dir, log, correction)
    if correction is not None:
        paths += cv_closed_loop(out, ds, runs, all_folds, correction, made_by, cache_dir, log)
    if elsewhere:
        raise TipsegError(f"{len(elsewhere)} fold(s) held by a process of another host are not finished, so the "
                          f"tables cover only the finished folds: {'; '.join(elsewhere)}. Rerun when that job ends "
                          "(a lock of another host is never taken over: remove its .lock file if the job is dead)",
                          out)
    return {"out": str(out), "folds_skipped": done, "folds_run": ran, "folds_busy": busy, "folds_missing": missing,
            "files": [str(p) for p in paths], "comparison_key": key}
