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
"""

from __future__ import annotations

import hashlib
import json
import re
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from tipseg.atomic import write_json_atomic, write_text_atomic
from tipseg.config import TrainConfig, load_config
from tipseg.data.format import CAMERA_YAML, FRAMES_CSV, KINEMATICS_CSV, Dataset, require_kinematics
from tipseg.engine.cv_closed_loop import cv_closed_loop
from tipseg.errors import TipsegError
from tipseg.models.registry import (
    ABLATION_LADDER,
    EXTRA_LABELS,
    IMAGE_ONLY_LABELS,
    METHODS,
    OURS,
    uses_kinematics,
)

_SPEC = re.compile(r"^(?P<method>[a-z0-9]+)(\[(?P<variant>[a-z+]+)\])?$")
_COMPARED = ("method", "seed")  # fields that may differ between the runs of one table
_MODEL_COMPARED = ("variant", "nc_negatives")


def dataset_fingerprint(ds: Dataset) -> str:
    """Hash of what a result depends on in a dataset: per procedure its cameras, frames, kinematics and labels."""
    from tipseg.data.render_cache import instruments_fingerprint

    h = hashlib.sha256(instruments_fingerprint(ds).encode())
    for name, proc in ds.procedures.items():
        h.update(name.encode())
        for f in (CAMERA_YAML, FRAMES_CSV, KINEMATICS_CSV):
            p = proc.folder / f
            h.update(p.read_bytes() if p.is_file() else b"")
        for rec in proc.frames:
            if rec.label is not None and rec.label.is_file():
                h.update(rec.label.read_bytes())
    return h.hexdigest()[:16]


def parse_method(spec: str, base: TrainConfig) -> TrainConfig:
    """``unet`` | ``vkgl`` | ``vkgl[vis+gcn]`` | ``vkgl[full+batchneg]`` -> the run's config."""
    m = _SPEC.match(spec.strip())
    if not m or m["method"] not in METHODS:
        variants = ", ".join(lab for lab in (*ABLATION_LADDER, *EXTRA_LABELS) if lab != OURS)
        raise TipsegError(f"unknown method {spec!r}; choose from {', '.join(METHODS)} ({OURS} also as {variants})")
    model = base.model.model_dump()
    variant = m["variant"]
    if variant is not None:
        if m["method"] != OURS:
            raise TipsegError(f"{spec!r}: only {OURS} has variants")
        if variant.endswith("+batchneg"):
            variant, model["nc_negatives"] = variant[: -len("+batchneg")], "batch"
        model["variant"] = variant
    else:
        model["variant"] = "full"
    data = base.model_dump() | {"method": m["method"], "model": model}
    return load_config(TrainConfig, data, f"method {spec!r}")


def _config_dict(cfg: TrainConfig) -> dict:
    """The config as hashed: fields left at their default are omitted, so a field added later (with a
    default) does not orphan finished runs; every preset value that differs from a default is kept."""
    return cfg.model_dump(mode="json", exclude_defaults=True)


def _hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:10]


def comparison_key(cfg: TrainConfig, preset: str, fingerprint: str) -> str:
    d = _config_dict(cfg)
    for k in _COMPARED:
        d.pop(k, None)
    for k in _MODEL_COMPARED:
        d.get("model", {}).pop(k, None)
    return _hash({"config": d, "preset": preset, "dataset": fingerprint})


@dataclass
class Run:
    cfg: TrainConfig
    preset: str
    fingerprint: str

    @property
    def run_id(self) -> str:
        h = _hash({"config": _config_dict(self.cfg), "preset": self.preset, "dataset": self.fingerprint})
        safe = self.cfg.label.replace("[", "-").replace("]", "").replace("+", "_")
        return f"{safe}-seed{self.cfg.seed}-{h}"

    def record(self) -> dict:
        return {"label": self.cfg.label, "method": self.cfg.method, "seed": self.cfg.seed, "preset": self.preset,
                "dataset_fingerprint": self.fingerprint,
                "comparison_key": comparison_key(self.cfg, self.preset, self.fingerprint),
                "config": self.cfg.model_dump(mode="json")}


#: seconds between looks at a fold another process of this host is training (tests make it short)
WAIT_POLL_S = 10.0


def _claim(fdir: Path, log=print):
    """Take the fold for this process (``fdir/.lock``, see :mod:`tipseg.lockfile`): None when taken, else
    the :class:`~tipseg.lockfile.Holder` that keeps it (a live process of this host, or one of another host).

    Lets several ``tipseg cv`` processes (cluster jobs, or two on one machine) share one ``--out``: each
    fold is trained by one of them; a lock left by a process that died (or whose pid now names another
    process) is taken over with a message; a lock of another host is respected."""
    from tipseg.lockfile import acquire

    def told(stale) -> None:
        log(f"[lock] {fdir / '.lock'}: taking over a stale lock ({stale.describe() if stale.record else 'no holder'}: "
            f"{stale.why})")

    fdir.mkdir(parents=True, exist_ok=True)
    return acquire(fdir / ".lock", told, reentrant=True)


