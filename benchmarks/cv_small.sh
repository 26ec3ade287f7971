#!/usr/bin/env bash
# The first benchmark run of issue 7: `tipseg cv` on the `small` synthetic data (seed 0) with ours,
# UNet and Colleoni, all five folds; then a second training seed of ours and the best baseline, and the
# robustness sweep over kinematics-error scales. Resumable: every finished (method, seed, fold) is
# skipped, so rerun the script after an interruption. Each finished fold's small files are committed.
#   DATA=/path/to/small bash benchmarks/cv_small.sh
set -u
cd "$(dirname "$0")/.."
OUT=${OUT:-docs/results/cv-small}
source benchmarks/lib.sh
[ -f "$DATA/dataset.yaml" ] || { say "synth $DATA"; "$TIPSEG" synth "$DATA" --preset small --seed 0; }
fold_loop() {  # seed, methods...
  local seed=$1; shift
  for fold in $FOLDS; do
    for m in "$@"; do
      cv_unit "$m" "$seed" "$fold" "$OUT/.stderr.log"
    done
  done
}
fold_loop 0 vkgl unet colleoni
best=$(.venv/bin/python -c "
import json; rows = json.load(open('$OUT/table1.json'))['rows']
base = [r for r in rows if r['method'] != 'vkgl']
print(max(base, key=lambda r: r['tip_dice'])['label'])")
say "best baseline after seed 0: $best"
for s in 0 0.5 2 4; do
  [ -f "data/small-dev$s/dataset.yaml" ] || { say "synth deviation x$s"; "$TIPSEG" synth "data/small-dev$s" --preset small --seed 0 --deviation-scale "$s"; }
done
ROB="--robustness 0=data/small-dev0 --robustness 0.5=data/small-dev0.5 --robustness 1=$DATA --robustness 2=data/small-dev2 --robustness 4=data/small-dev4"
say "robustness sweep"
"$TIPSEG" cv "$DATA" --methods vkgl --methods unet --methods colleoni --seeds 0 --out "$OUT" --preset cpu $ROB 2>>"$OUT/.stderr.log" | tail -1 | tee -a "$LOG"
commit "cv-small: robustness to kinematics error (seed 0)"
fold_loop 1 vkgl "$best"
"$TIPSEG" cv "$DATA" --methods vkgl --methods "$best" --seeds 0 --seeds 1 --out "$OUT" --preset cpu $ROB \
  2>>"$OUT/.stderr.log" | tail -1 | tee -a "$LOG"
commit "cv-small: second seed of ours and $best, tables and robustness"
say "done"
