"""Tables for docs/results/correction-lopo (issue 10): ours with and without the closed loop, per fold.

    .venv/bin/python benchmarks/correction_lopo_report.py [--out docs/results/correction-lopo]

Pairs each image's closed-loop tip Dice (correction-lopo/<fold>/per_image_tt-bn.csv) with its open-loop
tip Dice from the same checkpoint and test-time BN (the cv run's <fold>/per_image_tt-bn.csv), bootstraps
the mean difference per fold and pooled (tipseg.engine.statistics.paired_bootstrap, 10,000 resamples,
seed 0), and writes statistics.json and table.md. Then the same pairs by scenario: each test frame's hard
scenarios are replayed from dataset.yaml (tipseg.synth.scenarios; cached in scenarios.csv) and
scenarios.md / scenarios.json give closed against open loop, and the rendered tip before and after, for
the frames showing each.
"""

import argparse
import csv
import json
from pathlib import Path

import numpy as np

from tipseg.data import read_dataset
from tipseg.engine.statistics import paired_bootstrap
from tipseg.synth.scenarios import frame_scenarios

p = argparse.ArgumentParser()
p.add_argument("--out", default="docs/results/correction-lopo")
p.add_argument("--run", default="docs/results/cv-small-40/runs/vkgl-seed0-4eee19f14a")
p.add_argument("--dataset", default="data/small")
args = p.parse_args()
out, run = Path(args.out), Path(args.run)


def rows(path):
    with open(path) as fh:
        return {r["frame_id"]: r for r in csv.DictReader(fh)}


evaluations = sorted(out.glob("*/evaluation.json"))  # the finished folds
folds_done = [ev.parent.name for ev in evaluations]
folds, pooled_a, pooled_b, table = {}, [], [], []
for ev, fold in zip(evaluations, folds_done):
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
lines = [("| held-out procedure | ours, open loop | ours, closed loop | closed - open (95 % CI) | rendered tip IoU "
         "before -> after | median tip offset (px, 640x480) before -> after |"), "|---|---|---|---|---|---|", *table]
if pooled:
    lines.append(f"| pooled ({len(pooled_a)} images) | {100 * pooled['mean_theirs']:.1f} | {100 * pooled['mean_ours']:.1f} | "
                 f"{100 * pooled['mean_diff']:+.1f} [{100 * pooled['ci_low']:+.1f}, {100 * pooled['ci_high']:+.1f}] | | |")
(out / "table.md").write_text("\n".join(lines) + "\n")
print("\n".join(lines))

# --- by scenario (issue 10: where it fails): each test frame's hard scenarios, replayed from dataset.yaml
# (tipseg.synth.scenarios) and cached in scenarios.csv, so each fold's replay runs once
scen_path = out / "scenarios.csv"
scen = {}
if scen_path.exists():
    with open(scen_path) as fh:
        scen = {(r["procedure"], r["frame_id"]): r for r in csv.DictReader(fh)}
missing = [f for f in folds_done if not any(p == f for p, _ in scen)]
if missing:
    ds = read_dataset(args.dataset)
    for f in missing:
        for fid, s in frame_scenarios(ds, f, progress=False).items():
            scen[(f, fid)] = {"procedure": f, "frame_id": fid, **s.as_row()}
    with open(scen_path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(next(iter(scen.values()))))
        w.writeheader()
        w.writerows(sorted(scen.values(), key=lambda r: (r["procedure"], r["frame_id"])))

def num(text: str) -> float:
    """A CSV cell as a float; empty (no tip to measure in the frame) as NaN."""
    return float(text) if text != "" else float("nan")


by = {}
for fold in folds_done:
    closed = rows(out / fold / "per_image_tt-bn.csv")
    opened = rows(run / fold / "per_image_tt-bn.csv")
    for fid, r in closed.items():
        for name in scen[(fold, fid)]["scenarios"].split():
            by.setdefault(name, []).append((float(r["tip_dice"]), float(opened[fid]["tip_dice"]),
                                            num(r["render_tip_iou_before"]), num(r["render_tip_iou_after"]),
                                            num(r["tip_offset_px_before"]), num(r["tip_offset_px_after"])))
order = ["clear", "smoke", "occlusion", "tip_out_of_view", "non_robotic", "blood", "reflections", "motion_blur"]
srows, sjson = [], {}
for name in [n for n in order if n in by]:
    v = np.array(by[name], dtype=float)
    st = paired_bootstrap(v[:, 0].tolist(), v[:, 1].tolist())
    sjson[name] = {"images": len(v), "closed_minus_open": st,
                   "render_tip_iou_before": float(np.nanmean(v[:, 2])), "render_tip_iou_after": float(np.nanmean(v[:, 3])),
                   "tip_offset_px_before_median": float(np.nanmedian(v[:, 4])),
                   "tip_offset_px_after_median": float(np.nanmedian(v[:, 5]))}
    srows.append(f"| {name} | {len(v)} | {100 * st['mean_theirs']:.1f} | {100 * st['mean_ours']:.1f} | "
                 f"{100 * st['mean_diff']:+.1f} [{100 * st['ci_low']:+.1f}, {100 * st['ci_high']:+.1f}] | "
                 f"{np.nanmean(v[:, 2]):.2f} -> {np.nanmean(v[:, 3]):.2f} | "
                 f"{np.nanmedian(v[:, 4]):.1f} -> {np.nanmedian(v[:, 5]):.1f} |")
slines = [("A frame counts under every scenario it shows (`clear`: none); occlusion = over "
          "20 % of a true tip hidden by tissue or a non-robotic instrument; tip_out_of_view = a true tip cut by "
          "the image border or outside it. Offsets are medians over the frames' per-arm offsets."), "",
          ("| scenario | images | ours, open loop | ours, closed loop | closed - open (95 % CI) | rendered tip IoU "
          "before -> after | median tip offset (px) before -> after |"), "|---|---|---|---|---|---|---|", *srows]
(out / "scenarios.md").write_text("\n".join(slines) + "\n")
(out / "scenarios.json").write_text(json.dumps({"scenarios": sjson, "folds": folds_done,
                                                "made_by": "benchmarks/correction_lopo_report.py"}, indent=2) + "\n")
print("\n".join(slines))
