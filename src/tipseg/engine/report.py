"""Tables and figures of the cross-validation runner: per-image result rows in, files out.

Input rows are those of :mod:`tipseg.engine.statistics` (one per run and test frame, scores in
[0, 1]); ``info`` is ``{label: {"params_m", "fps", "method"}}``. Our method is label ``vkgl``;
baselines are labels of another method, ablations the other labels of method ``vkgl``. Tables show
scores x100 with one decimal (csv and json keep 4 decimals).

Means (S: the seeds of a label, F: the held-out procedures, I_{s,f}: the test images of seed s in
fold f, x_i: an image's score)::

    pooled (tables 1 and 3)     m = (1/|S|) sum_s  [ sum_f sum_{i in I_{s,f}} x_i / sum_f |I_{s,f}| ]
    per procedure (table 2)     m_f = (1/|S|) sum_s  [ (1/|I_{s,f}|) sum_{i in I_{s,f}} x_i ]
    mean of procedures (table 2 "mean" row, as in the paper)   M = (1/|F|) sum_f m_f
    std over seeds              sample std (ddof = 1) of the per-seed pooled means, when |S| >= 2

The pooled mean weights procedures by their number of test images, the mean of procedures weights
them equally; the two differ when procedures have different sizes (table 2 gives both).

Every file written carries a one-line "made by" note from the caller (the command and run ids): the
first line of each md file (an HTML comment), a ``made_by`` key of each json file, and the PNG's
``Description`` text field. A csv file stays pure; its note is the first line of the md file of the same
stem (``table1.csv`` -> ``table1.md``).
"""

from __future__ import annotations

import csv
import io
import json
import textwrap
from collections import defaultdict
from collections.abc import Collection, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tipseg.atomic import write_bytes_atomic, write_text_atomic
from tipseg.engine.statistics import (
    ABLATION_LADDER,
    Row,
    compare,
    label_method,
    ordered_labels,
    seed_spread,
)

OURS = "vkgl"
NO_RUNS = "No runs yet."
DPI = 150
#: fixed colours (matplotlib tab10) so a label keeps its colour in every figure
_PALETTE = ("#d62728", "#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd",
            "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf")
_KNOWN = ("vkgl", "unet", "deeplabv3", "swin", "colleoni",
          "vkgl[vis]", "vkgl[vis+gcn]", "vkgl[vis+kin]", "vkgl[vis+kin+gcn]", "vkgl[full+batchneg]")
_PARTS = ("wrist_dice", "base_dice", "instrument_dice")

Info = Mapping[str, Mapping[str, Any]]


# ---------------------------------------------------------------------------------------------------
# Aggregation
# ---------------------------------------------------------------------------------------------------
def _pct(x: float | None) -> float | None:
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


def _group(rows: Iterable[Row], *keys: str) -> dict[Any, list[Row]]:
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