def _release(fdir: Path) -> None:
    from tipseg.lockfile import release

    release(fdir / ".lock")


def _write_json(path: Path, obj: dict) -> None:
    write_json_atomic(path, obj)


def run_fold(run: Run, ds: Dataset, fold, folder: Path, cache_dir=None, progress=None, log=print,
             limit_train_batches=None) -> dict:
    """Train on ``fold.train``, score ``fold.test`` with and without test-time BN; returns metrics.json's dict."""
    from tipseg.data.render_cache import RenderCache
    from tipseg.engine.checkpoint import build_from_checkpoint, load_checkpoint
    from tipseg.engine.evaluate import evaluate_network, measure_fps, write_rows
    from tipseg.engine.train import train
    from tipseg.models import count_parameters
    from tipseg.provenance import provenance

    t0 = time.perf_counter()
    res = train(ds, fold.train, folder, run.cfg, run.preset, resume=True, cache_dir=cache_dir, progress=progress,
                limit_train_batches=limit_train_batches)
    ckpt = load_checkpoint(res.best)
    net = build_from_checkpoint(ckpt)
    renders = RenderCache(ds, run.cfg.render, cache_dir) if uses_kinematics(run.cfg.method, run.cfg.model) else None
    modes = {}
    for mode in dict.fromkeys((run.cfg.test_time, "none")):
        rows, summary = evaluate_network(net, run.cfg, ds, fold.test, renders, mode,
                                         predictions_dir=folder / "predictions" if mode == run.cfg.test_time else None)
        write_rows(folder / f"per_image_tt-{mode}.csv", rows)
        modes[mode] = summary
    fps = measure_fps(net, run.cfg.model.input_hw)
    metrics = {
        "label": run.cfg.label, "method": run.cfg.method, "seed": run.cfg.seed, "fold": fold.test,
        "train_procedures": list(fold.train), "test_time": run.cfg.test_time, "modes": modes,
        "params_m": round(count_parameters(net) / 1e6, 3), "fps": fps, "input_hw": list(run.cfg.model.input_hw),
        "train_seconds": round(res.seconds, 1), "epochs": res.epochs, "best_val_tip_dice": res.best_val_tip_dice,
        "checkpoint": res.best.name, "wall_seconds": round(time.perf_counter() - t0, 1),
        "provenance": provenance(run.cfg.model_dump(mode="json"), run.cfg.seed, diff_dir=folder) | {"preset": run.preset},
    }
    _write_json(folder / "metrics.json", metrics)  # last, whole: its presence means "fold done"
    if res.last.is_file() and res.last != res.best:
        res.last.unlink()  # only needed to resume; best.ckpt stays for evaluation and robustness
    return metrics


def collect(out: Path, key: str, test_time: str | None = None) -> tuple[list[dict], dict, list[str]]:
    """(per-image rows, per-label info, run ids) of every finished fold in ``out/runs`` with comparison ``key``."""
    from tipseg.engine.evaluate import read_rows

    rows, info, ids = [], {}, []
    for run_json in sorted((out / "runs").glob("*/run.json")):
        rec = json.loads(run_json.read_text())
        if rec.get("comparison_key") != key:
            continue
        folds = sorted(run_json.parent.glob("*/metrics.json"))
        if folds:
            ids.append(run_json.parent.name)
        for mj in folds:
            m = json.loads(mj.read_text())
            mode = test_time or m["test_time"]
            csv_path = mj.parent / f"per_image_tt-{mode}.csv"
            if csv_path.is_file():
                rows += read_rows(csv_path)
            i = info.setdefault(m["label"], {"method": m["method"], "params_m": m["params_m"], "fps": []})
            i["fps"].append(m["fps"])
    for i in info.values():
        i["fps"] = round(sum(i["fps"]) / len(i["fps"]), 1)
    return rows, info, ids


def collect_curves(out: Path, key: str) -> dict[str, list[list[dict]]]:
    """Per label: the learning curve (``curves.csv`` rows) of each finished fold and seed with comparison ``key``."""
    import csv

    curves: dict[str, list[list[dict]]] = {}
    for run_json in sorted((out / "runs").glob("*/run.json")):
        rec = json.loads(run_json.read_text())
        if rec.get("comparison_key") != key:
            continue
        for mj in sorted(run_json.parent.glob("*/metrics.json")):
            path = mj.parent / "curves.csv"
            if path.is_file():
                with path.open(newline="") as f:
                    curves.setdefault(json.loads(mj.read_text())["label"], []).append(list(csv.DictReader(f)))
    return curves


