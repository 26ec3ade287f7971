"""The closed loop's network passes with and without one BLAS thread during the correction fit.

Before the fit ran under ``tipseg.correction.fit._one_blas_thread``, the network pass after each correction
took about twice the pass before it on the 2-core machine: multi-threaded OpenBLAS kept spinning after the
fit's small products. Each run is a fresh process of ``tipseg.bench.bench_pipeline`` (cadaver_tme fold
model, 1280x960, open then closed loop), ``before`` with the limit replaced by a no-op, alternating.

    .venv/bin/python benchmarks/closed_loop_blas.py --pairs 2 --out docs/results/bench_closed_loop_blas.json
"""

import argparse
import contextlib
import json
import subprocess
import sys

CKPT = "docs/results/cv-small-40/runs/vkgl-seed0-4eee19f14a/cadaver_tme/checkpoints/best.ckpt"


def one(mode: str) -> dict:
    import numpy as np

    from tipseg import bench
    from tipseg.correction import fit
    from tipseg.inference import segmenter

    if mode == "before":
        fit._one_blas_thread = contextlib.nullcontext
    seen, infer = [], segmenter.Segmenter.infer

    def timed(self, prep, probabilities=False):
        out = infer(self, prep, probabilities)
        seen.append((self.loop is not None, out.timings_ms["network"]))
        return out

    segmenter.Segmenter.infer = timed
    d = bench.bench_pipeline(checkpoint=CKPT, dataset="data/small", procedure="cadaver_tme", closed_loop=True)
    closed = [t for c, t in seen if c]
    cpu = d["presets"]["cpu"]
    return {"mode": mode, "open_loop_fps": cpu["fps"], "closed_loop_fps": cpu["closed_loop"]["fps"],
            "network_ms_open_loop_median": round(float(np.median([t for c, t in seen if not c])), 1),
            "network_ms_closed_pass1_median": round(float(np.median(closed[0::2])), 1),
            "network_ms_closed_pass2_median": round(float(np.median(closed[1::2])), 1),
            "closed_loop_split_ms": cpu["closed_loop"]["split_ms"], "provenance": d["provenance"]}


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--pairs", type=int, default=2)
    p.add_argument("--out", default="docs/results/bench_closed_loop_blas.json")
    p.add_argument("--one", choices=["before", "after"], help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.one:
        print(json.dumps(one(a.one)))
        sys.exit(0)
    runs = []
    for _ in range(a.pairs):
        for mode in ("before", "after"):
            out = subprocess.run([sys.executable, __file__, "--one", mode], capture_output=True, text=True, check=True)
            runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
            r = runs[-1]
            print(mode, r["closed_loop_fps"], r["network_ms_closed_pass1_median"], r["network_ms_closed_pass2_median"])
    with open(a.out, "w") as fh:
        json.dump({"benchmark": "closed loop, BLAS threads during the fit",
                   "command": f"python benchmarks/closed_loop_blas.py --pairs {a.pairs} --out {a.out}",
                   "machine": "the 2-core VM, no other job running", "runs": runs}, fh, indent=2)
        fh.write("\n")