# ---------------------------------------------------------------------------------------------------
# Tables
# ---------------------------------------------------------------------------------------------------
def table1(rows: Sequence[Row], info: Info | None = None) -> list[dict[str, Any]]:
    """Main comparison: per label (``vkgl`` and the baselines), pooled means x100 (module docstring).

    Keys: ``label``, ``method``, ``seeds``, ``folds``, ``images`` (distinct test frames), ``tip_dice``,
    ``tip_dice_std`` and ``tip_iou``, ``tip_iou_std`` (std over seeds, None below 2 seeds),
    ``wrist_dice``, ``base_dice``, ``instrument_dice``, ``fps``, ``params_m``. ``vkgl`` first.
    """
    by_label = _group(rows, "label")
    methods = _methods(rows, info)
    out = []
    for label in main_labels(rows, info):
        lr = by_label[label]
        dice, dice_std, n_seeds = _seed_aggregate(lr, "tip_dice")
        iou, iou_std, _ = _seed_aggregate(lr, "tip_iou")
        row = {"label": label, "method": methods[label], "seeds": n_seeds,
               "folds": len({r["fold"] for r in lr}), "images": _images(lr),
               "tip_dice": _pct(dice), "tip_dice_std": _pct(dice_std),
               "tip_iou": _pct(iou), "tip_iou_std": _pct(iou_std)}
        for part in _PARTS:
            row[part] = _pct(_seed_aggregate(lr, part)[0])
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
    by = _group(rows, "label", "fold")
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
                             "images": _images(fr), "tip_dice": _pct(dice), "tip_iou": _pct(iou)})
        out.extend(per_fold)
        lr = [r for r in rows if r["label"] == label]
        seeds = len({r["seed"] for r in lr})
        out.append({"fold": "mean", "label": label, "seeds": seeds, "folds": len(per_fold),
                    "images": _images(lr),
                    "tip_dice": float(np.mean([p["tip_dice"] for p in per_fold])),
                    "tip_iou": float(np.mean([p["tip_iou"] for p in per_fold]))})
        out.append({"fold": "pooled", "label": label, "seeds": seeds, "folds": len(per_fold),
                    "images": _images(lr), "tip_dice": _pct(_seed_aggregate(lr, "tip_dice")[0]),
                    "tip_iou": _pct(_seed_aggregate(lr, "tip_iou")[0])})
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
    by_label = _group([r for r in rows if r["fold"] in common], "label")  # every row on the same folds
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
               "tip_dice": _pct(dice), "tip_dice_std": _pct(dice_std),
               "tip_iou": _pct(iou), "tip_iou_std": _pct(iou_std), "vs": vs,
               "delta_tip_dice": None if vs is None else _pct(dice) - values[vs]["tip_dice"],
               "delta_tip_iou": None if vs is None else _pct(iou) - values[vs]["tip_iou"],
               "params_m": _info(info, label, "params_m"), "fps": _info(info, label, "fps")}
        values[label] = row
        out.append(row)
    return out


def empty_share(rows: Sequence[Row]) -> list[dict[str, Any]]:
    """Per label: the share of test images (all seeds) with ``tip_empty`` (no tip in label nor in
    prediction, scored 1 by convention), overall and per fold. Keys: ``label``, ``images`` (rows),
    ``tip_empty`` (count), ``share``, ``per_fold`` (``{fold: share}``)."""
    by = _group(rows, "label")
    out = []
    for label in ordered_labels(rows, OURS):
        lr = by[label]
        per_fold = {f: float(np.mean([bool(r["tip_empty"]) for r in fr]))
                    for f, fr in sorted(_group(lr, "fold").items())}
        n_empty = sum(bool(r["tip_empty"]) for r in lr)
        out.append({"label": label, "images": len(lr), "tip_empty": n_empty,
                    "share": n_empty / len(lr), "per_fold": per_fold})
    return out


