"""Markdown text of the report: the tables, the statistics and the robustness table, from their rows.

Scores arrive x100 (:mod:`tipseg.engine.report_tables`) and are shown with one decimal. Each text starts
with its "made by" note as an HTML comment.
"""

from __future__ import annotations

from collections.abc import Collection, Iterable, Mapping, Sequence
from typing import Any

from tipseg.engine.report_tables import OURS, check_robustness_points, pct
from tipseg.engine.report_text import NO_RUNS, one_line, scale_name
from tipseg.models.registry import ABLATION_LADDER


def _md_head(made_by: str, title: str) -> list[str]:
    return [f"<!-- made by: {one_line(made_by)} -->", "", f"# {title}", ""]


def _f(x: float | None, signed: bool = False) -> str:
    if x is None:
        return "-"
    return f"{x:+.1f}" if signed else f"{x:.1f}"


def _pm(x: float | None, std: float | None) -> str:
    return _f(x) if std is None else f"{_f(x)} ± {std:.1f}"


def _md_table(headers: Sequence[str], body: Iterable[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in body]
    return lines + [""]


def _num(x: float | None, digits: int = 1) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def table1_md(t1: Sequence[Mapping[str, Any]], made_by: str) -> str:
    """Table 1 (ours against the baselines) as markdown, from :func:`~tipseg.engine.report_tables.table1` rows."""
    lines = _md_head(made_by, "Table 1: tip segmentation, ours against the baselines")
    if not t1:
        return "\n".join([*lines, NO_RUNS, ""])
    lines += [
        ("Scores x100. Mean over all test images of all held-out procedures (pooled, so procedures weigh "
        "by their image count), computed per seed and then averaged over seeds; ± the sample std over "
        "seeds when there are >= 2 seeds. Per-procedure means and their mean are in table 2."),
        "",
    ]
    body = [[r["label"], r["seeds"], r["images"], _pm(r["tip_dice"], r["tip_dice_std"]),
             _pm(r["tip_iou"], r["tip_iou_std"]), _f(r["wrist_dice"]), _f(r["base_dice"]),
             _f(r["instrument_dice"]), _num(r["fps"]), _num(r["params_m"], 2)] for r in t1]
    lines += _md_table(["Method", "Seeds", "Images", "Tip Dice", "Tip IoU", "Wrist Dice", "Base Dice",
                        "Instrument Dice", "FPS", "Params (M)"], body)
    return "\n".join(lines)


def table2_md(t2: Sequence[Mapping[str, Any]], made_by: str) -> str:
    """Table 2 (tip Dice / IoU per held-out procedure, mean and pooled rows) as markdown."""
    lines = _md_head(made_by, "Table 2: tip Dice / IoU per held-out procedure")
    if not t2:
        return "\n".join([*lines, NO_RUNS, ""])
    labels = list(dict.fromkeys(r["label"] for r in t2))
    folds = list(dict.fromkeys(r["fold"] for r in t2 if r["fold"] not in ("mean", "pooled")))
    cell = {(r["fold"], r["label"]): r for r in t2}
    n_folds = len(folds)
    lines += [
        ("Scores x100, each cell tip Dice / tip IoU: the mean over the procedure's test images (per seed, "
        "then averaged over seeds). **mean** = the mean of the per-procedure means (every procedure "
        "weighs the same, the paper's convention); **pooled** = the mean over all test images (procedures "
        "weigh by their image count, as in table 1)."),
        "",
    ]
    body = []
    for fold in [*folds, "mean", "pooled"]:
        name = {"mean": "**mean** (of procedures)", "pooled": "**pooled** (over images)"}.get(fold, fold)
        images = max((cell[(fold, lab)]["images"] for lab in labels if (fold, lab) in cell), default=0)
        cells = []
        for lab in labels:
            r = cell.get((fold, lab))
            if r is None:
                cells.append("-")
                continue
            mark = "*" if fold in ("mean", "pooled") and r["folds"] < n_folds else ""
            cells.append(f"{_f(r['tip_dice'])} / {_f(r['tip_iou'])}{mark}")
        body.append([name, images, *cells])
    lines += _md_table(["Procedure", "Images", *labels], body)
    if any(r["folds"] < n_folds for r in t2 if r["fold"] == "mean"):
        lines += [f"\\* over fewer than the {n_folds} procedures (runs missing), so not comparable.", ""]
    return "\n".join(lines)


def table3_md(t3: Sequence[Mapping[str, Any]], made_by: str) -> str:
    """Table 3 (the ablation ladder of vkgl and its steps) as markdown."""
    lines = _md_head(made_by, "Table 3: ablation ladder of vkgl")
    ablations = [r for r in t3 if r["label"] != OURS]
    if not ablations:
        lines += ["No ablation runs yet." if t3 else NO_RUNS, ""]
        if not t3:
            return "\n".join(lines)
    lines += [
        (f"Scores x100, pooled over the test images of the {t3[0]['folds']} held-out procedures that every row "
        "has, and averaged over seeds. Step = this "
        "row - the row in *vs*: the previous rung of the ladder vis -> vis+gcn -> vis+kin -> vis+kin+gcn "
        "-> full, and the full model for the extra variants."),
        "",
    ]
    body = [[r["label"], r["rung"], r["seeds"], _pm(r["tip_dice"], r["tip_dice_std"]),
             _pm(r["tip_iou"], r["tip_iou_std"]), r["vs"] or "-", _f(r["delta_tip_dice"], True),
             _f(r["delta_tip_iou"], True), _num(r["params_m"], 2), _num(r["fps"])] for r in t3]
    lines += _md_table(["Label", "Rung", "Seeds", "Tip Dice", "Tip IoU", "vs", "Step Dice", "Step IoU",
                        "Params (M)", "FPS"], body)
    missing = [lab for lab in ABLATION_LADDER if lab not in {r["label"] for r in t3}]
    if missing:
        lines += ["Not run yet: " + ", ".join(missing) + ".", ""]
    return "\n".join(lines)


def statistics_md(stats: Sequence[Mapping[str, Any]], spreads: Sequence[Mapping[str, Any]],
                  empty: Sequence[Mapping[str, Any]], made_by: str, metric: str = "tip_dice",
                  n_boot: int = 10000, seed: int = 0) -> str:
    """The statistics page: over procedures (the headline) and the paired image bootstrap, pooled and per
    procedure; seed spread; empty tip masks."""
    anchors = list(dict.fromkeys(s["ours"] for s in stats)) or [OURS]
    lines = _md_head(made_by, f"Statistics: {', '.join(anchors)} against every other label ({metric})")
    lines += [
        ("**Over procedures** (the headline interval): Δ = the mean over the held-out procedures of each "
        "procedure's mean paired difference (ours - other) x100; t CI = its t interval with df = procedures - 1; "
        f"procedure bootstrap = the percentiles of B = {n_boot} resampled means of the procedures' differences "
        "(procedures drawn with replacement); Ahead = procedures where ours scores higher. With five procedures both "
        "are wide, and the bootstrap, which cannot see beyond the five differences, is the narrower."),
        "",
        (f"**Over images** (secondary): paired percentile bootstrap, B = {n_boot} resamples (numpy seed {seed}) of the "
        "paired test images, CI = the percentiles of the resampled means, P(Δ*>0) = the share of resampled means above "
        "0. Pairing: by (seed, procedure, frame) when both labels have the same seeds, else by (procedure, frame) after "
        "averaging each label over its seeds. **Caveat**: frames of one procedure are correlated, so this CI is "
        "optimistic for new procedures, and the per-procedure CIs ignore training variance (set them beside the seed "
        "spread, max - min of the per-seed means)."),
        "",
        "## Pooled over procedures",
        "",
    ]
    pooled = [s for s in stats if s["fold"] == "all"]
    if not pooled:
        lines += [NO_RUNS, ""]
    else:
        level = _level(pooled)
        body = [[s["ours"], s["theirs"], s.get("folds", "-"), _f(s.get("fold_mean_diff"), True), _tci(s, "fold_t"),
                 _tci(s, "proc_boot"), f"{s['folds_ahead']} / {s['folds']}" if "folds" in s else "-",
                 s["n"], _f(s["mean_ours"]), _f(s["mean_theirs"]), _f(s["mean_diff"], True), _ci(s),
                 _num(s["share_positive"], 3), _f(s["seed_spread_ours"]), _f(s["seed_spread_theirs"]),
                 s["pairing"], f"{s['unpaired_ours']} / {s['unpaired_theirs']}"] for s in pooled]
        lines += _md_table(["Ours", "Other", "Procedures", "Δ (procedures)", f"{level} t CI", "Procedure bootstrap",
                            "Ahead", "Pairs", "Ours (images)", "Other (images)", "Δ (images)", f"{level} CI (images)",
                            "P(Δ*>0)", "Seed spread ours", "Seed spread other", "Pairing", "Unpaired (ours / other)"],
                           body)
        lines += ["## Per held-out procedure", "",
                  "Paired image bootstrap within each procedure: it ignores training variance.", ""]
        body = [[s["ours"], s["theirs"], s["fold"], s["n"], _f(s["mean_ours"]), _f(s["mean_theirs"]),
                 _f(s["mean_diff"], True), _ci(s), _num(s["share_positive"], 3)]
                for s in stats if s["fold"] != "all"]
        lines += _md_table(["Ours", "Other", "Procedure", "Pairs", "Ours (mean)", "Other (mean)", "Δ", f"{level} CI",
                            "P(Δ*>0)"], body)
    lines += ["## Seed spread", ""]
    if not spreads:
        lines += ["No label with >= 2 seeds yet.", ""]
    else:
        body = [[s["label"], s["n_seeds"], ", ".join(f"{k}: {100 * v:.1f}" for k, v in s["per_seed"].items()),
                 _f(pct(s["mean"])), _f(pct(s["std"])), _f(pct(s["spread"]))] for s in spreads]
        lines += _md_table(["Label", "Seeds", "Mean per seed", "Mean", "Std", "Spread (max - min)"], body)
    lines += ["## Empty tip masks", "",
              ("Share of test images (all seeds) where neither the label nor the prediction has a tip; they "
              "score 1 by convention and lift the tip means."), ""]
    if not empty:
        lines += [NO_RUNS, ""]
    else:
        body = [[e["label"], e["images"], e["tip_empty"], f"{100 * e['share']:.1f}%",
                 ", ".join(f"{f}: {100 * v:.1f}%" for f, v in e["per_fold"].items())] for e in empty]
        lines += _md_table(["Label", "Images", "Both empty", "Share", "Per procedure"], body)
    return "\n".join(lines)


def _ci(s: Mapping[str, Any]) -> str:
    if s["ci_low"] is None:
        return "-"
    return f"[{s['ci_low']:+.1f}, {s['ci_high']:+.1f}]"


def _tci(s: Mapping[str, Any], key: str) -> str:
    low, high = s.get(f"{key}_low"), s.get(f"{key}_high")
    return "-" if low is None else f"[{low:+.1f}, {high:+.1f}]"


def _level(stats: Sequence[Mapping[str, Any]]) -> str:
    return f"{100 * stats[0]['ci']:g}%" if stats else "95%"


def robustness_table(points: Sequence[Mapping[str, Any]], flat_labels: Collection[str] = frozenset(),
                     made_by: str | None = None, versus: Sequence[Mapping[str, Any]] = ()) -> str:
    """Markdown: tip Dice x100 per label (rows) and kinematics-error scale (columns), "[low, high]" CI
    when given. A ``flat_labels`` label measured at one scale only shows that value in every column. With
    ``versus`` (:func:`tipseg.engine.robustness.versus_image_only` rows) a second table: each label against the best
    image-only method, over procedures."""
    check_robustness_points(points)
    lines = [f"<!-- made by: {one_line(made_by)} -->", ""] if made_by else []
    lines += ["# Robustness to kinematics errors (tip Dice x100)", ""]
    if not points:
        return "\n".join([*lines, NO_RUNS, ""])
    labels = list(dict.fromkeys(p["label"] for p in points))
    scales = sorted({float(p["scale"]) for p in points})
    body = []
    for label in labels:
        pts = {float(p["scale"]): p for p in points if p["label"] == label}
        flat = label in flat_labels
        cells = []
        for s in scales:
            p = pts.get(s) or (next(iter(pts.values())) if flat and len(pts) == 1 else None)
            if p is None:
                cells.append("-")
                continue
            cell = f"{100 * float(p['tip_dice']):.1f}"
            if p.get("tip_dice_ci_low") is not None and p.get("tip_dice_ci_high") is not None:
                cell += f" [{100 * float(p['tip_dice_ci_low']):.1f}, {100 * float(p['tip_dice_ci_high']):.1f}]"
            cells.append(cell)
        body.append([f"{label} (image only)" if flat else label, *cells])
    lines += _md_table(["Label", *[scale_name(s) for s in scales]], body)
    if any(lab in flat_labels for lab in labels):
        lines += ["Image-only labels do not use kinematics: their value does not depend on the scale.", ""]
    if versus:
        names = ", ".join(sorted({v["versus"] for v in versus}))
        lines += [f"## Against the best image-only method ({names}), over procedures", "",
                  ("Δ = the mean over the held-out procedures of (label - image-only) tip Dice x100, [t interval over "
                   "the procedures, df = procedures - 1], and the procedures where the label is ahead."), ""]
        body = []
        for label in dict.fromkeys(v["label"] for v in versus):
            by = {float(v["scale"]): v for v in versus if v["label"] == label}
            cells = []
            for sc in scales:
                v = by.get(sc)
                if v is None:
                    cells.append("-")
                    continue
                ci = "" if v["t_low"] is None else f" [{100 * v['t_low']:+.1f}, {100 * v['t_high']:+.1f}]"
                cells.append(f"{100 * v['mean_diff']:+.1f}{ci}, {v['ahead']}/{v['folds']}")
            body.append([label, *cells])
        lines += _md_table(["Label", *[scale_name(sc) for sc in scales]], body)
    return "\n".join(lines)
