#!/usr/bin/env bash
# Interleaved A/B of `dem-jax bench lattice` between two source trees (e.g. a `git archive` of the
# base commit and the working tree), fresh process per run, persistent cache off, rounds ABAB.
# Prints per run: tree, seconds (the time loop, compile excluded), particle-steps/s, final mean
# normal force (equal bitwise when the change keeps the results); with --grad also
# forward_seconds, grad_seconds, grad_over_forward and d value / d log k_maxwell.
#   git archive main | tar -x -C /tmp/base
#   bash benchmarks/ab_bench.sh /tmp/base . 4 --n 16 --steps 500
set -euo pipefail
a=$(realpath "$1"); b=$(realpath "$2"); rounds=$3; shift 3
python -c "import platform, os; print('cpu:', open('/proc/cpuinfo').read().split('model name')[1].split(':')[1].split(chr(10))[0].strip(), '| cores:', os.cpu_count())"
uptime
for r in $(seq "$rounds"); do
  for t in "$a" "$b"; do
    printf '%s ' "$t"
    (cd /tmp && DEM_JAX_CACHE_DIR=off PYTHONPATH="$t" python -c \
      "import sys
try:
    from dem_jax_cli import main
except ImportError:  # a tree from before the command line moved to dem_jax_cli (issue 12)
    from dem_jax.cli import main
sys.exit(main(['bench', 'lattice'] + sys.argv[1:]))" "$@") |
      python -c "import json, sys; d = json.loads(sys.stdin.read()); print(d['seconds'], d['particle_steps_per_s'], d['mean_normal_force_final'], *(d[k] for k in ('forward_seconds', 'grad_seconds', 'grad_over_forward', 'dvalue_dlog_k_maxwell') if k in d))"
  done
done
uptime
