"""Files of the cross-validation report: tables 1-3 and the statistics (md, csv, json) and the figures (PNG).

This module only writes; the numbers are :mod:`tipseg.engine.report_tables`', the markdown
:mod:`tipseg.engine.report_markdown`'s, the csv/json text :mod:`tipseg.engine.report_csv_json`'s and the
figures :mod:`tipseg.engine.report_figures`'. Their public names are re-exported here, so
``from tipseg.engine.report import table1, boxplot, ...`` keeps working.

Every file written carries a one-line "made by" note from the caller (the command and run ids): the
first line of each md file (an HTML comment), a ``made_by`` key of each json file, and the PNG's
``Description`` text field. A csv file stays pure; its note is the first line of the md file of the same
stem (``table1.csv`` -> ``table1.md``). Files are written through :mod:`tipseg.atomic` (a unique
temporary name, then a rename), so a reader never sees half a file and two writers never collide.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tipseg.atomic import write_bytes_atomic, write_text_atomic
from tipseg.engine.report_csv_json import csv_text, json_text
from tipseg.engine.report_figures import (
    DPI,
    boxplot_png,
    label_colours,
    learning_curves_png,
    qualitative_grid_png,
    robustness_png,
)
from tipseg.engine.report_markdown import (
    robustness_table,
    statistics_md,
    table1_md,
    table2_md,
    table3_md,
)
from tipseg.engine.report_tables import (
    OURS,
    Info,
    empty_share,
    main_labels,
    seed_spread_pct,
    statistics_rows,
    table1,
    table2,
    table3,
)
from tipseg.engine.report_text import NO_RUNS
from tipseg.engine.statistics import Row, seed_spread

__all__ = ["DPI", "NO_RUNS", "OURS", "Info", "boxplot", "empty_share", "label_colours", "learning_curves",
           "main_labels", "qualitative_grid", "robustness_plot", "robustness_table", "statistics_md",
           "statistics_rows", "table1", "table1_md", "table2", "table2_md", "table3", "table3_md", "write_tables"]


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
        written.append(write_text_atomic(out / f"{name}.md", md))
        written.append(write_text_atomic(out / f"{name}.csv", csv_text(table)))
        written.append(write_text_atomic(out / f"{name}.json", json_text(made_by, name, {"rows": table})))
    written.append(write_text_atomic(out / "statistics.md",
                                     statistics_md(stats, spreads, empty, made_by, metric, n_boot, seed)))
    # the csv has a row per procedure already: the pooled rows' per-procedure dict stays in the json
    written.append(write_text_atomic(out / "statistics.csv",
                                     csv_text([{k: v for k, v in r.items() if k != "fold_diffs"} for r in stats])))
    body = {"metric": metric, "n_boot": n_boot, "seed": seed, "comparisons": stats,
            "seed_spread": seed_spread_pct(spreads), "empty_share": empty}
    written.append(write_text_atomic(out / "statistics.json", json_text(made_by, "statistics", body)))
    return written


def _write_png(path: str | Path, png: bytes) -> Path:
    """Write ``png`` to ``path`` (its folder made if needed); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_bytes_atomic(path, png)


def learning_curves(curves: Mapping[str, Sequence[Sequence[Mapping[str, Any]]]], path: str | Path,
                    made_by: str | None = None) -> Path:
    """Write :func:`~tipseg.engine.report_figures.learning_curves_png` (validation tip Dice and training
    loss per epoch, a line per fold and seed) to ``path``."""
    return _write_png(path, learning_curves_png(curves, made_by))


def boxplot(rows: Sequence[Row], path: str | Path, metric: str = "tip_dice", made_by: str | None = None,
            labels: Sequence[str] | None = None, pooled: bool = True) -> Path:
    """Write :func:`~tipseg.engine.report_figures.boxplot_png` (``metric`` x100 per held-out procedure and
    label) to ``path``."""
    return _write_png(path, boxplot_png(rows, metric, made_by, labels, pooled))


def robustness_plot(points: Sequence[Mapping[str, Any]], path: str | Path,
                    flat_labels: Collection[str] = frozenset(), made_by: str | None = None) -> Path:
    """Write :func:`~tipseg.engine.report_figures.robustness_png` (tip Dice x100 against the
    kinematics-error scale, a line per label) to ``path``."""
    return _write_png(path, robustness_png(points, flat_labels, made_by))


def qualitative_grid(rows_of_cells: Sequence[Sequence[np.ndarray | None]], path: str | Path,
                     col_titles: Sequence[str], row_titles: Sequence[str], cell_width: int = 240,
                     made_by: str | None = None) -> Path:
    """Write :func:`~tipseg.engine.report_figures.qualitative_grid_png` (a grid of images with column and
    row titles) to ``path``."""
    return _write_png(path, qualitative_grid_png(rows_of_cells, col_titles, row_titles, cell_width, made_by))
