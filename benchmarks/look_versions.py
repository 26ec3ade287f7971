"""The look figures of several datasets side by side: generator versions, seeds, real frames.

    python benchmarks/look_versions.py --out docs/results/look_versions.json \
        v1=/tmp/small v2=/work/bench/small-v2 v3=/work/bench/small-v3 real=/work/real/endovis17-duggalrahul-ours

Each dataset's :func:`tipseg.synth.stats.dataset_statistics` (the reference's statistics over evenly spaced
frames, image quality included) per procedure, and the mean over its procedures, beside the figures of the
real reference frame (../shared/reference-figures.md). A real dataset needs masks (``tipseg import endovis``
writes them).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from tipseg.atomic import write_json_atomic
from tipseg.data import read_dataset
from tipseg.data.fingerprint import dataset_identity
from tipseg.provenance import provenance
from tipseg.synth.stats import dataset_statistics

#: the reference frame's figures (EndoVis 2017, 1280x1024; image quality at 640 px wide)
REFERENCE = {
    "share": {"tissue": 0.788, "base": 0.137, "wrist": 0.060, "tip": 0.015},
    "specular_share": {"tissue": 0.012, "base": 0.075, "wrist": 0.168, "tip": 0.107},
    "tissue_rgb_mean": [122, 72, 78],
    "quality": {"laplacian_var": 535, "laplacian_var_tissue": 341, "noise_immerkaer": 1.53, "clipped_share": 0.0,
                "value_p999": 248},
    "value_centre": 0.53, "value_corners": 0.40,
}


def _mean(per_procedure: dict) -> dict:
    """The mean over procedures of every number (nested dicts and lists alike; None skipped)."""
    def walk(values):
        values = [v for v in values if v is not None]
        if not values:
            return None
        if isinstance(values[0], dict):
            return {k: walk([v.get(k) for v in values]) for k in values[0]}
        if isinstance(values[0], list):
            return np.asarray(values, np.float64).mean(axis=0).round(4).tolist()
        return round(float(np.mean(values)), 4)
    return walk(list(per_procedure.values()))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("datasets", nargs="+", help="NAME=PATH of each dataset")
    ap.add_argument("--frames", type=int, default=10, help="evenly spaced frames per procedure (default 10)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    out = {"reference": REFERENCE, "frames_per_procedure": args.frames, "datasets": {}}
    for item in args.datasets:
        name, _, path = item.partition("=")
        ds = read_dataset(path)
        per = dataset_statistics(ds, args.frames)
        out["datasets"][name] = {"path": str(Path(path).resolve()), **dataset_identity(ds), "procedures": per,
                                 "mean": _mean(per)}
        print(f"{name}: {len(per)} procedures", file=sys.stderr)
    out["provenance"] = provenance({"frames": args.frames, "datasets": args.datasets}, 0)
    write_json_atomic(Path(args.out), out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
