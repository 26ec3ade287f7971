# Shared by the benchmark scripts: defaults, logging and committing each finished unit's small result files.
# Source it from the repository root after setting OUT (results folder) and, optionally, WHO (a tag for the
# log lines), WORKER (2: walk the folds backwards), DATA and TIPSEG.
DATA=${DATA:-data/small}
TIPSEG=${TIPSEG:-.venv/bin/tipseg}
export OMP_WAIT_POLICY=PASSIVE  # trainings share the machine: OpenMP spin-waiting costs 5-60x (docs/performance.md)
mkdir -p "$OUT"
LOG="$OUT/benchmark.log"
say() { echo "$(date -u +%FT%TZ)${WHO:+ [$WHO]} $*" | tee -a "$LOG"; }
commit() {  # message; retried because several workers commit into the same repository (NO_COMMIT=1: a dry run)
  [ -n "${NO_COMMIT:-}" ] && return 0
  for _ in 1 2 3; do
    git add "$OUT" && git commit -q -m "$1" -- "$OUT" && return 0
    sleep $((RANDOM % 7 + 3))
  done
  return 0
}
cv_unit() {  # method seed fold stderr-log: one resumable (method, seed, fold) unit of `tipseg cv`;
            # CV_ARGS: extra options (e.g. --epochs 40)
  say "start $1 seed $2 fold $3"
  # the log keeps cv's summary line ("N fold(s) trained, ..."), not the list of files it wrote after it
  "$TIPSEG" cv "$DATA" --methods "$1" --seeds "$2" --fold "$3" --out "$OUT" --preset "${PRESET:-cpu}" ${CV_ARGS:-} 2>>"$4" \
    | grep --line-buffered "fold(s) trained" | tee -a "$LOG"
  local rc=${PIPESTATUS[0]}
  # a failed unit stops this worker (its error is in the stderr log; every finished unit is kept and resumed):
  # going on would only fail the next units the same way and then report on too few of them
  [ "$rc" = 0 ] || { say "FAILED (exit $rc): $1 seed $2 fold $3; see $4"; commit "$OUT: $1 seed $2, fold $3 failed${WHO:+ ($WHO)}"; exit "$rc"; }
  commit "$OUT: $1 seed $2, fold $3${WHO:+ ($WHO)}"
}
# The five held-out procedures, walked backwards by the second of two workers (WORKER=2), so that two
# workers sharing one --out meet in the middle (a unit is claimed by one process through its .lock).
FOLDS=${FOLDS:-"porcine_distal_gastrectomy cadaver_distal_gastrectomy cadaver_fundoplication cadaver_prostatectomy cadaver_tme"}
[ "${WORKER:-1}" = 2 ] && FOLDS=$(echo "$FOLDS" | tr ' ' '\n' | tac | tr '\n' ' ')
