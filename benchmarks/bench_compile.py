"""Compile time of each standard scene config: what a user waits for before the first step.

Per config (``configs/lattice_creep.toml``, ``lattice_bench.toml``, ``creep_test.toml`` and every
``configs/pin_machine*.toml`` present), in a fresh Python process each (a cold start, as
``dem-jax run`` sees it; ``--repeats`` processes per config, interleaved):

* ``build_s``: ``scenes.load_config`` + ``scenes.build`` (config, packing, neighbour list);
* ``lower_s``: tracing + lowering of the forward rollout chunk ``dem-jax run`` compiles
  (:func:`dem_jax.rollout.make_rollout` with :func:`dem_jax.driver.output_measure`,
  ``output.chunk_records`` records of ``time.record_every`` steps, as
  :func:`dem_jax.rollout.run` chunks it);
* ``compile_s``: XLA compile of that program (``jit(...).lower(...).compile()``);
* ``creep_test`` also: the gradient of the DEM fit's loss (``fitting.dem.make_problem`` over the
  scene's 0.3 s creep curve at 20 times, checkpointed rollout, 6 log parameters of the normal
  law): ``jit(value_and_grad(loss))``, lowered and compiled, and the forward loss for scale.

Cache (``--cache``): ``off`` (default) compiles with the persistent cache disabled, as the
first versions of this benchmark did; ``cold-warm`` gives each repeat a new empty cache folder
(``DEM_JAX_CACHE_DIR``, :mod:`dem_jax.cache`), runs the config once in a fresh process (cold:
compiles and writes the cache) and again in another fresh process (warm: what a second
``dem-jax run`` of the same scene sees). The ``compile_s`` of a warm row is the time
``lowered.compile()`` takes when XLA's work is loaded from the cache.

Usage:
    python benchmarks/bench_compile.py --repeats 2
    python benchmarks/bench_compile.py --repeats 1 --cache cold-warm

Writes ``benchmarks/results/compile_times.csv`` and ``.md``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = Path(__file__).resolve().parent / "results"
STANDARD = ["lattice_creep.toml", "lattice_bench.toml", "creep_test.toml"]
FIELDS = [
    "config",
    "program",
    "cache",
    "particles",
    "steps_per_chunk",
    "repeats",
    "build_s",
    "lower_s",
    "compile_s",
    "compile_min_s",
    "total_s",
    "error",
]


def configs() -> list[Path]:
    """The standard scene configs, then the pin-machine ones present."""
    out = [ROOT / "configs" / c for c in STANDARD]
    return out + sorted((ROOT / "configs").glob("pin_machine*.toml"))


def _timed_compile(fn, *args) -> tuple[float, float]:
    import jax

    t0 = time.perf_counter()
    lowered = jax.jit(fn).lower(*args)
    t1 = time.perf_counter()
    lowered.compile()
    return t1 - t0, time.perf_counter() - t1


def measure_one(path: Path) -> list[dict]:
    """In this (fresh) process: build the scene of ``path`` and compile its programs."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from dem_jax import cache, scenes

    cache.enable()
    from dem_jax.driver import output_measure
    from dem_jax.rollout import make_rollout

    t0 = time.perf_counter()
    cfg = scenes.load_config(path)
    setup = scenes.build(cfg)
    build_s = time.perf_counter() - t0
    n_rec = setup.steps // setup.record_every
    chunk = min(n_rec, cfg["output"]["chunk_records"])
    measure = output_measure(setup, cfg["output"]["frames"])
    roll = make_rollout(setup.sim, measure, setup.record_every, chunk)
    lower_s, compile_s = _timed_compile(roll, setup.material, setup.system)
    rows = [
        {
            "config": path.name,
            "program": "forward chunk (dem-jax run)",
            "particles": int(setup.sim.scene.n),
            "steps_per_chunk": chunk * setup.record_every,
            "build_s": build_s,
            "lower_s": lower_s,
            "compile_s": compile_s,
        }
    ]
    if cfg["scene"]["kind"] == "creep_test":
        import tomllib

        import numpy as np

        from dem_jax.scenes.common import law_from_cfg
        from fitting import dem

        with open(path, "rb") as fh:
            raw = tomllib.load(fh)
        guess = law_from_cfg(cfg["contact"]["normal"], cfg["contact"]["scheme"], "contact.normal")
        ramp = cfg["load"]["ramp"]
        t_data = np.geomspace(2 * ramp, cfg["time"]["duration"] - 0.5 * ramp, 20)
        t0 = time.perf_counter()
        prob = dem.make_problem(raw, t_data, np.ones_like(t_data), guess)
        b_s = time.perf_counter() - t0
        theta = jax.numpy.asarray(prob.theta_fixed)
        steps = prob.setup.steps
        for name, fn in (
            ("fit loss, forward (whole rollout)", prob.loss),
            ("fit loss, value_and_grad (checkpointed)", jax.value_and_grad(prob.loss)),
        ):
            lo, co = _timed_compile(fn, theta)
            rows.append(
                {
                    "config": path.name,
                    "program": name,
                    "particles": int(prob.setup.sim.scene.n),
                    "steps_per_chunk": steps,
                    "build_s": b_s,
                    "lower_s": lo,
                    "compile_s": co,
                }
            )
    return rows


