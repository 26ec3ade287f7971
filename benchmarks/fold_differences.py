"""Per-fold tip Dice at each robustness scale of several `tipseg cv --robustness` runs, and the paired difference
of the first against each other: mean with its t interval over the folds (df = folds - 1) and how many it leads.

    python benchmarks/fold_differences.py NAME=CV_OUT/runs/RUN [NAME=...]

Reads each fold's robustness/scale-S.csv (per-image scores). Used for the development comparisons of issue 20
(docs/model.md).
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np

from tipseg.bench.intervals import t_interval


def fold_means(run: Path) -> dict[float, dict[str, float]]:
    out: dict[float, dict[str, float]] = {}
    for f in sorted(run.glob("*/robustness/scale-*.csv")):
        try:  # scale-S.csv only: not scale-S-closed-loop-<hash>.csv or other rescorings beside it
            scale = float(f.stem.removeprefix("scale-"))
        except ValueError:
            continue
        with f.open() as fh:
            out.setdefault(scale, {})[f.parent.parent.name] = float(np.mean([float(r["tip_dice"]) for r in csv.DictReader(fh)]))
    return out


def main(args: list[str]) -> None:
    runs = dict(a.split("=", 1) for a in args)
    data = {name: fold_means(Path(path)) for name, path in runs.items()}
    first, *others = runs
    for scale in sorted(data[first]):
        folds = sorted(data[first][scale])
        have = [n for n in runs if scale in data[n]]
        print(f"x{scale:g}: " + "  ".join(f"{n} {100 * np.mean([data[n][scale][f] for f in folds]):.1f}" for n in have))
        for f in folds:
            print(f"    {f[:26]:26s} " + " ".join(f"{100 * data[n][scale][f]:5.1f}" for n in have))
        for n in others:
            if scale in data[n]:
                d = [data[first][scale][f] - data[n][scale][f] for f in folds]
                t = t_interval(d)
                ci = "" if t["t_low"] is None else f" [{100 * t['t_low']:+.1f}, {100 * t['t_high']:+.1f}]"
                print(f"    {first} - {n}: {100 * t['mean']:+.1f}{ci}, ahead on {sum(x > 0 for x in d)} of {len(d)}")


if __name__ == "__main__":
    main(sys.argv[1:])
