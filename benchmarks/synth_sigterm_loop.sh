#!/bin/bash
# The synth SIGTERM test 20 times in a row while a process burns one of the two cores (issue 17).
# Output: docs/results/synth_sigterm_loop.txt (bash benchmarks/synth_sigterm_loop.sh > that file).
cd "$(dirname "$0")/.."
python3 -c 'while 1: pass' &
B=$!
trap "kill $B" EXIT
pass=0
for i in $(seq 20); do
  start=$(date +%s)
  if OMP_WAIT_POLICY=PASSIVE timeout 300 .venv/bin/python -m pytest "tests/test_synth_bad_input.py::test_sigterm_during_cli_run_leaves_nothing_validate_accepts" -q -p no:cacheprovider > "${LOGS:-/tmp}/sigterm_loop_$i.log" 2>&1; then
    pass=$((pass+1)); echo "run $i passed in $(( $(date +%s) - start )) s, load $(cut -d' ' -f1 /proc/loadavg)"
  else
    echo "run $i FAILED ($(( $(date +%s) - start )) s)"; tail -5 "${LOGS:-/tmp}/sigterm_loop_$i.log"
  fi
done
echo "passed $pass of 20"
