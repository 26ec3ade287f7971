#!/usr/bin/env bash
# A second worker for benchmarks/cv_small.sh's seed-0 stage: the same (method, fold) units in the
# reverse order, into the same --out. A fold is claimed by one process (runs/*/<fold>/.lock), so the
# two meet in the middle without doing any unit twice. Usage: bash benchmarks/cv_small_worker.sh
set -u
cd "$(dirname "$0")/.."
DATA=${DATA:-data/small}
OUT=${OUT:-docs/results/cv-small}
TIPSEG=${TIPSEG:-.venv/bin/tipseg}
SEED=${SEED:-0}
METHODS=${METHODS:-"colleoni unet vkgl"}
export OMP_WAIT_POLICY=PASSIVE OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
LOG="$OUT/benchmark.log"
FOLDS="cadaver_tme cadaver_prostatectomy cadaver_fundoplication cadaver_distal_gastrectomy porcine_distal_gastrectomy"
say() { echo "$(date -u +%FT%TZ) [worker 2] $*" | tee -a "$LOG"; }
commit() {
  for _ in 1 2 3; do
    git add "$OUT" && git commit -q -m "$1" -- "$OUT" && return 0
    sleep 7
  done
  return 0
}
for fold in $FOLDS; do
  for m in $METHODS; do
    say "start $m seed $SEED fold $fold"
    "$TIPSEG" cv "$DATA" --methods "$m" --seeds "$SEED" --fold "$fold" --out "$OUT" --preset cpu 2>>"$OUT/.stderr2.log" \
      | tail -1 | tee -a "$LOG"
    commit "cv-small: $m seed $SEED, fold $fold (worker 2)"
  done
done
say "done"
