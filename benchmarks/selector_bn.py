"""Decision rule 20 (docs/results/decision-rules-2026-12-22.md): the `+fallback` fold models of a `tipseg cv
--robustness` run scored again, open loop, with the selector's BatchNorm kept at its training statistics during the
test-time BN update (`OutputSelect.adapts_at_test_time = False`), beside the run's own scores (selector adapted).

    python benchmarks/selector_bn.py CV_OUT/runs/RUN S=DATASET [S=DATASET ...]

Per fold and scale the per-image rows go to FOLD/robustness/scale-S-selector-kept.csv (read back if there); prints the
fold means both ways and their mean over the folds.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from tipseg.data import read_dataset
from tipseg.data.render_cache import RenderCache
from tipseg.engine.checkpoint import build_from_checkpoint, load_checkpoint
from tipseg.engine.evaluate import evaluate_network, read_rows, write_rows
from tipseg.models.fallback import OutputSelect


def main(args: list[str]) -> None:
    run, scales = Path(args[0]), {float(s): d for s, d in (a.split("=", 1) for a in args[1:])}
    OutputSelect.adapts_at_test_time = False
    rows = {}
    for scale, path in sorted(scales.items()):
        ds = read_dataset(path)
        for fold in sorted(p for p in run.iterdir() if (p / "checkpoints" / "best.ckpt").is_file()):
            out = fold / "robustness" / f"scale-{scale:g}-selector-kept.csv"
            if not out.is_file():
                ckpt = load_checkpoint(fold / "checkpoints" / "best.ckpt")
                r, _ = evaluate_network(build_from_checkpoint(ckpt), ckpt.config, ds, fold.name,
                                        RenderCache(ds, ckpt.config.render), ckpt.config.test_time)
                write_rows(out, r)
            adapted = fold / "robustness" / f"scale-{scale:g}.csv"
            rows[scale, fold.name] = (np.mean([float(x["tip_dice"]) for x in read_rows(out)]),
                                      np.mean([float(x["tip_dice"]) for x in read_rows(adapted)]) if adapted.is_file() else np.nan)
    for scale in sorted(scales):
        kept = [v[0] for (s, _), v in rows.items() if s == scale]
        adapted = [v[1] for (s, _), v in rows.items() if s == scale]
        print(f"x{scale:g}: selector kept {100 * np.mean(kept):.1f}, adapted {100 * np.nanmean(adapted):.1f}; per fold "
              + ", ".join(f"{f[:12]} {100 * v[0]:.1f}/{100 * v[1]:.1f}" for (s, f), v in rows.items() if s == scale))


if __name__ == "__main__":
    main(sys.argv[1:])
