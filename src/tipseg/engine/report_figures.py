"""Figures of the cross-validation report, drawn with matplotlib (no pyplot) and returned as PNG bytes.

Box plots per held-out procedure, learning curves, robustness to kinematics errors and a grid of
qualitative examples; a label keeps its colour in every figure (:func:`label_colours`). Each PNG carries
its "made by" note in the ``Description`` text field; :mod:`tipseg.engine.report` writes the files.
"""

from __future__ import annotations

import io
import textwrap
from collections.abc import Collection, Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from tipseg.engine.report_tables import check_robustness_points, group, main_labels
from tipseg.engine.report_text import NO_RUNS, one_line, scale_name
from tipseg.engine.statistics import Row
from tipseg.models.registry import KNOWN_LABELS

DPI = 150
#: fixed colours (matplotlib tab10, then tab20's lighter ones) so a label keeps its colour in every figure
_PALETTE = ("#d62728", "#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd",
            "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf",
            "#ff9896", "#aec7e8", "#ffbb78", "#98df8a", "#c5b0d5",
            "#c49c94", "#f7b6d2", "#c7c7c7", "#dbdb8d", "#9edae5")
_KNOWN = KNOWN_LABELS  # the registry's labels, in its order: each keeps its colour

_STYLE = {"font.size": 11, "axes.titlesize": 12, "axes.labelsize": 12, "xtick.labelsize": 10,
          "ytick.labelsize": 10, "legend.fontsize": 10, "axes.spines.top": False, "axes.spines.right": False}


def label_colours(labels: Iterable[str]) -> dict[str, str]:
    """A colour per label, fixed for the known labels so a label looks the same in every figure."""
    labels = list(dict.fromkeys(labels))
    free = [c for c in _PALETTE if c not in {_PALETTE[_KNOWN.index(lab) % len(_PALETTE)] for lab in labels if lab in _KNOWN}]
    out, k = {}, 0
    for lab in labels:
        if lab in _KNOWN:
            out[lab] = _PALETTE[_KNOWN.index(lab) % len(_PALETTE)]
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


def _png(fig, made_by: str | None, tight: bool = True) -> bytes:
    """``fig`` as PNG bytes at :data:`DPI`, ``made_by`` in its Description text field."""
    meta = {"Description": one_line(made_by)} if made_by else {}
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, metadata=meta, bbox_inches="tight" if tight else None,
                pad_inches=0.05)
    return buf.getvalue()


def learning_curves_png(curves: Mapping[str, Sequence[Sequence[Mapping[str, Any]]]],
                        made_by: str | None = None) -> bytes:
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
        return _png(fig, made_by)


def boxplot_png(rows: Sequence[Row], metric: str = "tip_dice", made_by: str | None = None,
                labels: Sequence[str] | None = None, pooled: bool = True) -> bytes:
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
    for (label, fold), fr in group([r for r in rows if r["label"] in labels], "label", "fold").items():
        per_frame = group(fr, "frame_id")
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
        return _png(fig, made_by)


def robustness_png(points: Sequence[Mapping[str, Any]], flat_labels: Collection[str] = frozenset(),
                   made_by: str | None = None) -> bytes:
    """Tip Dice x100 against the kinematics-error scale (x0, x0.5, x1, x2, x4), a line per label.

    ``points``: ``{"label", "scale", "tip_dice", "tip_dice_ci_low"?, "tip_dice_ci_high"?}`` with scores
    in [0, 1]; CIs are drawn as error bars. Labels in ``flat_labels`` (image-only methods) are drawn as
    horizontal dashed lines at the mean of their points (a band for their CI if given). The scales sit
    at equal spacing.
    """
    from matplotlib import rc_context

    check_robustness_points(points)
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
        ax.set_xticks(range(len(scales)), [scale_name(s) for s in scales])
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
        return _png(fig, made_by)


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


def qualitative_grid_png(rows_of_cells: Sequence[Sequence[np.ndarray | None]], col_titles: Sequence[str],
                         row_titles: Sequence[str], cell_width: int = 240, made_by: str | None = None) -> bytes:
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
        return _png(fig, made_by, tight=False)
