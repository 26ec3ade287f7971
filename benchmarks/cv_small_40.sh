#!/usr/bin/env bash
# The first benchmark (ours, U-Net, Colleoni; seed 0) trained to a plateau: 40 epochs on all five folds,
# into docs/results/cv-small-plateau (whose porcine_distal_gastrectomy fold is benchmarks/cv_small_plateau.sh's).
# About 19 min per (method, fold) with two workers on 2 cores: 12 units left, ~2.3 h; resumable, each
# finished unit committed. Two workers walk the folds in opposite directions:
#   WORKER=1 bash benchmarks/cv_small_40.sh & WORKER=2 OMP_NUM_THREADS=1 bash benchmarks/cv_small_40.sh
set -u
cd "$(dirname "$0")/.."
DATA=${DATA:-data/small}
OUT=${OUT:-docs/results/cv-small-plateau}
TIPSEG=${TIPSEG:-.venv/bin/tipseg}
WORKER=${WORKER:-1}
export OMP_WAIT_POLICY=PASSIVE CV_ARGS="--epochs 40"
WHO="40 epochs $WORKER"
mkdir -p "$OUT"
source benchmarks/lib.sh
for fold in $FOLDS; do
  for m in vkgl unet colleoni; do
    cv_unit "$m" 0 "$fold" "$OUT/.stderr$WORKER.log"
  done
done
say "done"
