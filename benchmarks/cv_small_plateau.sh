#!/usr/bin/env bash
# Does the margin hold once every method has converged? The `cpu` preset's 20 epochs leave the
# validation tip Dice still rising (docs/results/cv-small, curves.csv). This trains ours, U-Net and
# Colleoni for 40 epochs on one fold (same preset otherwise, seed 0) into docs/results/cv-small-plateau,
# whose curves show where each method levels off. Resumable; each finished unit is committed.
#   FOLD=porcine_distal_gastrectomy EPOCHS=40 bash benchmarks/cv_small_plateau.sh
set -u
cd "$(dirname "$0")/.."
OUT=${OUT:-docs/results/cv-small-plateau}
FOLD=${FOLD:-porcine_distal_gastrectomy}
EPOCHS=${EPOCHS:-40}
export CV_ARGS="--epochs $EPOCHS"
WHO="plateau"
source benchmarks/lib.sh
for m in ${METHODS:-unet vkgl colleoni}; do
  cv_unit "$m" 0 "$FOLD" "$OUT/.stderr.log"
done
say "done"
