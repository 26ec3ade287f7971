#!/bin/bash
# The closed loop at larger kinematics errors: each cv fold model scored with --correct-kinematics on robustness draws.
#   SCALES="2=DATASET_X2 3=DATASET_X3" bash benchmarks/closed_loop_robustness.sh OUT_DIR RUN_DIR [RUN_DIR ...]
# RUN_DIR: a cv run folder (CV_OUT/runs/<run>) of a method that takes R.
# Writes OUT_DIR/<run>/<fold>/x<SCALE>.json (tipseg evaluate --json); a unit already written is skipped (resumable).
# Two of these may run at once on the same OUT_DIR (a unit is claimed with mkdir). Summarise with
# benchmarks/closed_loop_robustness.py OUT_DIR.
set -u
out=$1; shift
TIPSEG=${TIPSEG:-tipseg}
for run in "$@"; do
  r=$(basename "$run")
  for fold in "$run"/*/; do
    f=$(basename "$fold"); ckpt="$fold/checkpoints/best.ckpt"
    [ -f "$ckpt" ] || continue
    for pair in $SCALES; do
      s=${pair%%=*}; data=${pair#*=}
      dst="$out/$r/$f/x$s.json"
      [ -s "$dst" ] && continue
      mkdir -p "$out/$r/$f"
      mkdir "$dst.claim" 2>/dev/null || continue
      if $TIPSEG evaluate "$ckpt" "$data" -p "$f" --test-time bn --correct-kinematics --json > "$dst.tmp"; then
        mv "$dst.tmp" "$dst"
      fi
      rmdir "$dst.claim"
    done
  done
done