def statistics_rows(rows: Sequence[Row], metric: str = "tip_dice", n_boot: int = 10000,
                    seed: int = 0) -> list[dict[str, Any]]:
    """:func:`~tipseg.engine.statistics.compare` rows in percent, each with the seed spread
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
    for c in compare(rows, OURS, metric, n_boot=n_boot, seed=seed):
        row = dict(c)
        for k in ("mean_ours", "mean_theirs", "mean_diff", "ci_low", "ci_high", "boot_std"):
            row[k] = _pct(row[k])
        f = row["fold"]
        row["seed_spread_ours"] = _pct(spread_cache[f].get(row["ours"]))
        row["seed_spread_theirs"] = _pct(spread_cache[f].get(row["theirs"]))
        row["empty_share_ours"] = empty_cache[f].get(row["ours"])
        row["empty_share_theirs"] = empty_cache[f].get(row["theirs"])
        out.append(row)
    return out


# ---------------------------------------------------------------------------------------------------
# Markdown
# ---------------------------------------------------------------------------------------------------
def _one_line(made_by: str) -> str:
    return " ".join(str(made_by).split()).replace("-->", "-- >")


def _md_head(made_by: str, title: str) -> list[str]:
    return [f"<!-- made by: {_one_line(made_by)} -->", "", f"# {title}", ""]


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
    lines = _md_head(made_by, f"Statistics: {OURS} against every other label ({metric})")
    lines += [
        (f"Paired percentile bootstrap over images: B = {n_boot} resamples (numpy seed {seed}) of the "
        f"paired test images, Δ = mean({OURS} - other) x100, CI = the percentiles of the resampled means, "
        "P(Δ*>0) = the share of resampled means above 0. Pairing: by (seed, procedure, frame) when both "
        "labels have the same seeds, else by (procedure, frame) after averaging each label over its seeds. "
        "**Caveat**: frames of one procedure are correlated, so the pooled CI is optimistic for new "
        "procedures; the per-procedure table shows whether the margin holds in every held-out procedure. "
        "Set the margins against the seed spread (max - min of the per-seed means)."),
        "",
        "## Pooled over procedures",
        "",
    ]
    pooled = [s for s in stats if s["fold"] == "all"]
    if not pooled:
        lines += [NO_RUNS, ""]
    else:
        body = [[s["theirs"], s["n"], _f(s["mean_ours"]), _f(s["mean_theirs"]), _f(s["mean_diff"], True),
                 _ci(s), _num(s["share_positive"], 3), _f(s["seed_spread_ours"]), _f(s["seed_spread_theirs"]),
                 s["pairing"], f"{s['unpaired_ours']} / {s['unpaired_theirs']}"] for s in pooled]
        lines += _md_table(["Other", "Pairs", OURS, "Other", "Δ", f"{_level(pooled)} CI", "P(Δ*>0)",
                            f"Seed spread {OURS}", "Seed spread other", "Pairing", "Unpaired (ours / other)"],
                           body)
        lines += ["## Per held-out procedure", ""]
        body = [[s["theirs"], s["fold"], s["n"], _f(s["mean_ours"]), _f(s["mean_theirs"]),
                 _f(s["mean_diff"], True), _ci(s), _num(s["share_positive"], 3)]
                for s in stats if s["fold"] != "all"]
        lines += _md_table(["Other", "Procedure", "Pairs", OURS, "Other", "Δ", f"{_level(pooled)} CI",
                            "P(Δ*>0)"], body)
    lines += ["## Seed spread", ""]
    if not spreads:
        lines += ["No label with >= 2 seeds yet.", ""]
    else:
        body = [[s["label"], s["n_seeds"], ", ".join(f"{k}: {100 * v:.1f}" for k, v in s["per_seed"].items()),
                 _f(_pct(s["mean"])), _f(_pct(s["std"])), _f(_pct(s["spread"]))] for s in spreads]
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


def _level(stats: Sequence[Mapping[str, Any]]) -> str:
    return f"{100 * stats[0]['ci']:g}%" if stats else "95%"


# ---------------------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------------------
def _clean(obj: Any) -> Any:
    """json-ready: floats to 4 decimals, numpy scalars to Python, dict keys to str."""
    if isinstance(obj, Mapping):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, (np.integer, np.bool_)):
        return obj.item()
    if isinstance(obj, (float, np.floating)):
        return round(float(obj), 4)
    return obj


def _write_text(path: Path, text: str) -> Path:
    """Write via a unique temporary name and rename, so a reader never sees half a file (and two writers
    never share a temporary file)."""
    return write_text_atomic(path, text)


def _csv_text(rows: Sequence[Mapping[str, Any]]) -> str:
    if not rows:
        return ""
    fields = list(dict.fromkeys(k for r in rows for k in r))
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: ("" if v is None else v) for k, v in _clean(r).items()})
    return buf.getvalue()


def _json_text(made_by: str, name: str, body: Mapping[str, Any]) -> str:
    obj = {"made_by": _one_line(made_by), "table": name,
           "units": "scores x100 (percent); shares as fractions", **body}
    return json.dumps(_clean(obj), indent=2) + "\n"


def write_tables(rows: Sequence[Row], info: Info | None, out_dir: str | Path, made_by: str, *,
                 metric: str = "tip_dice", n_boot: int = 10000, seed: int = 0) -> list[Path]:
    """Write tables 1-3 and the statistics to ``out_dir``, each as ``.md``, ``.csv`` and ``.json``.

    Files: ``table1``, ``table2``, ``table3``, ``statistics`` (``.md``, ``.csv``, ``.json`` each). The
    json files hold ``made_by`` and the rows (``statistics.json``: ``comparisons``, ``seed_spread`` and
    ``empty_share``; ``statistics.csv``: the comparisons of :func:`statistics_rows`). A table without
    runs says "No runs yet." in md, has no rows in json and an empty csv. Returns the paths.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = list(rows)
    t1, t2, t3 = table1(rows, info), table2(rows), table3(rows, info)
    stats = statistics_rows(rows, metric, n_boot=n_boot, seed=seed)
    spreads, empty = seed_spread(rows, metric), empty_share(rows)
    written = []
    for name, table, md in (("table1", t1, table1_md(t1, made_by)), ("table2", t2, table2_md(t2, made_by)),
                            ("table3", t3, table3_md(t3, made_by))):
        written.append(_write_text(out / f"{name}.md", md))
        written.append(_write_text(out / f"{name}.csv", _csv_text(table)))
        written.append(_write_text(out / f"{name}.json", _json_text(made_by, name, {"rows": table})))
    written.append(_write_text(out / "statistics.md",
                               statistics_md(stats, spreads, empty, made_by, metric, n_boot, seed)))
    written.append(_write_text(out / "statistics.csv", _csv_text(stats)))
    body = {"metric": metric, "n_boot": n_boot, "seed": seed, "comparisons": stats,
            "seed_spread": [{**s, "mean": _pct(s["mean"]), "std": _pct(s["std"]), "spread": _pct(s["spread"]),
                             "per_seed": {k: _pct(v) for k, v in s["per_seed"].items()}} for s in spreads],
            "empty_share": empty}
    written.append(_write_text(out / "statistics.json", _json_text(made_by, "statistics", body)))
    return written


