"""Tables for docs/results/correction-lopo (issue 10): ours with and without the closed loop, per fold.

    .venv/bin/python benchmarks/correction_lopo_report.py [--out docs/results/correction-lopo]

Pairs each image's closed-loop tip Dice (correction-lopo/<fold>/per_image_tt-bn.csv) with its open-loop
tip Dice from the same checkpoint and test-time BN (the cv run's <fold>/per_image_tt-bn.csv), bootstraps
the mean difference per fold and pooled (tipseg.engine.statistics.paired_bootstrap, 10,000 resamples,
seed 0), and writes statistics.json and table.md.
"""

import argparse
import csv
import json
from pathlib import Path

import numpy as np

from tipseg.engine.statistics import paired_bootstrap

p = argparse.ArgumentParser()
p.add_argument("--out", default="docs/results/correction-lopo")
p.add_argument("--run", default="docs/results/cv-small-40/runs/vkgl-seed0-4eee19f14a")
args = p.parse_args()
out, run = Path(args.out), Path(args.run)


def rows(path):
    with open(path) as fh:
        return {r["frame_id"]: r for r in csv.DictReader(fh)}


folds, pooled_a, pooled_b, table = {}, [], [], []
for ev in sorted(out.glob("*/evaluation.json")):
    fold = ev.parent.name
    closed, opened = rows(ev.parent / "per_image_tt-bn.csv"), rows(run / fold / "per_image_tt-bn.csv")
    ids = sorted(closed)
    a = [float(closed[i]["tip_dice"]) for i in ids]
    b = [float(opened[i]["tip_dice"]) for i in ids]
    s = json.loads(ev.read_text())["modes"]["bn"]
    c = s["correction"]
    stats = paired_bootstrap(a, b)
    folds[fold] = {"closed_minus_open": stats, "correction": {k: v for k, v in c.items() if k != "config"},
                   "open_loop_tip_dice": s["open_loop"]["tip_dice"], "closed_loop_tip_dice": s["tip_dice"]}
    pooled_a += a
    pooled_b += b
    table.append(f"| {fold} | {100 * s['open_loop']['tip_dice']:.1f} | {100 * s['tip_dice']:.1f} | "
                 f"{100 * stats['mean_diff']:+.1f} [{100 * stats['ci_low']:+.1f}, {100 * stats['ci_high']:+.1f}] | "
                 f"{c['render_tip_iou_before']:.2f} -> {c['render_tip_iou_after']:.2f} | "
                 f"{c['tip_offset_px_before_median']:.1f} -> {c['tip_offset_px_after_median']:.1f} |")
pooled = paired_bootstrap(pooled_a, pooled_b) if pooled_a else None
(out / "statistics.json").write_text(json.dumps({"folds": folds, "pooled": pooled, "made_by":
                                                 "benchmarks/correction_lopo_report.py"}, indent=2) + "\n")
lines = ["| held-out procedure | ours, open loop | ours, closed loop | closed - open (95 % CI) | rendered tip IoU "
         "before -> after | median tip offset (px, 640x480) before -> after |", "|---|---|---|---|---|---|", *table]
if pooled:
    lines.append(f"| pooled ({len(pooled_a)} images) | {100 * pooled['mean_theirs']:.1f} | {100 * pooled['mean_ours']:.1f} | "
                 f"{100 * pooled['mean_diff']:+.1f} [{100 * pooled['ci_low']:+.1f}, {100 * pooled['ci_high']:+.1f}] | | |")
(out / "table.md").write_text("\n".join(lines) + "\n")
print("\n".join(lines))