def hardest_frames(rows: list[dict], n: int = 4) -> list[tuple[str, str]]:
    """(fold, frame_id) of the ``n`` frames with the lowest mean tip Dice over methods, that have a tip."""
    from collections import defaultdict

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
    import cv2

    from tipseg.data.render_cache import RenderCache
    from tipseg.engine.report import qualitative_grid
    from tipseg.engine.statistics import ordered_labels

    frames = hardest_frames(rows)
    if not frames:
        return None
    labels = ordered_labels(rows)
    pred_dirs: dict[tuple[str, str], Path] = {}
    for run_json in sorted((out / "runs").glob("*/run.json")):
        rec = json.loads(run_json.read_text())
        if rec.get("comparison_key") == key:
            for lab_fold in run_json.parent.glob("*/predictions"):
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
    from tipseg.engine.report import boxplot, learning_curves, write_tables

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


def run_robustness(out: Path, runs: list[Run], folds, scales: dict[float, str], rows: list[dict], made_by: str,
               cache_dir=None, log=print) -> list[Path]:
    """Score each kinematics method's fold models on the same images with scaled kinematics errors.

    ``scales`` maps an error scale to a dataset regenerated with ``tipseg synth --deviation-scale``
    (same seed, so the same images and labels; only kinematics.csv differs). Image-only methods do not
    read the kinematics: their cross-validation score is drawn as a flat reference. Per-image rows go
    to ``runs/<run>/<fold>/robustness/scale-<s>.csv`` (small, committed; never recomputed).
    """
    import numpy as np

    from tipseg.data import read_dataset
    from tipseg.data.render_cache import RenderCache
    from tipseg.engine.checkpoint import build_from_checkpoint, load_checkpoint
    from tipseg.engine.evaluate import evaluate_network, read_rows, write_rows
    from tipseg.engine.report import robustness_plot, robustness_table
    from tipseg.engine.statistics import paired_bootstrap

    datasets = {s: read_dataset(p) for s, p in sorted(scales.items())}
    points, flat = [], set()
    for run in runs:
        if not uses_kinematics(run.cfg.method, run.cfg.model):
            flat.add(run.cfg.label)
            continue
        for scale, ds_s in datasets.items():
            scores = []
            for fold in folds:
                fdir = out / "runs" / run.run_id / fold.test
                csv_path = fdir / "robustness" / f"scale-{scale:g}.csv"
                if not csv_path.is_file():
                    best = fdir / "checkpoints" / "best.ckpt"
                    if not best.is_file():
                        log(f"[robustness] {run.run_id}/{fold.test}: no checkpoint here, skipped")
                        continue
                    ckpt = load_checkpoint(best)
                    r, _ = evaluate_network(build_from_checkpoint(ckpt), ckpt.config, ds_s, fold.test,
                                            RenderCache(ds_s, run.cfg.render, cache_dir), run.cfg.test_time)
                    write_rows(csv_path, r)
                scores += [x["tip_dice"] for x in read_rows(csv_path)]
            if scores:
                ci = paired_bootstrap(scores, [0.0] * len(scores), n_boot=2000)
                points.append({"label": run.cfg.label, "seed": run.cfg.seed, "scale": scale,
                               "tip_dice": float(np.mean(scores)), "tip_dice_ci_low": ci["ci_low"],
                               "tip_dice_ci_high": ci["ci_high"], "images": len(scores)})
    # one point per label and scale: mean over seeds
    merged: dict[tuple, list] = {}
    for pt in points:
        merged.setdefault((pt["label"], pt["scale"]), []).append(pt)
    final = [{"label": k[0], "scale": k[1], "tip_dice": float(np.mean([p["tip_dice"] for p in v])),
              "tip_dice_ci_low": float(np.mean([p["tip_dice_ci_low"] for p in v])),
              "tip_dice_ci_high": float(np.mean([p["tip_dice_ci_high"] for p in v])), "seeds": len(v)}
             for k, v in merged.items()]
    flat |= {r["label"] for r in rows if r["label"] in IMAGE_ONLY_LABELS}
    for lab in sorted(flat):
        vals = [r["tip_dice"] for r in rows if r["label"] == lab]
        if vals:
            final += [{"label": lab, "scale": s, "tip_dice": float(np.mean(vals))} for s in datasets]
    if not final:
        return []
    _write_json(out / "robustness.json", {"made_by": made_by, "scales": {str(k): v for k, v in scales.items()},
                                          "points": final})
    write_text_atomic(out / "robustness.md", robustness_table(final, flat, made_by))
    return [out / "robustness.json", out / "robustness.md", robustness_plot(final, out / "robustness.png", flat, made_by)]