# ---------------------------------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------------------------------
_STYLE = {"font.size": 11, "axes.titlesize": 12, "axes.labelsize": 12, "xtick.labelsize": 10,
          "ytick.labelsize": 10, "legend.fontsize": 10, "axes.spines.top": False, "axes.spines.right": False}


def label_colours(labels: Iterable[str]) -> dict[str, str]:
    """A colour per label, fixed for the known labels so a label looks the same in every figure."""
    labels = list(dict.fromkeys(labels))
    free = [c for c in _PALETTE if c not in {_PALETTE[_KNOWN.index(lab)] for lab in labels if lab in _KNOWN}]
    out, k = {}, 0
    for lab in labels:
        if lab in _KNOWN:
            out[lab] = _PALETTE[_KNOWN.index(lab)]
        else:
            out[lab] = (free or list(_PALETTE))[k % len(free or _PALETTE)]
            k += 1
    return out


def _metric_name(metric: str) -> str:
    part, _, kind = metric.partition("_")
    return f"{part.capitalize()} {'IoU' if kind == 'iou' else kind.capitalize()} (%)"


def _figure(width_in: float, height_in: float):
    from matplotlib.figure import Figure  # no pyplot: no global state, no backend choice needed

    return Figure(figsize=(width_in, height_in), dpi=DPI)


def _save(fig, path: str | Path, made_by: str | None, tight: bool = True) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"Description": _one_line(made_by)} if made_by else {}
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, metadata=meta, bbox_inches="tight" if tight else None,
                pad_inches=0.05)
    return write_bytes_atomic(path, buf.getvalue())


def learning_curves(curves: Mapping[str, Sequence[Sequence[Mapping[str, Any]]]], path: str | Path,
                    made_by: str | None = None) -> Path:
    """Validation tip Dice x100 (left) and training loss (right) per epoch: a thin line per fold and seed,
    a thick line for their mean over the runs that reached that epoch, one colour per label. Shows
    whether training reached a plateau (the validation frames are the training procedures' last ones)."""
    from matplotlib import rc_context

    colours = label_colours(curves)
    with rc_context(_STYLE):
        fig = _figure(10.0, 3.8)
        axes = fig.subplots(1, 2)
        for label, runs in curves.items():
            for ax, key, scale in ((axes[0], "val_tip_dice", 100.0), (axes[1], "train_loss", 1.0)):
                series = [np.array([float(r[key]) * scale for r in run if r.get(key) not in (None, "")]) for run in runs]
                series = [v for v in series if len(v)]
                for v in series:
                    ax.plot(np.arange(len(v)), v, color=colours[label], alpha=0.25, linewidth=0.8)
                if series:
                    n = max(len(v) for v in series)
                    mean = [np.mean([v[e] for v in series if len(v) > e]) for e in range(n)]
                    ax.plot(np.arange(n), mean, color=colours[label], linewidth=2.0, label=f"{label} ({len(series)} runs)")
        axes[0].set(xlabel="epoch", ylabel="validation tip Dice x100", title="validation (training procedures' last frames)")
        axes[1].set(xlabel="epoch", ylabel="training loss", title="training loss (its terms differ by method)")
        axes[0].legend(fontsize=8, loc="lower right")
        return _save(fig, path, made_by)


