"""How near its plateau each (method, fold) of a cv results folder trained: the validation tip Dice
(frames of the training procedures, scored each epoch; ``curves.csv``) averaged over the last five epochs,
against the five epochs ten before them. Writes ``plateau.md`` into the folder.

    .venv/bin/python benchmarks/curves_plateau.py docs/results/cv-small-40
"""

import argparse
import csv
from pathlib import Path

import numpy as np

p = argparse.ArgumentParser()
p.add_argument("folder")
p.add_argument("--window", type=int, default=5, help="epochs averaged at each end (default 5)")
args = p.parse_args()
root, w = Path(args.folder), args.window
lines = [f"<!-- made by: .venv/bin/python benchmarks/curves_plateau.py {args.folder} -->", "",
         "# How near the plateau: validation tip Dice x100 over the last epochs", "",
         (f"Mean validation tip Dice of the last {w} epochs, of the {w} epochs ten before them, the gain between the "
         "two (points per ten epochs), and the epoch of the best validation score (the checkpoint scored)."), "",
         f"| method | held-out procedure | epochs | last {w} | ten epochs before | gain | best epoch |",
         "|---|---|---|---|---|---|---|"]
gains = {}
for f in sorted(root.glob("runs/*/*/curves.csv")):
    with f.open() as fh:
        v = np.array([float(r["val_tip_dice"]) for r in csv.DictReader(fh) if r.get("val_tip_dice")])
    if len(v) < 10 + w:
        continue
    method = f.parent.parent.name.split("-seed")[0]
    last, before = v[-w:].mean(), v[-10 - w:-10].mean()
    gains.setdefault(method, []).append(100 * (last - before))
    lines.append(f"| {method} | {f.parent.name} | {len(v)} | {100 * last:.1f} | {100 * before:.1f} | "
                 f"{100 * (last - before):+.1f} | {int(v.argmax())} |")
lines += ["", "| method | folds | mean gain over the last ten epochs | range |", "|---|---|---|---|"]
lines += [f"| {m} | {len(g)} | {np.mean(g):+.1f} | {min(g):+.1f} to {max(g):+.1f} |" for m, g in sorted(gains.items())]
(root / "plateau.md").write_text("\n".join(lines) + "\n")
print("\n".join(lines))