def cross_validate(dataset, methods: list[str], out, base: TrainConfig, preset: str, seeds=(0,),
                   folds: list[str] | None = None, cache_dir=None, progress: bool | None = None,
                   log=None, limit_train_batches=None, robustness: dict[float, str] | None = None,
                   report_only: bool = False, correction=None, allow_dirty: bool = True) -> dict:
    """Run every (method, seed, fold) not finished yet, then write the tables and figures.

    ``report_only``: train nothing; write the tables and figures of the folds already finished.
    ``correction`` (a CorrectionConfig): also score the kinematics methods' fold models with the loop
    closed (:func:`tipseg.engine.cv_closed_loop.cv_closed_loop`: closed_loop.md / .json).
    ``allow_dirty=False`` (``tipseg cv`` without ``--allow-dirty``): refuse to train from a git work tree
    with uncommitted changes (:func:`tipseg.provenance.require_clean_tree`); either way the diff is
    recorded beside each fold's metrics.json.

    Folds another process holds (its ``.lock``) are skipped at first; then a live process of this host is
    waited for (its fold is taken over if it dies), while a fold held on another host is respected and
    ends the call with a TipsegError after the tables of the finished folds are written."""
    from tipseg.data import read_dataset
    from tipseg.data.splits import check_procedures, lopo_folds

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
    configs = [parse_method(m, base.model_copy(update={"seed": s})) for s in seeds for m in methods]
    for c in configs:  # before anything trains: an image-only dataset refuses kinematics methods at once
        if uses_kinematics(c.method, c.model):
            require_kinematics(ds, list(ds.procedures), c.label, IMAGE_ONLY_LABELS)
    fingerprint = dataset_fingerprint(ds)
    runs = [Run(c, preset, fingerprint) for c in configs]
    key = comparison_key(base, preset, fingerprint)
    made_by = "tipseg " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else "tipseg.engine.cross_validation"
    done, ran, busy, missing = 0, 0, 0, 0
    checked_tree = False
    pending: list[tuple[Run, object, object]] = []  # folds another process held when we came to them

    def train_fold(run: Run, fold) -> None:
        nonlocal ran, checked_tree
        fdir = out / "runs" / run.run_id / fold.test
        if not checked_tree:  # before the first fold trains (bad input is refused first, even from a dirty tree)
            from tipseg.provenance import require_clean_tree

            try:
                require_clean_tree("tipseg cv", allow_dirty)
            except TipsegError:
                _release(fdir)
                raise
            checked_tree = True
        log(f"[cv] {run.cfg.label} seed {run.cfg.seed}: train on {len(fold.train)} procedures, test {fold.test}")
        try:
            m = run_fold(run, ds, fold, fdir, cache_dir, progress, log, limit_train_batches)
        finally:
            _release(fdir)
        ran += 1
        s = m["modes"][run.cfg.test_time]
        log(f"[cv] {run.cfg.label} seed {run.cfg.seed} {fold.test}: tip Dice {100 * s['tip_dice']:.1f} "
            f"IoU {100 * s['tip_iou']:.1f} ({m['wall_seconds']:.0f} s)")
        write_report(out, ds, key, base, made_by, cache_dir)

    for run in runs:
        folder = out / "runs" / run.run_id
        folder.mkdir(parents=True, exist_ok=True)
        _write_json(folder / "run.json", run.record())
        for fold in all_folds:
            fdir = folder / fold.test
            if (fdir / "metrics.json").is_file():
                done += 1
                continue
            if report_only:
                missing += 1
                continue
            holder = _claim(fdir, log)
            if holder is not None:
                log(f"[cv] {run.cfg.label} seed {run.cfg.seed} {fold.test}: {holder.describe()} is running it "
                    f"({holder.why}); skipped for now")
                pending.append((run, fold, holder))
                continue
            if (fdir / "metrics.json").is_file():  # finished by another process between our two looks
                _release(fdir)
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
            holder = _claim(fdir, log)
            if holder is None:  # released or stale: ours now
                if (fdir / "metrics.json").is_file():
                    _release(fdir)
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
        paths += run_robustness(out, runs, all_folds, robustness, rows, made_by, cache_dir, log)
    if correction is not None:
        paths += cv_closed_loop(out, ds, runs, all_folds, correction, made_by, cache_dir, log)
    if elsewhere:
        raise TipsegError(f"{len(elsewhere)} fold(s) held by a process of another host are not finished, so the "
                          f"tables cover only the finished folds: {'; '.join(elsewhere)}. Rerun when that job ends "
                          "(a lock of another host is never taken over: remove its .lock file if the job is dead)",
                          out)
    return {"out": str(out), "folds_skipped": done, "folds_run": ran, "folds_busy": busy, "folds_missing": missing,
            "files": [str(p) for p in paths], "comparison_key": key}