def boxplot(rows: Sequence[Row], path: str | Path, metric: str = "tip_dice", made_by: str | None = None,
            labels: Sequence[str] | None = None, pooled: bool = True) -> Path:
    """Box plots of ``metric`` x100 per held-out procedure (x groups) and label (colours, legend).

    One value per test frame: the label's score averaged over its seeds. Boxes: quartiles, whiskers
    1.5 IQR, a diamond at the mean. ``labels`` defaults to ``vkgl`` and the baselines; ``pooled`` adds
    an "all" group over every procedure. The PNG (150 dpi) carries ``made_by`` in its Description.
    """
    from matplotlib import rc_context
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    labels = main_labels(rows) if labels is None else [lab for lab in labels if any(r["label"] == lab
                                                                                      for r in rows)]
    folds = sorted({r["fold"] for r in rows if r["label"] in labels})
    groups = folds + (["all"] if pooled and len(folds) > 1 else [])
    values: dict[tuple[str, str], list[float]] = {}
    for (label, fold), fr in _group([r for r in rows if r["label"] in labels], "label", "fold").items():
        per_frame = _group(fr, "frame_id")
        values[(label, fold)] = [100 * float(np.mean([r[metric] for r in v])) for _, v in sorted(per_frame.items())]
    if "all" in groups:
        for label in labels:
            values[(label, "all")] = [v for f in folds for v in values.get((label, f), [])]
    colours = label_colours(labels)
    with rc_context(_STYLE):
        n_l, n_g = max(len(labels), 1), max(len(groups), 1)
        fig = _figure(max(6.5, 1.2 + n_g * (0.45 * n_l + 0.5)), 4.3)
        ax = fig.add_subplot()
        width = 0.8 / n_l
        for j, label in enumerate(labels):
            for g, fold in enumerate(groups):
                v = values.get((label, fold))
                if not v:
                    continue
                ax.boxplot([v], positions=[g + (j - (n_l - 1) / 2) * width], widths=width * 0.8,
                           patch_artist=True, showmeans=True, manage_ticks=False,
                           boxprops={"facecolor": colours[label], "alpha": 0.85, "edgecolor": "black"},
                           medianprops={"color": "black", "linewidth": 1.4},
                           meanprops={"marker": "D", "markerfacecolor": "white", "markeredgecolor": "black",
                                      "markersize": 5},
                           flierprops={"marker": "o", "markersize": 2.5, "markerfacecolor": colours[label],
                                       "markeredgecolor": "none", "alpha": 0.6},
                           whiskerprops={"color": "black"}, capprops={"color": "black"})
        if "all" in groups:
            ax.axvline(len(folds) - 0.5, color="0.6", ls=":", lw=1)
        if not groups:
            ax.text(0.5, 0.5, NO_RUNS, ha="center", va="center", transform=ax.transAxes)
        images = {f: len({r["frame_id"] for r in rows if r["fold"] == f and r["label"] in labels}) for f in folds}
        images["all"] = sum(images.values())
        names = [textwrap.fill(str(g).replace("_", " "), 16) for g in groups]  # long procedure names wrap
        ax.set_xticks(range(len(groups)), [f"{n}\n(n={images[g]})" for n, g in zip(names, groups)])
        ax.set_xlim(-0.6, len(groups) - 0.4)
        ax.set_ylim(-2, 102)
        ax.set_yticks(range(0, 101, 20))
        ax.set_ylabel(_metric_name(metric))
        ax.set_xlabel("Held-out procedure")
        ax.grid(axis="y", alpha=0.3)
        ax.set_axisbelow(True)
        handles = [Patch(facecolor=colours[lab], edgecolor="black", label=lab) for lab in labels]
        handles.append(Line2D([], [], marker="D", color="none", markerfacecolor="white",
                              markeredgecolor="black", label="mean"))
        ax.legend(handles=handles, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=min(len(handles), 6),
                  frameon=False)
        return _save(fig, path, made_by)


