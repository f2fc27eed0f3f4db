"""Where the time of a compiled rollout goes, kernel by kernel: XLA:CPU's own trace.

Compiles the rollout of a scene (``--grad``: ``jax.value_and_grad`` of its checkpointed rollout,
as ``dem-jax bench lattice --grad`` times it), runs it once untraced and once under
``jax.profiler.trace``, and prints the time of each compiled kernel (fusion, copy, custom call)
summed over the run and divided by the number of steps, largest first, with its launch count
per step. To read what a kernel computes, run with ``XLA_FLAGS=--xla_dump_to=DIR
--xla_dump_hlo_as_text`` and look its name up in DIR's largest ``*after_optimizations.txt``.

The kernels are traced only when the program is compiled with
``--xla_cpu_enable_xprof_traceme=true``; the script sets it (and turns the persistent
compilation cache off, so nothing compiled without it is loaded). Traced times include the
tracer's overhead (a few per cent); the untraced time is printed first. Times of the two cores'
worker threads add up, so a parallel kernel can count more than the step's wall time.

Usage:
    python benchmarks/kernel_trace.py --n 16 --steps 200
    python benchmarks/kernel_trace.py --n 10 --steps 200 --grad
    python benchmarks/kernel_trace.py --config creep_test --steps 200 --set time.duration=0.1
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import shutil
import sys
import tempfile
import time

os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + " --xla_cpu_enable_xprof_traceme=true"
).strip()
os.environ["DEM_JAX_CACHE_DIR"] = "off"

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from machine import cpu_model, loadavg  # noqa: E402

# trace events that are not kernels: the executor, the thread pool, Python frames, PjRt
_NOT_KERNELS = ("ThunkExecutor", "SlinkyThreadPool", "$", "Pjit", "PjRt", "Execute")


def program(args):
    """(compiled function, its argument, steps) for the command line's scene."""
    from dem_jax import bench, scenes
    from dem_jax.config import apply_overrides, shipped
    from dem_jax.rollout import make_rollout

    dtype = np.float64 if args.dtype == "float64" else np.float32
    if args.config == "lattice_bench":
        cfg = bench.bench_config(n=args.n, steps=args.steps, overrides=args.set)
    else:
        raw = apply_overrides(shipped(args.config), args.set)
        cfg = scenes.resolve_config(raw)
    setup = scenes.build(cfg, dtype=dtype)
    steps = args.steps
    mat = setup.material
    if not args.grad:
        fn = jax.jit(make_rollout(setup.sim, setup.measure, steps, 1))
        return fn.lower(mat, setup.system).compile(), (mat, setup.system), steps

    def scalar(theta):
        ck = make_rollout(setup.sim, setup.measure, args.block, steps // args.block, True)
        _, rec = ck(mat._replace(normal=jax.tree.map(jnp.exp, theta)), setup.system)
        return jnp.mean(rec[args.scalar][-1])

    theta = jax.tree.map(lambda x: jnp.log(jnp.asarray(x, dtype)), mat.normal)
    return jax.jit(jax.value_and_grad(scalar)).lower(theta).compile(), (theta,), steps


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="lattice_bench", help="shipped config name")
    ap.add_argument("--n", type=int, default=16, help="lattice_bench: n^3 spheres")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    ap.add_argument("--grad", action="store_true", help="value_and_grad of the rollout")
    ap.add_argument(
        "--scalar", default="mean_normal_force", help="--grad: the record differentiated"
    )
    ap.add_argument("--block", type=int, default=10, help="--grad: checkpoint block, steps")
    ap.add_argument("--set", nargs="*", default=[], help="config overrides KEY.PATH=VALUE")
    ap.add_argument("--top", type=int, default=30)
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", args.dtype == "float64")
    fn, fargs, steps = program(args)
    jax.block_until_ready(fn(*fargs))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*fargs))
    wall = time.perf_counter() - t0
    out = tempfile.mkdtemp(prefix="kernel_trace_")
    try:
        with jax.profiler.trace(out, create_perfetto_trace=True):
            jax.block_until_ready(fn(*fargs))
        (path,) = glob.glob(os.path.join(out, "**", "*.trace.json.gz"), recursive=True)
        events = json.load(gzip.open(path))["traceEvents"]
    finally:
        shutil.rmtree(out, ignore_errors=True)
    total, count = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and not any(e["name"].startswith(p) for p in _NOT_KERNELS):
            total[e["name"]] += e["dur"]
            count[e["name"]] += 1
    print(f"# {' '.join(sys.argv)}")
    print(f"# {os.cpu_count()} cores, {cpu_model()}, load {loadavg()}, jax {jax.__version__}")
    print(f"# untraced: {1e3 * wall / steps:.3f} ms/step; kernels: {len(total)}")
    print(f"# traced kernel time (threads summed): {sum(total.values()) / 1e3 / steps:.3f} ms/step")
    print("| kernel | us/step | launches/step |")
    print("|---|---:|---:|")
    for name, us in total.most_common(args.top):
        print(f"| {name} | {us / steps:.1f} | {count[name] / steps:.2f} |")


if __name__ == "__main__":
    main()
