#!/bin/bash
# The closed loop at larger kinematics errors: each cv fold model scored with --correct-kinematics on robustness draws.
#   bash benchmarks/closed_loop_robustness.sh CV_OUT OUT_DIR SCALE=DATASET [SCALE=DATASET ...]
# Writes OUT_DIR/<run>/<fold>/x<SCALE>.json (tipseg evaluate --json); a unit already written is skipped (resumable).
# Two of these may run at once on the same OUT_DIR (a unit is claimed with mkdir). Summarise with
# benchmarks/closed_loop_robustness.py OUT_DIR.
set -u
cv=$1; out=$2; shift 2
TIPSEG=${TIPSEG:-tipseg}
for run in "$cv"/runs/*/; do
  r=$(basename "$run")
  for fold in "$run"*/; do
    f=$(basename "$fold"); ckpt="$fold/checkpoints/best.ckpt"
    [ -f "$ckpt" ] || continue
    for pair in "$@"; do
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
