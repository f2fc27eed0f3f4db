"""Per-step cost of the compensated (double-float) positions on the benchmark lattice scene.

Configurations (the scene of ``dem-jax bench lattice``, :func:`dem_jax.bench.bench_config`:
n^3 spheres, creep normal + shear laws, Coulomb cap, rotation, fully periodic): float64 (the
default, uncompensated), float64 with ``numerics.compensated = true``, float32 uncompensated
(``numerics.compensated = false``) and float32 compensated (the float32 default, "auto").
Float64 and float32 run in two worker processes of ``benchmarks/bench_engine.py`` (x64 is
process-wide); each configuration is compiled once and run ``--rounds`` times, interleaved
(round r runs every configuration once), one run at a time. Reported: the median CPU time per
step (``time.process_time`` of the worker: steadier than the wall time on a shared machine)
and the median over rounds of the per-round ratios to float32 uncompensated and to float64.

Usage:
    python benchmarks/bench_compensated.py --n 20 --steps 500 --rounds 7

Writes ``benchmarks/results/compensated_cost.csv`` and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import shlex
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_engine import WorkerPool, _spec  # noqa: E402
from machine import loadavg, machine_info  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
CONFIGS = [  # (name, worker dtype, --set overrides)
    ("float64", "float64", []),
    ("float64 compensated", "float64", ["numerics.compensated=true"]),
    ("float32 uncompensated", "float32", ["numerics.compensated=false"]),
    ("float32 compensated", "float32", []),
]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=20, help="lattice side: n^3 spheres")
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--out", type=Path, default=RESULTS / "compensated_cost.csv")
    args = ap.parse_args(argv)
    cmd = "python " + shlex.join(["benchmarks/bench_compensated.py"] + sys.argv[1:])
    date = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    load0 = loadavg()
    pool = WorkerPool(["float64", "float32"])
    specs = {}
    for name, dt, ov in CONFIGS:
        spec = dict(_spec(args.n, args.steps), set=ov)
        specs[name] = (dt, spec)
        r = pool.call(dt, {"cmd": "run", "spec": spec})  # compile + warm-up run (not timed)
        print(f"{name}: compile {r['compile_s']:.1f} s, warm-up {r['cpu_s']:.2f} CPU s", flush=True)
    cpu = {name: [] for name, _, _ in CONFIGS}
    wall = {name: [] for name, _, _ in CONFIGS}
    check = {}
    for rnd in range(args.rounds):
        for name, _, _ in CONFIGS:
            dt, spec = specs[name]
            r = pool.call(dt, {"cmd": "run", "spec": spec})
            cpu[name].append(r["cpu_s"] / args.steps)
            wall[name].append(r["seconds"] / args.steps)
            check[name] = (r["particles"], r["contacts"], r["mean_normal_force_final"])
        print(f"round {rnd + 1}: " + ", ".join(f"{k} {v[-1] * 1e3:.2f}" for k, v in cpu.items()))
    pool.close()
    load1 = loadavg()

    def ratio(a, b):
        return statistics.median(x / y for x, y in zip(cpu[a], cpu[b], strict=True))

    rows = []
    for name, dt, ov in CONFIGS:
        rows.append(
            {
                "config": name,
                "dtype": dt,
                "set": " ".join(ov),
                "particles": check[name][0],
                "contacts": check[name][1],
                "mean_normal_force_final": f"{check[name][2]:.6g}",
                "steps": args.steps,
                "rounds": args.rounds,
                "median_cpu_ms_per_step": f"{statistics.median(cpu[name]) * 1e3:.4g}",
                "median_wall_ms_per_step": f"{statistics.median(wall[name]) * 1e3:.4g}",
                "ratio_to_float32_uncompensated": f"{ratio(name, 'float32 uncompensated'):.3f}",
                "ratio_to_float64": f"{ratio(name, 'float64'):.3f}",
                "cmd": cmd,
                "date": date,
                "load": f"{load0} -> {load1}",
            }
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    info = machine_info()
    print(f"\n- command: `{cmd}`\n- date: {date}; load {load0} -> {load1}\n- machine: {info}\n")
    print(
        "| configuration | CPU ms / step | wall ms / step | / float32 uncompensated "
        "| / float64 |\n|---|---|---|---|---|"
    )
    for r in rows:
        print(
            f"| {r['config']} | {r['median_cpu_ms_per_step']} | {r['median_wall_ms_per_step']} "
            f"| {r['ratio_to_float32_uncompensated']} | {r['ratio_to_float64']} |"
        )


if __name__ == "__main__":
    main()
