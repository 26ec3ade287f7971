#!/usr/bin/env bash
# Table III on the `small` benchmark: the VKGL ablation ladder (vis, vis+gcn, vis+kin, vis+kin+gcn;
# `full` is already in docs/results/cv-small) and the extra row vkgl[full+batchneg], seed 0, every fold.
# Fold-major, so that an interrupted run leaves whole ladders on the folds it finished. Two workers
# share the work: WORKER=1 walks the folds forwards, WORKER=2 backwards; a (variant, fold) unit is
# claimed by one process (its .lock) and a finished one is skipped, so rerun after an interruption.
# VARIANTS overrides the list (e.g. VARIANTS=full+batchneg for the extra row alone).
#   WORKER=1 bash benchmarks/cv_small_ablation.sh & WORKER=2 OMP_NUM_THREADS=1 bash benchmarks/cv_small_ablation.sh
set -u
cd "$(dirname "$0")/.."
OUT=${OUT:-docs/results/cv-small}
WORKER=${WORKER:-1}
WHO="ablation $WORKER"
source benchmarks/lib.sh
for fold in $FOLDS; do
  for v in ${VARIANTS:-vis vis+gcn vis+kin vis+kin+gcn full+batchneg}; do
    cv_unit "vkgl[$v]" 0 "$fold" "$OUT/.stderr-ablation$WORKER.log"
  done
done
say "done"
