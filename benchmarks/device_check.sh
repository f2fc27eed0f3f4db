#!/usr/bin/env bash
# Issue 14's GPU figures in one prepared run, for a session whose task is lent a device
# (the device tool's `status`: can_start_another true). The device image has jax with CUDA,
# optax, numpy and h5py, so nothing is installed: the tree is put on PYTHONPATH.
#   device run:  bash benchmarks/device_check.sh "$OUT"
#     (timeout_s 480: three commands of at most LIMIT_S = 150 s each)
#   here, a dry run of the script on the CPU at small sizes:
#     N_BIG=10 N_GRAD=6 STEPS=20 bash benchmarks/device_check.sh /tmp/dc
# Writes OUT/device_check.jsonl (one `dem-jax bench lattice` JSON line per command, with the
# command, `jax_device` (jax's version, the device, its kind) and the process's wall time
# added) and OUT/device_check.log.
# Defaults: 1e6 spheres (n = 100) float32 and float64, 200 steps; the gradient bench at
# 1000 spheres (n = 10), 200 steps. Each command has its own time limit (LIMIT_S, s), so one
# that runs long costs only itself.
set -uo pipefail
out=${1:?usage: device_check.sh OUT_FOLDER}
mkdir -p "$out"
cd "$(dirname "$0")/.."
n_big=${N_BIG:-100}; n_grad=${N_GRAD:-10}; steps=${STEPS:-200}; limit=${LIMIT_S:-150}
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} DEM_JAX_CACHE_DIR=off PYTHONUNBUFFERED=1
log=$out/device_check.log; jsonl=$out/device_check.jsonl; : >"$jsonl"
{ date -u; nvidia-smi -L 2>/dev/null || echo "no nvidia-smi"; uptime; } 2>&1 | tee "$log"
# the device, read once (each later jax import would initialise the backend again)
device=$(python3 -c "import jax; d = jax.devices()[0]; print(jax.__version__, d, d.device_kind)" \
  2>>"$log")
echo "jax, device, kind: $device" | tee -a "$log"

bench() {  # args: dem-jax bench lattice options
  local t0 t1 line
  t0=$(date +%s.%N)
  line=$(timeout "$limit" python3 -m dem_jax_cli bench lattice "$@" 2>>"$log" | tail -n 1)
  local rc=$?
  t1=$(date +%s.%N)
  python3 - "$rc" "$t0" "$t1" "$line" "$*" "$device" >>"$jsonl" <<'EOF'
import json, sys
rc, t0, t1, line, cmd, device = sys.argv[1:]
try:
    d = json.loads(line)
except ValueError:
    d = {"error": f"exit {rc}, no JSON line (see device_check.log)"}
d.update(command=f"dem-jax bench lattice {cmd}", jax_device=device,
         process_wall_s=float(t1) - float(t0))
print(json.dumps(d))
EOF
  tail -n 1 "$jsonl" | tee -a "$log"
}

bench --n "$n_big" --steps "$steps" --dtype float32
bench --n "$n_big" --steps "$steps" --dtype float64
bench --n "$n_grad" --steps "$steps" --grad
uptime | tee -a "$log"
