#!/usr/bin/env bash
# Issue 20 step 5, the headline run on the committed benchmark (generator 4.1, `small` seed 0, fingerprint
# 0970bbd110aef9e0), into docs/results/cv-headline: resumable units of `tipseg cv`, each finished unit's small files
# committed (lib.sh). Two workers walk the folds in opposite directions:
#   WORKER=1 bash benchmarks/headline.sh & WORKER=2 bash benchmarks/headline.sh
# Order: every method of Table I and the two improved systems at seed 0, then the Table III ladder, then seed 1 of
# the Table I rows; then the report with the robustness sweep x0-x4 (draws made here if missing) and the closed loop
# (`--correct-kinematics`, at every scale). The cpu preset's own schedule (20 epochs). About 95 fold-runs: sized for
# about 12 hours of the two cores (docs/model.md, "The headline run").
set -u
cd "$(dirname "$0")/.."
OUT=${OUT:-docs/results/cv-headline}
WORKER=${WORKER:-1}
WHO="headline $WORKER"
source benchmarks/lib.sh
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
TABLE1=${TABLE1:-"unet deeplabv3 swin colleoni vkgl"}
IMPROVED=${IMPROVED:-"colleoni[kinaug+kincorr] vkgl[full+skips+kinaug+ncframes+kincorr]"}  # decision rules 16-18
LADDER=${LADDER:-"vkgl[vis] vkgl[vis+gcn] vkgl[vis+kin] vkgl[vis+kin+gcn]"}
SYNTH_PRESET=${SYNTH_PRESET:-small}  # a dry run: SYNTH_PRESET=tiny DATA=/tmp/tiny FOLDS=... PRESET=tiny NO_COMMIT=1
[ -f "$DATA/dataset.yaml" ] || "$TIPSEG" synth "$DATA" --preset "$SYNTH_PRESET" --seed 0
for fold in $FOLDS; do for m in $TABLE1 $IMPROVED; do cv_unit "$m" 0 "$fold" "$OUT/.stderr$WORKER.log"; done; done
for fold in $FOLDS; do for m in $LADDER; do cv_unit "$m" 0 "$fold" "$OUT/.stderr$WORKER.log"; done; done
for fold in $FOLDS; do for m in $TABLE1 $IMPROVED; do cv_unit "$m" 1 "$fold" "$OUT/.stderr$WORKER.log"; done; done
[ "$WORKER" = 1 ] || { say "done (the report is worker 1's)"; exit 0; }
R=()
for s in 0 2 3 4; do  # the same images (all five procedures, same seed), kinematics errors x s
  [ -f "$DATA-x$s/dataset.yaml" ] || "$TIPSEG" synth "$DATA-x$s" --preset "$SYNTH_PRESET" --seed 0 --deviation-scale "$s"
  R+=(--robustness "$s=$DATA-x$s")
done
M=()
for m in $TABLE1 $IMPROVED $LADDER; do M+=(-m "$m"); done
# --report-only: trains nothing (the ladder has seed 0 only); scores the finished fold models at every scale, open
# and closed loop
"$TIPSEG" cv "$DATA" "${M[@]}" --seeds 0 --seeds 1 --out "$OUT" --preset "${PRESET:-cpu}" ${CV_ARGS:-} "${R[@]}" --robustness "1=$DATA" \
  --correct-kinematics --report-only 2>>"$OUT/.stderr$WORKER.log" | tail -3 | tee -a "$LOG"
commit "cv-headline: report, robustness x0-x4 and the closed loop"
say "done"
