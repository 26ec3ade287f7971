"""``tipseg cv --correct-kinematics``: each kinematics method's fold models scored again with the loop closed.

The loop itself is :class:`tipseg.correction.ClosedLoop` (through :func:`tipseg.engine.evaluate.evaluate_network`);
this module runs it over the folds of a cross-validation, pairs each image with its open-loop score and
writes closed_loop.md / .json.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from tipseg.atomic import write_json_atomic, write_text_atomic
from tipseg.config import CorrectionConfig
from tipseg.data.render_cache import RenderCache
from tipseg.engine.checkpoint import build_from_checkpoint, load_checkpoint
from tipseg.engine.evaluate import evaluate_network, read_rows, write_rows
from tipseg.engine.statistics import paired_bootstrap
from tipseg.models import uses_kinematics


def correction_key(correction: CorrectionConfig) -> str:
    """The 8-hex-digit hash of a CorrectionConfig that names its closed-loop files, so configs never mix."""
    return hashlib.sha256(json.dumps(correction.model_dump(mode="json"), sort_keys=True).encode()).hexdigest()[:8]


def cv_closed_loop(out: Path, ds, runs: list, folds, correction: CorrectionConfig, made_by: str, cache_dir=None,
                   log=print) -> list[Path]:
    """``tipseg cv --correct-kinematics``: score each kinematics method's fold models again with the loop
    closed, and pair every image with its open-loop score from the same checkpoint.

    Per fold the per-image rows and the correction's figures go to ``runs/<run>/<fold>/closed-loop-<hash>/``
    (``hash``: of the CorrectionConfig, so configs never mix; small, committed, never recomputed; a fold
    whose checkpoint is not on disk is skipped). ``closed_loop.md`` / ``.json``: per fold and pooled, the
    open- and closed-loop tip Dice, their paired bootstrap difference, and the rendered tip IoU and tip
    offset before and after.
    """
    key = correction_key(correction)
    table, pooled = [], {}
    for run in runs:
        if not uses_kinematics(run.cfg.method, run.cfg.model):
            continue
        mode = run.cfg.test_time
        for fold in folds:
            fdir = out / "runs" / run.run_id / fold.test
            cdir = fdir / f"closed-loop-{key}"
            rows_path, summary_path = cdir / f"per_image_tt-{mode}.csv", cdir / "summary.json"
            if not summary_path.is_file():
                best = fdir / "checkpoints" / "best.ckpt"
                if not (fdir / "metrics.json").is_file() or not best.is_file():
                    log(f"[closed loop] {run.run_id}/{fold.test}: no finished checkpoint here, skipped")
                    continue
                ckpt = load_checkpoint(best)
                log(f"[closed loop] {run.cfg.label} seed {run.cfg.seed} {fold.test}")
                rows, summary = evaluate_network(build_from_checkpoint(ckpt), ckpt.config, ds, fold.test,
                                                 RenderCache(ds, run.cfg.render, cache_dir), mode,
                                                 correction=correction, correction_out=cdir)
                write_rows(rows_path, rows)
                write_json_atomic(summary_path, summary | {"made_by": made_by})  # the fold's "done" marker: last
            closed = {r["frame_id"]: float(r["tip_dice"]) for r in read_rows(rows_path)}
            opened = {r["frame_id"]: float(r["tip_dice"]) for r in read_rows(fdir / f"per_image_tt-{mode}.csv")}
            ids = sorted(set(closed) & set(opened))
            a, b = [closed[i] for i in ids], [opened[i] for i in ids]
            c = json.loads(summary_path.read_text())["correction"]
            table.append({"label": run.cfg.label, "seed": run.cfg.seed, "fold": fold.test, "images": len(ids),
                          "open": sum(b) / len(b), "closed": sum(a) / len(a), "diff": paired_bootstrap(a, b),
                          "correction": {k: v for k, v in c.items() if k != "config"}})
            pooled.setdefault(run.cfg.label, ([], []))
            pooled[run.cfg.label][0].extend(a)
            pooled[run.cfg.label][1].extend(b)
    if not table:
        return []
    pooled_stats = {lab: paired_bootstrap(a, b) for lab, (a, b) in pooled.items()}
    payload = {"made_by": made_by, "correction_config": correction.model_dump(mode="json"), "config_hash": key,
               "folds": table, "pooled": pooled_stats}
    write_json_atomic(out / "closed_loop.json", payload)
    head = (f"# Closed loop (--correct-kinematics) against open loop, tip Dice x100\n\nMade by `{made_by}`; "
            f"correction config `{key}` (closed_loop.json). Each image is paired with its open-loop score from the "
            "same checkpoint; 95 % bootstrap CI over images.\n")
    columns = ("| method | held-out procedure | images | open loop | closed loop | closed - open | rendered tip IoU | "
               "median tip offset (px) |")
    lines = [head, columns, "|---|---|---|---|---|---|---|---|"]
    for t in table:
        d, c = t["diff"], t["correction"]
        lines.append(f"| {t['label']} (seed {t['seed']}) | {t['fold']} | {t['images']} | {100 * t['open']:.1f} | "
                     f"{100 * t['closed']:.1f} | {100 * d['mean_diff']:+.1f} [{100 * d['ci_low']:+.1f}, "
                     f"{100 * d['ci_high']:+.1f}] | {c['render_tip_iou_before']} -> {c['render_tip_iou_after']} | "
                     f"{c['tip_offset_px_before_median']} -> {c['tip_offset_px_after_median']} |")
    for lab, d in pooled_stats.items():
        lines.append(f"| {lab} | **pooled** | {d['n']} | {100 * d['mean_theirs']:.1f} | {100 * d['mean_ours']:.1f} | "
                     f"**{100 * d['mean_diff']:+.1f} [{100 * d['ci_low']:+.1f}, {100 * d['ci_high']:+.1f}]** | | |")
    write_text_atomic(out / "closed_loop.md", "\n".join(lines) + "\n")
    return [out / "closed_loop.json", out / "closed_loop.md"]
