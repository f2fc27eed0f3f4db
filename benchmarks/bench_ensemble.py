"""Ensemble throughput: B small lattice_creep members vmapped on one device vs one by one.

    python benchmarks/bench_ensemble.py [--steps 1000] [--sizes 1,8,64] [--out FILE.md]

Scene: configs/lattice_creep.toml with lattice.counts = [3, 3, 3] (27 spheres, 2 walls),
``--steps`` steps, a record every 50. Members differ in contact.normal.k_maxwell. Both modes
are timed after a warm-up run (compilation excluded), float64, one device:
  vmapped     dem_jax.ensemble.run_batch: one compiled program for the B members, the members
              rebuilding their neighbour lists together (Scene.ensemble_axis: the rebuild stays
              a lax.cond; the default since the fix);
  vmap-select the same with sync_rebuild=False: the per-member rebuild predicate, which vmap
              turns into a select that evaluates the rebuild every step (the code before the
              fix, kept as an option for this comparison);
  sequential  dem_jax.rollout.run per member (one compiled program, reused B times).
Throughput = B * steps / seconds (member-steps/s). The three modes alternate within one run
(best of ``--repeat``), so their ratios are comparable on a noisy machine; wall and CPU time
(process_time, every thread of the process) are both reported, the CPU time being the steadier
measure of the work when other jobs share the cores.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import time

import jax

jax.config.update("jax_enable_x64", True)


from machine import cpu_model  # noqa: E402  (benchmarks/machine.py)

from dem_jax import ensemble, scenes  # noqa: E402
from dem_jax.config import apply_overrides, load_toml  # noqa: E402
from dem_jax.rollout import run  # noqa: E402


def _setup(b: int, steps: int):
    raw = apply_overrides(
        load_toml("configs/lattice_creep.toml"),
        ["lattice.counts=[3, 3, 3]", f"time.steps={steps}", "time.record_every=50"],
    )
    values = ",".join(f"{1e3 * (1 + 0.5 * i / max(b - 1, 1)):.6g}" for i in range(b))
    cfgs = ensemble.member_configs(
        raw, ensemble.parse_sweep([f"contact.normal.k_maxwell={values}"])
    )
    setup = scenes.build(cfgs[0])
    return setup, ensemble.member_materials(cfgs, setup.sim)


def _time(fns: dict, repeat: int = 2) -> dict:
    """Best wall time and best CPU time (``time.process_time``: all threads of this process,
    less sensitive than the wall time to other jobs on a shared machine) of each function;
    warm-up first, then the functions alternate."""
    for fn in fns.values():
        fn()  # warm-up (compiles)
    best = {k: [float("inf"), float("inf")] for k in fns}
    for _ in range(repeat):
        for k, fn in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            best[k] = [min(best[k][0], wall), min(best[k][1], cpu)]
    return best


def bench(b: int, steps: int, repeat: int = 2) -> dict:
    setup, mats = _setup(b, steps)
    args = (setup.steps, setup.record_every, setup.measure)
    chunk = setup.steps // setup.record_every

    def batch(sync):
        def fn():
            s, rec, _, _ = ensemble.run_batch(
                setup.sim, mats, setup.system, *args, chunk_records=chunk, sync_rebuild=sync
            )
            jax.block_until_ready(s.pos)

        return fn

    def sequential():
        for i in range(b):
            s, _, _ = run(
                setup.sim, ensemble.member(mats, i), setup.system, *args, chunk_records=chunk
            )
        jax.block_until_ready(s.pos)

    t = _time({"vmapped": batch(True), "select": batch(False), "sequential": sequential}, repeat)
    out = {"B": b, "steps": setup.steps}
    for k in t:
        out[f"{k}_s"], out[f"{k}_cpu"] = t[k]
    return out


def _machine() -> str:
    cpu = cpu_model()
    load = os.getloadavg()
    return (
        f"nproc {os.cpu_count()}, {cpu}, {platform.system()} {platform.machine()}, "
        f"jax {jax.__version__} ({jax.devices()[0].platform}, {jax.device_count()} device), "
        f"load average at start {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--sizes", default="1,8,64")
    ap.add_argument("--repeat", type=int, default=2, help="timed runs per mode (best kept)")
    ap.add_argument("--out", default=None, help="write a markdown table here")
    a = ap.parse_args()
    machine = _machine()
    rows = [bench(int(b), a.steps, a.repeat) for b in a.sizes.split(",")]
    end_load = os.getloadavg()[0]
    lines = [
        "| B | joint rebuild: wall / CPU (s) | select (before): wall / CPU (s) | sequential: "
        "wall / CPU (s) | joint member-steps/s (wall) | speed-up vs sequential: wall / CPU | "
        "speed-up vs select: wall / CPU |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        n = r["B"] * r["steps"]
        cells = [str(r["B"])]
        for k in ("vmapped", "select", "sequential"):
            cells.append(f"{r[k + '_s']:.3f} / {r[k + '_cpu']:.3f}")
        cells.append(f"{n / r['vmapped_s']:,.0f}")
        for k in ("sequential", "select"):
            w = r[k + "_s"] / r["vmapped_s"]
            c = r[k + "_cpu"] / r["vmapped_cpu"]
            cells.append(f"{w:.2f} / {c:.2f}")
        lines.append("| " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    print(machine)
    print(table)
    if a.out:
        try:
            rev = subprocess.run(
                ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
            ).stdout.strip()
        except OSError:
            rev = "?"
        with open(a.out, "w") as fh:
            fh.write(
                "# Ensemble throughput (vmapped batch vs members one by one)\n\n"
                f"Command: `python benchmarks/bench_ensemble.py --steps {a.steps} "
                f"--sizes {a.sizes} --repeat {a.repeat} --out {a.out}` (commit {rev})\n\n"
                f"Machine: {machine}; load average at the end {end_load:.2f}.\n\n"
                "Scene: lattice_creep, lattice.counts = [3, 3, 3] (27 spheres, 2 walls), "
                f"{rows[0]['steps']} steps, a record every 50, float64; members differ in "
                f"contact.normal.k_maxwell. Best of {a.repeat} timed runs per mode after a warm-up "
                "(compilation excluded), the modes alternating; one device.\n\n" + table + "\n"
            )


if __name__ == "__main__":
    main()