def _check_points(points: Sequence[Mapping[str, Any]]) -> None:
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


def _scale_name(s: float) -> str:
    return f"×{float(s):g}"


def robustness_plot(points: Sequence[Mapping[str, Any]], path: str | Path,
                    flat_labels: Collection[str] = frozenset(), made_by: str | None = None) -> Path:
    """Tip Dice x100 against the kinematics-error scale (x0, x0.5, x1, x2, x4), a line per label.

    ``points``: ``{"label", "scale", "tip_dice", "tip_dice_ci_low"?, "tip_dice_ci_high"?}`` with scores
    in [0, 1]; CIs are drawn as error bars. Labels in ``flat_labels`` (image-only methods) are drawn as
    horizontal dashed lines at the mean of their points (a band for their CI if given). The scales sit
    at equal spacing.
    """
    from matplotlib import rc_context

    _check_points(points)
    labels = list(dict.fromkeys(p["label"] for p in points))
    scales = sorted({float(p["scale"]) for p in points if p["label"] not in flat_labels}) or [0.0]
    colours = label_colours(labels)
    with rc_context(_STYLE):
        fig = _figure(6.0, 4.0)
        ax = fig.add_subplot()
        pos = {s: i for i, s in enumerate(scales)}
        for label in labels:
            pts = [p for p in points if p["label"] == label]
            c = colours[label]
            if label in flat_labels:
                v = 100 * float(np.mean([p["tip_dice"] for p in pts]))
                ax.axhline(v, ls="--", lw=1.6, color=c, label=f"{label} (image only)")
                lows = [p["tip_dice_ci_low"] for p in pts if p.get("tip_dice_ci_low") is not None]
                highs = [p["tip_dice_ci_high"] for p in pts if p.get("tip_dice_ci_high") is not None]
                if lows and highs:
                    ax.axhspan(100 * float(np.mean(lows)), 100 * float(np.mean(highs)), color=c, alpha=0.12, lw=0)
                continue
            pts.sort(key=lambda p: float(p["scale"]))
            x = [pos[float(p["scale"])] for p in pts]
            y = np.array([100 * float(p["tip_dice"]) for p in pts])
            has_ci = all(p.get("tip_dice_ci_low") is not None and p.get("tip_dice_ci_high") is not None for p in pts)
            if has_ci:
                lo = np.array([100 * float(p["tip_dice_ci_low"]) for p in pts])
                hi = np.array([100 * float(p["tip_dice_ci_high"]) for p in pts])
                yerr = np.stack([np.clip(y - lo, 0, None), np.clip(hi - y, 0, None)])
                ax.errorbar(x, y, yerr=yerr, marker="o", ms=6, lw=1.8, capsize=3, color=c, label=label)
            else:
                ax.plot(x, y, marker="o", ms=6, lw=1.8, color=c, label=label)
        ax.set_xticks(range(len(scales)), [_scale_name(s) for s in scales])
        ax.set_xlim(-0.3, len(scales) - 0.7)
        lo, hi = ax.get_ylim()
        ax.set_ylim(max(lo, 0.0), min(hi, 100.0))
        ax.set_xlabel("Kinematics error scale")
        ax.set_ylabel("Tip Dice (%)")
        ax.grid(alpha=0.3)
        ax.set_axisbelow(True)
        if labels:
            handles = dict(zip(*reversed(ax.get_legend_handles_labels())))  # label -> handle
            order = [f"{lab} (image only)" if lab in flat_labels else lab for lab in labels]
            ax.legend([handles[k] for k in order], order, frameon=False, loc="best")
        else:
            ax.text(0.5, 0.5, NO_RUNS, ha="center", va="center", transform=ax.transAxes)
        return _save(fig, path, made_by)


def robustness_table(points: Sequence[Mapping[str, Any]], flat_labels: Collection[str] = frozenset(),
                     made_by: str | None = None) -> str:
    """Markdown: tip Dice x100 per label (rows) and kinematics-error scale (columns), "[low, high]" CI
    when given. A ``flat_labels`` label measured at one scale only shows that value in every column."""
    _check_points(points)
    lines = [f"<!-- made by: {_one_line(made_by)} -->", ""] if made_by else []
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
    lines += _md_table(["Label", *[_scale_name(s) for s in scales]], body)
    if any(lab in flat_labels for lab in labels):
        lines += ["Image-only labels do not use kinematics: their value does not depend on the scale.", ""]
    return "\n".join(lines)


