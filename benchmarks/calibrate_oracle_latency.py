"""Calibration with the logged kinematics read at t + a share of the generator's true latency (an oracle).

    OMP_NUM_THREADS=1 python benchmarks/calibrate_oracle_latency.py DATASET SHARE OUT.json

SHARE 1.0 reads every row at the true lag: what a perfect latency estimate gives (docs/correction.md, "The
latency term"). Runs ``bench_calibrate`` at 20 frames with the latency search off.
"""

from __future__ import annotations

import json
import sys

from tipseg.bench.calibrate import bench_calibrate
from tipseg.config import CalibrationConfig
from tipseg.data import kinematics
from tipseg.data.format import read_dataset
from tipseg.synth.scenarios import replay


def main(root: str, share: float, out: str) -> None:
    ds = read_dataset(root)
    lag = {str(ds.procedures[n].kinematics.path): replay(ds, n).world.deviation.latency_s for n in ds.procedures}
    print({k.split("/")[-2]: round(v * 1000, 1) for k, v in lag.items()})
    match = kinematics.KinematicsTable.match

    def at_true_lag(self, t, tolerance_s=kinematics.DEFAULT_TOLERANCE_S, where=None, mode="nearest", logged=False,
                    shift_s=None):
        return match(self, t, tolerance_s, where, "interpolate", logged, lag.get(str(self.path), 0.0) * share)

    kinematics.KinematicsTable.match = at_true_lag
    res = bench_calibrate(root, frame_counts=(20,), calibrate_on=20, config=CalibrationConfig(latency_ms=0),
                          progress=False)
    with open(out, "w") as fh:
        json.dump(res, fh)


if __name__ == "__main__":
    main(sys.argv[1], float(sys.argv[2]), sys.argv[3])
