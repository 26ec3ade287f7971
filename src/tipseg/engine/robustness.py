"""``tipseg cv --robustness``: the kinematics methods' fold models scored under scaled kinematics errors.

Each scale is a dataset regenerated with ``tipseg synth --deviation-scale`` (same seed: the same images
and labels, only kinematics.csv differs); the models of the cross-validation are scored on it again, and
image-only methods, which do not read the kinematics, are drawn as a flat reference at their
cross-validation score. With a CorrectionConfig (``tipseg cv --robustness ... --correct-kinematics``) each
kinematics method is scored at every scale with the loop closed too, as a row of its own ("<label> + closed
loop"). Writes robustness.json / .md / .png. Each kinematics row is also set against the best image-only method
over procedures at every scale (:func:`versus_image_only`): issue 20's "kinematics never make it worse than
ignoring them", with the t interval over the folds' mean differences.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from tipseg.atomic import write_json_atomic, write_text_atomic
from tipseg.data.format import read_dataset
from tipseg.data.render_cache import RenderCache
from tipseg.engine.checkpoint import build_from_checkpoint, load_checkpoint
from tipseg.engine.cv_closed_loop import correction_key
from tipseg.engine.cv_runs import Run
from tipseg.engine.evaluate import evaluate_network, read_rows, write_rows
from tipseg.engine.report import robustness_plot, robustness_table
from tipseg.engine.statistics import paired_bootstrap, t_interval_over
from tipseg.errors import TipsegError
from tipseg.models.registry import IMAGE_ONLY_LABELS, uses_kinematics


def _image_digest(proc) -> list[tuple[str, float, str]]:
    return [(r.frame_id, round(r.timestamp_s, 6), hashlib.sha1(r.left.read_bytes()).hexdigest()) for r in proc.frames]


def check_scale_datasets(dataset, scales: dict[float, str], procedures: list[str]) -> dict:
    """Read each scale's dataset and check that it holds the very images of ``dataset`` for every tested
    procedure (so only the kinematics differ); returns them by scale. A dataset drawn otherwise (another
    seed or preset, or only some of the procedures: the generator's draws then differ) is a TipsegError
    naming it, before anything trains."""
    out, want = {}, {p: _image_digest(dataset.procedures[p]) for p in procedures}
    for scale, path in sorted(scales.items()):
        ds_s = read_dataset(path)
        for p in procedures:
            if p not in ds_s.procedures:
                raise TipsegError(f"--robustness {scale:g}: has no procedure {p}, which the folds test on", path)
            if _image_digest(ds_s.procedures[p]) != want[p]:
                raise TipsegError(
                    f"--robustness {scale:g}: its images of {p} differ from the cross-validation dataset's, so its "
                    "scores would not be the same images under other kinematics errors; generate it as that dataset "
                    "was (same --preset, --seed and procedures) with only --deviation-scale changed", path)
        out[scale] = ds_s
    return out


#: The suffix of a kinematics method's label for its closed-loop row.
CLOSED_LOOP = " + closed loop"


def fold_means(rows, label: str) -> dict[str, float]:
    """``{fold: mean tip Dice}`` of ``label``'s rows, each fold's mean averaged over the seeds that scored it."""
    acc: dict[str, dict[int, list[float]]] = {}
    for r in rows:
        if r["label"] == label:
            acc.setdefault(r["fold"], {}).setdefault(int(r["seed"]), []).append(float(r["tip_dice"]))
    return {f: float(np.mean([np.mean(v) for v in by_seed.values()])) for f, by_seed in sorted(acc.items())}


def versus_image_only(kin: dict[tuple[str, float], dict[str, float]], image_only: dict[str, dict[str, float]]) -> list[dict]:
    """Each kinematics label at each scale against the image-only label with the highest mean over procedures.

    ``kin``: ``{(label, scale): {fold: mean}}``; ``image_only``: ``{label: {fold: mean}}``. Per row: ``label``,
    ``scale``, ``versus``, ``folds``, ``mean_diff`` (mean over the common folds of label - versus), ``t_low`` /
    ``t_high`` (t interval over the folds, df = folds - 1; None for one fold) and ``ahead`` (folds where the label
    is higher); the best image-only label is chosen on the folds the row shares with it. Empty without an image-only
    label."""
    out = []
    for (label, scale), per_fold in kin.items():
        # the best image-only label on the folds this row has (partial runs may differ in their folds)
        common = {lab: sorted(per_fold.keys() & f.keys()) for lab, f in image_only.items()}
        common = {lab: folds for lab, folds in common.items() if folds}
        if not common:
            continue
        best = max(common, key=lambda lab: np.mean([image_only[lab][f] for f in common[lab]]))
        folds = common[best]
        d = np.array([per_fold[f] - image_only[best][f] for f in folds])
        mean, low, high = t_interval_over(d)
        out.append({"label": label, "scale": scale, "versus": best, "folds": len(folds), "mean_diff": mean,
                    "t_low": low, "t_high": high, "ahead": int((d > 0).sum())})
    return out


def run_robustness(out: Path, runs: list[Run], folds, scales: dict, rows: list[dict], made_by: str,
                   cache_dir=None, log=print, correction=None) -> list[Path]:
    """Score each kinematics method's fold models on the same images with scaled kinematics errors.

    ``scales`` maps an error scale to a dataset regenerated with ``tipseg synth --deviation-scale``
    (same seed, so the same images and labels; only kinematics.csv differs), as :func:`check_scale_datasets`
    read and checked it. Image-only methods do not
    read the kinematics: their cross-validation score is drawn as a flat reference. Per-image rows go
    to ``runs/<run>/<fold>/robustness/scale-<s>.csv`` (small, committed; never recomputed); with ``correction``
    the closed loop's to ``scale-<s>-closed-loop-<hash>.csv`` beside them (hash: of the CorrectionConfig).
    """
    datasets = dict(sorted(scales.items()))
    loops = (None,) if correction is None else (None, correction)
    points, flat = [], set()
    scored: dict[tuple[str, float], list[dict]] = {}  # (label, scale) -> per-image rows, for the fold means
    for run in runs:
        if not uses_kinematics(run.cfg.method, run.cfg.model):
            flat.add(run.cfg.label)
            continue
        for scale, ds_s in datasets.items():
            for loop in loops:
                name = f"scale-{scale:g}.csv" if loop is None else f"scale-{scale:g}-closed-loop-{correction_key(loop)}.csv"
                label = run.cfg.label + ("" if loop is None else CLOSED_LOOP)
                scores = []
                for fold in folds:
                    fdir = out / "runs" / run.run_id / fold.test
                    csv_path = fdir / "robustness" / name
                    if not csv_path.is_file():
                        best = fdir / "checkpoints" / "best.ckpt"
                        if not best.is_file():
                            log(f"[robustness] {run.run_id}/{fold.test}: no checkpoint here, skipped")
                            continue
                        ckpt = load_checkpoint(best)
                        if loop is not None:
                            log(f"[robustness] {run.cfg.label} {fold.test} x{scale:g}, loop closed")
                        r, _ = evaluate_network(build_from_checkpoint(ckpt), ckpt.config, ds_s, fold.test,
                                                RenderCache(ds_s, run.cfg.render, cache_dir), run.cfg.test_time,
                                                correction=loop)
                        write_rows(csv_path, r)
                    fold_scores = [x["tip_dice"] for x in read_rows(csv_path)]
                    scores += fold_scores
                    scored.setdefault((label, scale), []).extend(
                        {"label": label, "seed": run.cfg.seed, "fold": fold.test, "tip_dice": x} for x in fold_scores)
                if scores:
                    ci = paired_bootstrap(scores, [0.0] * len(scores), n_boot=2000)
                    points.append({"label": label, "seed": run.cfg.seed, "scale": scale,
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
    kin = {k: fold_means(v, k[0]) for k, v in scored.items()}
    flat |= {r["label"] for r in rows if r["label"] in IMAGE_ONLY_LABELS}
    image_only = {}
    for lab in sorted(flat):
        vals = [r["tip_dice"] for r in rows if r["label"] == lab]
        if vals:
            final += [{"label": lab, "scale": s, "tip_dice": float(np.mean(vals))} for s in datasets]
            image_only[lab] = fold_means(rows, lab)
    if not final:
        return []
    versus = versus_image_only(kin, image_only)
    write_json_atomic(out / "robustness.json", {"made_by": made_by, "scales": {str(k): str(v.root) for k, v in datasets.items()},
                                                "points": final, "versus_image_only": versus})
    write_text_atomic(out / "robustness.md", robustness_table(final, flat, made_by, versus))
    return [out / "robustness.json", out / "robustness.md", robustness_plot(final, out / "robustness.png", flat, made_by)]
