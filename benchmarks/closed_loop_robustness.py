"""Summary of benchmarks/closed_loop_robustness.sh: per run and scale, open and closed-loop tip Dice per fold and
their mean over the folds (each fold's test-time BN scores of ``tipseg evaluate --correct-kinematics --json``).

    python benchmarks/closed_loop_robustness.py OUT_DIR
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def main(root: str) -> None:
    for run in sorted(Path(root).iterdir()):
        by_scale: dict[str, dict[str, tuple[float, float]]] = {}
        for f in sorted(run.glob("*/x*.json")):
            bn = json.loads(f.read_text())["modes"]["bn"]
            by_scale.setdefault(f.stem, {})[f.parent.name] = (bn["open_loop"]["tip_dice"], bn["tip_dice"])
        for scale, folds in sorted(by_scale.items()):
            o = np.mean([v[0] for v in folds.values()])
            c = np.mean([v[1] for v in folds.values()])
            per = ", ".join(f"{k[:12]} {100 * v[0]:.1f}->{100 * v[1]:.1f}" for k, v in folds.items())
            print(f"{run.name} {scale}: open {100 * o:.1f}, closed {100 * c:.1f} ({len(folds)} folds: {per})")


if __name__ == "__main__":
    main(sys.argv[1])