def _cell_rgb(cell: np.ndarray | None, width: int) -> np.ndarray | None:
    """An RGB uint8 cell resized to ``width`` (aspect kept); 2-D integer label maps are coloured."""
    if cell is None:
        return None
    a = np.asarray(cell)
    if a.ndim == 2 and np.issubdtype(a.dtype, np.integer):
        from tipseg.render import colour_labels

        a = colour_labels(a)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ValueError(f"grid cells must be (H, W, 3) uint8 RGB or (H, W) label maps; got {a.shape} {a.dtype}")
    h, w = a.shape[:2]
    if w == width:
        return a
    import cv2

    height = max(1, round(h * width / w))
    interp = cv2.INTER_AREA if width < w else cv2.INTER_NEAREST
    return cv2.resize(np.ascontiguousarray(a), (width, height), interpolation=interp)


def qualitative_grid(rows_of_cells: Sequence[Sequence[np.ndarray | None]], path: str | Path,
                     col_titles: Sequence[str], row_titles: Sequence[str], cell_width: int = 240,
                     made_by: str | None = None) -> Path:
    """A grid of images (rows x columns) with column titles on top and row titles on the left, no axes.

    Cells are (H, W, 3) uint8 RGB images, (H, W) integer label maps (coloured with
    :func:`tipseg.render.colour_labels`) or None (left blank); each is resized to ``cell_width`` pixels
    keeping its aspect, and a row is as tall as its tallest cell. Drawn at 150 dpi at about one image
    pixel per figure pixel.
    """
    from matplotlib import rc_context

    n_rows, n_cols = len(rows_of_cells), len(col_titles)
    if n_rows == 0:
        raise ValueError("qualitative_grid needs at least one row")
    if len(row_titles) != n_rows:
        raise ValueError(f"{n_rows} rows but {len(row_titles)} row titles")
    for i, r in enumerate(rows_of_cells):
        if len(r) != n_cols:
            raise ValueError(f"row {i} has {len(r)} cells but there are {n_cols} column titles")
    cells = [[_cell_rgb(c, cell_width) for c in r] for r in rows_of_cells]
    heights = [max((c.shape[0] for c in r if c is not None), default=cell_width * 3 // 4) for r in cells]
    # 10 pt titles at 150 dpi: about 12 px a character, 26 px a line; 9 pt row titles: 11 px, 23 px
    col_text = [textwrap.fill(str(t), max(8, cell_width // 12)) for t in col_titles]
    row_text = [textwrap.fill(str(t), max(8, h // 11)) for t, h in zip(row_titles, heights)]
    top = 8 + 26 * max((t.count("\n") + 1 for t in col_text if t), default=0)
    left = 8 + 23 * max((t.count("\n") + 1 for t in row_text if t), default=0)
    gap = 4  # pixels between cells
    width_px = left + n_cols * cell_width + (n_cols - 1) * gap + 4
    height_px = top + sum(heights) + (n_rows - 1) * gap + 4
    with rc_context({"font.size": 9}):
        fig = _figure(width_px / DPI, height_px / DPI)
        y = height_px - top
        for i, r in enumerate(cells):
            y -= heights[i]
            for j, c in enumerate(r):
                x = left + j * (cell_width + gap)
                ax = fig.add_axes((x / width_px, y / height_px, cell_width / width_px, heights[i] / height_px))
                ax.set_xticks([])
                ax.set_yticks([])
                for spine in ax.spines.values():
                    spine.set_visible(False)
                if c is not None:
                    ax.imshow(c, interpolation="nearest", aspect="auto",
                              extent=(0, cell_width, c.shape[0], 0))
                ax.set_xlim(0, cell_width)
                ax.set_ylim(heights[i], 0)
                if i == 0:
                    ax.set_title(col_text[j], fontsize=10, pad=4)
                if j == 0:
                    ax.set_ylabel(row_text[i], fontsize=9, labelpad=3)
            y -= gap
        return _save(fig, path, made_by, tight=False)