def _child(path: str) -> None:
    try:
        rows = measure_one(Path(path))
    except Exception as e:  # a config another helper is still writing: report, go on
        rows = [{"config": Path(path).name, "program": "-", "error": f"{type(e).__name__}: {e}"}]
    print("RESULT " + json.dumps(rows), flush=True)


def run_child(path: Path, cache_dir: str = "off") -> list[dict]:
    t0 = time.perf_counter()
    env = {**os.environ, "DEM_JAX_CACHE_DIR": cache_dir}
    p = subprocess.run(
        [sys.executable, __file__, "--child", str(path)], capture_output=True, text=True, env=env
    )
    total = time.perf_counter() - t0
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
    if not lines:
        tail = (p.stderr or p.stdout).strip().splitlines()[-1:] or ["no output"]
        return [{"config": path.name, "program": "-", "error": tail[0], "total_s": total}]
    rows = json.loads(lines[-1][len("RESULT ") :])
    for r in rows:
        r["total_s"] = total
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=2, help="fresh processes per config")
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--cache", choices=("off", "cold-warm"), default="off")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return _child(args.child)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from machine import cpu_model, loadavg

    load_start = loadavg()
    date = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    paths = configs()
    runs: dict = {}
    import tempfile

    modes = ["off"] if args.cache == "off" else ["cold", "warm"]
    for r in range(args.repeats):
        for p in paths:
            folder = tempfile.mkdtemp(prefix="dem-jax-cache-")
            for mode in modes:
                for row in run_child(p, "off" if mode == "off" else folder):
                    row["cache"] = mode
                    runs.setdefault((row["config"], row["program"], mode), []).append(row)
                    print(
                        f"round {r} {mode:4s} {row['config']:24s} {row['program']:42s} "
                        f"compile {row.get('compile_s', float('nan')):6.1f} s  "
                        f"{row.get('error', '')}",
                        flush=True,
                    )
    rows = []
    for (cfg, prog, mode), rs in runs.items():
        ok = [x for x in rs if not x.get("error")]
        if not ok:
            rows.append(
                {
                    **{f: "" for f in FIELDS},
                    "config": cfg,
                    "program": prog,
                    "cache": mode,
                    "error": rs[0]["error"],
                    "repeats": len(rs),
                }
            )
            continue

        def med(k, ok=ok):
            return round(statistics.median(x[k] for x in ok), 2)

        rows.append(
            {
                "config": cfg,
                "program": prog,
                "cache": mode,
                "particles": ok[0]["particles"],
                "steps_per_chunk": ok[0]["steps_per_chunk"],
                "repeats": len(ok),
                "build_s": med("build_s"),
                "lower_s": med("lower_s"),
                "compile_s": med("compile_s"),
                "compile_min_s": round(min(x["compile_s"] for x in ok), 2),
                "total_s": med("total_s"),
                "error": "",
            }
        )
    load_end = loadavg()
    args.out.mkdir(parents=True, exist_ok=True)
    from bench_tradeoff import csv_text
    from tradeoff_report import atomic_write

    stem = "compile_times" if args.cache == "off" else "compile_times_cache"
    atomic_write(args.out / f"{stem}.csv", csv_text(rows, FIELDS))
    import jax

    cmd = "python " + shlex.join([os.path.relpath(sys.argv[0], ROOT)] + sys.argv[1:])
    md = [
        "# Compile time of the standard scenes",
        "",
        "Produced by `benchmarks/bench_compile.py` (see its docstring). Each config in a fresh "
        "process (cold start),",
        f"{args.repeats} processes per config, interleaved; median (and min) over them. Real "
        "measurements.",
        "",
        f"- command: `{cmd}`",
        f"- date: {date}; load average at start {load_start}, at end {load_end}",
        f"- machine: nproc = {os.cpu_count()}, CPU: {cpu_model()}; jax {jax.__version__} (cpu), "
        f"Python {platform.python_version()}",
        "- the machine (2 cores) is shared with other jobs: compile times vary by +-30 % and "
        "more under load.",
        "- build: config + scene + packing + neighbour list; lower: trace + lower to StableHLO; "
        "compile: XLA; total: the",
        "  whole process (imports, build, every program of the row's config).",
        "",
        f"- cache: {args.cache} (see the docstring)",
        "",
        "| config | program | cache | particles | steps per program | build s | lower s | "
        "compile s | compile min s | process total s | error |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        md.append(
            f"| {r['config']} | {r['program']} | {r['cache']} | {r['particles']} | "
            f"{r['steps_per_chunk']} | "
            f"{r['build_s']} | {r['lower_s']} | {r['compile_s']} | {r['compile_min_s']} | "
            f"{r['total_s']} | {r['error']} |"
        )
    md.append("")
    atomic_write(args.out / f"{stem}.md", "\n".join(md) + "\n")
    print(f"wrote {args.out / stem}.csv and .md")


if __name__ == "__main__":
    main()
