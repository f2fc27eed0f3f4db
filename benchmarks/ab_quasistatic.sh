#!/usr/bin/env bash
# Interleaved A/B of benchmarks/bench_quasistatic.py (quasi-static runs only) between two source
# trees, fresh process per run, persistent compile cache off, rounds ABAB. Prints per run the
# tree and the JSON line(s) of the bench (first call: compile + run; second: run only).
#   git archive 0edcc23 | tar -x -C /tmp/base
#   bash benchmarks/ab_quasistatic.sh /tmp/base . 3 --n 100
set -euo pipefail
a=$(realpath "$1"); b=$(realpath "$2"); rounds=$3; shift 3
python -c "import os; print('cpu:', open('/proc/cpuinfo').read().split('model name')[1].split(':')[1].split(chr(10))[0].strip(), '| cores:', os.cpu_count())"
uptime
for r in $(seq "$rounds"); do
  for t in "$a" "$b"; do
    (cd "$t" && DEM_JAX_CACHE_DIR=off PYTHONPATH="$t" python benchmarks/bench_quasistatic.py \
      --skip-explicit "$@") | sed "s|^|$t |"
  done
done
uptime
