#!/usr/bin/env bash
# The closed loop under leave-one-procedure-out (issue 10): each finished fold checkpoint of ours in the
# 40-epoch run (docs/results/cv-small-40, checkpoints on disk, not committed) scored on its held-out
# procedure with and without --correct-kinematics (test-time BN), into docs/results/correction-lopo/<fold>/.
# A fold whose evaluation.json exists is skipped; a fold without a checkpoint here is skipped with a note.
set -u
cd "$(dirname "$0")/.."
RUN=${RUN:-docs/results/cv-small-40/runs/vkgl-seed0-4eee19f14a}
OUT=${OUT:-docs/results/correction-lopo}
export OPENBLAS_NUM_THREADS=1
source benchmarks/lib.sh
for fold in $FOLDS; do
  ckpt="$RUN/$fold/checkpoints/best.ckpt"
  if [ -f "$OUT/$fold/evaluation.json" ]; then continue; fi
  if [ ! -f "$RUN/$fold/metrics.json" ] || [ ! -f "$ckpt" ]; then say "skip $fold: no finished checkpoint here"; continue; fi
  say "start $fold"
  "$TIPSEG" evaluate "$ckpt" data/small -p "$fold" --test-time bn --correct-kinematics --out "$OUT/$fold.tmp" \
    2>>"$OUT/.stderr.log" | tee -a "$LOG" && mv "$OUT/$fold.tmp" "$OUT/$fold"
  commit "correction-lopo: closed loop on fold $fold"
done
say "done"
