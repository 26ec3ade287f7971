#!/usr/bin/env bash
# The first benchmark (ours, U-Net, Colleoni; seed 0) trained to a plateau: 40 epochs on all five folds,
# into docs/results/cv-small-40 (15 units, 38-62 min each with two workers on 2 cores; resumable, each
# finished unit committed). Two workers walk the folds in opposite directions:
#   WORKER=1 bash benchmarks/cv_small_40.sh & WORKER=2 OMP_NUM_THREADS=1 bash benchmarks/cv_small_40.sh
set -u
cd "$(dirname "$0")/.."
OUT=${OUT:-docs/results/cv-small-40}
WORKER=${WORKER:-1}
export CV_ARGS="--epochs 40"
WHO="40 epochs $WORKER"
source benchmarks/lib.sh
for fold in $FOLDS; do
  for m in vkgl unet colleoni; do
    cv_unit "$m" 0 "$fold" "$OUT/.stderr$WORKER.log"
  done
done
say "done"
