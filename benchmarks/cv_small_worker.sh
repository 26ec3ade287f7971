#!/usr/bin/env bash
# A second worker for benchmarks/cv_small.sh's seed-0 stage: the same (method, fold) units in the
# reverse order, into the same --out. A fold is claimed by one process (runs/*/<fold>/.lock), so the
# two meet in the middle without doing any unit twice. Usage: bash benchmarks/cv_small_worker.sh
set -u
cd "$(dirname "$0")/.."
OUT=${OUT:-docs/results/cv-small}
SEED=${SEED:-0}
METHODS=${METHODS:-"colleoni unet vkgl"}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
WHO="worker 2" WORKER=2  # lib.sh walks the folds backwards
source benchmarks/lib.sh
for fold in $FOLDS; do
  for m in $METHODS; do
    cv_unit "$m" "$SEED" "$fold" "$OUT/.stderr2.log"
  done
done
say "done"
