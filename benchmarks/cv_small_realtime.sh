#!/usr/bin/env bash
# LOPO tip Dice of the `realtime` preset (the cpu network at 96x128, for live use; issue 8) on the `small`
# benchmark, ours (vkgl) with seed 0, beside the cpu preset's in docs/results/cv-small. Two workers walk
# the folds in opposite directions (WORKER=1 / WORKER=2); finished folds are skipped, so rerun after an
# interruption. Each finished fold's small files are committed.
#   WORKER=1 bash benchmarks/cv_small_realtime.sh & WORKER=2 OMP_NUM_THREADS=1 bash benchmarks/cv_small_realtime.sh
set -u
cd "$(dirname "$0")/.."
OUT=${OUT:-docs/results/cv-small-realtime}
WORKER=${WORKER:-1}
export PRESET=realtime
WHO="realtime $WORKER"
source benchmarks/lib.sh
for fold in $FOLDS; do
  cv_unit vkgl 0 "$fold" "$OUT/.stderr$WORKER.log"
done
say "done"
