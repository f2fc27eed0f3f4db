"""Forward throughput of the DEM engine on the benchmark lattice scene, and a profile of its step.

Throughput (default mode): the scene of ``dem-jax bench lattice`` (:func:`dem_jax.bench.
bench_config`, n^3 spheres, creep normal + shear, Coulomb cap, rotation, periodic), timed like
:func:`dem_jax.bench.run_bench` (one ``make_rollout(sim, measure, steps, 1)`` jit-compiled once,
compile time apart) but each configuration compiled once and run ``--repeats`` times, the
repeats of all configurations interleaved (round r runs every configuration once: ABAB...).
Float64 and float32 run in two worker processes (``jax_enable_x64`` is process-wide, as in the
CLI); the driver sends one run at a time, so the workers never compete for the cores.

Sections of the results:

* ``scaling``: n in ``--sizes`` (and ``--extra-sizes`` with ``--extra-steps`` steps and
  ``--extra-repeats`` repeats, trapezoid only) x dtype x scheme; the log-log slope of seconds
  per step vs particles (linear cost: slope ~1).
* ``physics``: "model only what a scene requires": the same lattice with normal-only contacts
  (the ``[contact.shear]`` table removed: no shear state, no rotation, no Coulomb cap) vs the
  full physics, same n, ``--variant-steps`` steps (a normal-only simple-cubic lattice is
  unstable over long runs), capacity 12 for both (and the full physics at the default 8).
* ``neighbors``: skin 0.1 R (default) vs ``neighbors.skin = 0``. With skin 0 the engine's
  ``maybe_rebuild`` test is ``max |x - x_ref|^2 > 0``: it rebuilds (cell search + history
  re-match by partner id) at every step in which any particle moved at all, i.e. every step here.

* ``engines``: the ``neighbors``/``physics`` default scene at each git revision of
  ``--compare-engines`` (``dem_jax/`` and ``fitting/`` exported with ``git archive``; one worker
  pair per revision), interleaved: a before/after of an engine change in one run.

``--engine REV`` runs everything on the engine as committed at REV (the working tree of this
shared checkout changes under other people's hands); every row records the engine it ran.

Profile (``--profile``): the engine's own stage functions at ``--profile-n`` in isolation
(``StepParts``, ``geometry.pair_geometry``, the contact law's functions, the neighbour search's
stages, ``remap_contacts``: jit'ed micro-benchmarks on a live state; no copy of the step), the
whole step, and counts from the compiled HLO of the rollout's loop body; the generated tables
go between the markers of ``benchmarks/results/engine_profile.md`` (the text around them is
kept; ``--label`` names the block, one per label, e.g. one per engine revision).

Usage:
    python benchmarks/bench_engine.py                       # scaling + physics + neighbors
    python benchmarks/bench_engine.py --sections scaling --sizes 30 46 --steps 100 --merge
    python benchmarks/bench_engine.py --profile --engine HEAD --label HEAD
    python benchmarks/bench_engine.py --sections engines --compare-engines 64651be HEAD --merge

Writes ``benchmarks/results/engine_throughput.csv`` and ``.md`` (``--merge`` keeps the rows of
earlier runs that this run did not re-measure; every row carries its command, date and load).
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import math
import os
import re
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

from machine import loadavg, machine_info  # benchmarks/machine.py

RESULTS = Path(__file__).resolve().parent / "results"
ROOT = Path(__file__).resolve().parent.parent
FIELDS = [
    "section",
    "variant",
    "n",
    "particles",
    "dtype",
    "scheme",
    "steps",
    "capacity",
    "skin_R",
    "repeats",
    "compile_s",
    "median_s",
    "min_s",
    "particle_steps_per_s",
    "particle_steps_per_s_best",
    "contact_updates_per_s",
    "contacts_per_particle",
    "n_builds",
    "mean_normal_force_final",
    "engine",
    "date",
    "load_start",
    "load_end",
    "command",
    "cpu_median_s",
    "cpu_min_s",
    "paired_ratio_median",
]
MAIN_SIZES = (10, 16, 20, 24)  # the sizes of the "main" slope (same steps); "all" adds the rest


def _markers(label: str) -> tuple[str, str]:
    """The comments that delimit a generated profile block in engine_profile.md."""
    tag = f" {label}" if label else ""
    return (
        f"<!-- bench_engine --profile{tag}: generated, begin -->",
        f"<!-- bench_engine --profile{tag}: generated, end -->",
    )


# ----------------------------------------------------------------------------- machine


def pin_engine(rev: str) -> tuple[Path, str]:
    """Export ``dem_jax/`` and ``fitting/`` at git revision ``rev`` into a temporary folder
    (to measure a committed engine while the working tree changes); returns (folder, sha)."""
    import io
    import tarfile
    import tempfile

    sha = _short(rev)
    data = subprocess.run(
        ["git", "-C", str(ROOT), "archive", sha, "dem_jax", "fitting"],
        capture_output=True,
        check=True,
    ).stdout
    out = Path(tempfile.mkdtemp(prefix=f"dem_jax_{sha}_"))
    with tarfile.open(fileobj=io.BytesIO(data)) as tf:
        tf.extractall(out, filter="data")
    return out, sha


def _short(rev: str) -> str:
    return subprocess.check_output(
        ["git", "-C", str(ROOT), "rev-parse", "--short", rev], text=True
    ).strip()


def engine_description() -> str:
    """Which engine code runs: a pinned revision, or the working tree (HEAD + dirty flag)."""
    pinned = os.environ.get("DEM_JAX_BENCH_ENGINE")
    if pinned:
        return pinned
    try:
        sha = subprocess.check_output(
            ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], text=True
        ).strip()
        dirty = subprocess.check_output(
            ["git", "-C", str(ROOT), "status", "--porcelain", "--", "dem_jax", "fitting"],
            text=True,
        ).strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return f"working tree at {sha}" + (
        " with uncommitted changes in dem_jax/fitting" if dirty else ""
    )


def command_line() -> str:
    return "python " + shlex.join([os.path.relpath(sys.argv[0], ROOT)] + sys.argv[1:])


# ----------------------------------------------------------------------------- worker side


def _worker_config(spec: dict) -> dict:
    """The bench lattice config of a run spec (``bench_config`` plus the variants)."""
    from dem_jax import scenes
    from dem_jax.config import apply_overrides, shipped

    raw = shipped("lattice_bench")
    raw["lattice"]["n"] = spec["n"]
    raw["time"]["steps"] = spec["steps"]
    raw["time"]["record_every"] = spec["steps"]
    raw["contact"]["scheme"] = spec["scheme"]
    raw["neighbors"]["capacity"] = spec["capacity"]
    raw["neighbors"]["skin"] = spec["skin_R"]
    if spec.get("normal_only"):
        del raw["contact"]["shear"]  # no shear law: no shear state, rotation or Coulomb cap
    return scenes.resolve_config(apply_overrides(raw, spec.get("set")))


def _measure(mat, s):
    """The records of :func:`dem_jax.bench.run_bench`, plus the number of neighbour builds."""
    import jax.numpy as jnp

    act = s.contacts.delta > 0
    fn = jnp.where(act, jnp.maximum(s.contacts.normal.f, 0.0), 0.0)
    return {
        "mean_normal_force": jnp.sum(fn) / jnp.maximum(jnp.sum(act), 1),
        "contacts": jnp.sum(act),
        "overflow": s.nbrs.overflow,
        "n_builds": s.nbrs.n_builds,
    }


class Worker:
    """Compiles and runs benchmark configurations of one dtype (in its own process)."""

    def __init__(self, dtype: str):
        import jax

        jax.config.update("jax_enable_x64", dtype == "float64")
        self.dtype = dtype
        self.cache: dict = {}
        self.profile_cache: dict = {}
        jax.jit(lambda x: x + 1)(1.0).block_until_ready()  # JAX start-up outside the timings

    def run(self, spec: dict) -> dict:
        import jax
        import numpy as np

        from dem_jax import scenes
        from dem_jax.rollout import make_rollout

        key = json.dumps(spec, sort_keys=True)
        if key not in self.cache:
            cfg = _worker_config(spec)
            setup = scenes.build(cfg, dtype=np.float64 if self.dtype == "float64" else np.float32)
            fn = jax.jit(make_rollout(setup.sim, _measure, setup.steps, 1))
            t0 = time.perf_counter()
            compiled = fn.lower(setup.material, setup.system).compile()
            self.cache[key] = (compiled, setup, time.perf_counter() - t0)
        compiled, setup, t_compile = self.cache[key]
        t0, c0 = time.perf_counter(), time.process_time()
        system, rec = compiled(setup.material, setup.system)
        jax.block_until_ready(system.pos)
        seconds = time.perf_counter() - t0
        cpu = time.process_time() - c0  # all threads of the worker; less sensitive to load
        if bool(rec["overflow"][-1]):
            raise RuntimeError(f"neighbour overflow in {spec}; raise neighbors.capacity")
        p = setup.sim.scene.n
        return {
            "particles": p,
            "seconds": seconds,
            "cpu_s": cpu,
            "compile_s": t_compile,
            "contacts": int(rec["contacts"][-1]),
            "n_builds": int(rec["n_builds"][-1]),
            "mean_normal_force_final": float(rec["mean_normal_force"][-1]),
        }

    def handle(self, msg: dict) -> dict:
        if msg["cmd"] == "run":
            return self.run(msg["spec"])
        if msg["cmd"] == "piece":
            return profile_piece(self, msg["n"], msg["name"], msg["target_s"])
        if msg["cmd"] == "hlo":
            return hlo_report(msg["n"], msg["steps"], msg.get("dump"))
        raise ValueError(f"unknown command {msg['cmd']!r}")


def worker_main(dtype: str) -> None:
    w = Worker(dtype)
    out = sys.stdout
    sys.stdout = sys.stderr  # stray prints must not corrupt the protocol
    out.write("READY\n")
    out.flush()
    for line in sys.stdin:
        if not line.strip():
            continue
        try:
            res = {"ok": True, "result": w.handle(json.loads(line))}
        except Exception as exc:  # reported to the driver, which raises
            res = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
        out.write(json.dumps(res) + "\n")
        out.flush()


class WorkerPool:
    """One worker process per key ``dtype`` or ``dtype@REV`` (the engine as committed at git
    REV); ``call(key, msg)`` runs one command and waits."""

    def __init__(self, keys):
        self.procs, self.engines = {}, {}
        for key in keys:
            dt, _, rev = key.partition("@")
            env = os.environ.copy()
            if rev:
                folder, sha = pin_engine(rev)
                env["PYTHONPATH"] = os.pathsep.join(
                    [str(folder)] + [p for p in [env.get("PYTHONPATH")] if p]
                )
                env["DEM_JAX_BENCH_ENGINE"] = f"{sha} (git archive of {rev!r})"
            self.engines[key] = env.get("DEM_JAX_BENCH_ENGINE") or engine_description()
            self.procs[key] = subprocess.Popen(
                [sys.executable, str(Path(__file__).resolve()), "--worker", dt],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
                cwd=str(ROOT),
                env=env,
            )
        for key, p in self.procs.items():
            line = p.stdout.readline()
            if line.strip() != "READY":
                raise RuntimeError(f"worker {key} failed to start: {line!r}")

    def call(self, dtype: str, msg: dict) -> dict:
        p = self.procs[dtype]
        p.stdin.write(json.dumps(msg) + "\n")
        p.stdin.flush()
        line = p.stdout.readline()
        if not line:
            raise RuntimeError(f"worker {dtype} died")
        res = json.loads(line)
        if not res["ok"]:
            raise RuntimeError(f"worker {dtype}: {res['error']}")
        return res["result"]

    def close(self):
        for p in self.procs.values():
            p.stdin.close()
        for p in self.procs.values():
            p.wait(timeout=60)


# ----------------------------------------------------------------------------- throughput


def _spec(n, steps, scheme="trapezoid", capacity=8, skin_R=0.1, normal_only=False):
    return {
        "n": n,
        "steps": steps,
        "scheme": scheme,
        "capacity": capacity,
        "skin_R": skin_R,
        "normal_only": normal_only,
    }


def plan(args) -> list[tuple[str, str, str, dict, int]]:
    """(section, variant, dtype, spec, repeats) of every configuration to time."""
    out = []
    if "scaling" in args.sections:
        for n in args.sizes:
            for dt in args.dtypes:
                for sc in args.schemes:
                    out.append(("scaling", "full", dt, _spec(n, args.steps, sc), args.repeats))
        for n in args.extra_sizes:
            for dt in args.dtypes:
                spec = _spec(n, args.extra_steps, "trapezoid")
                out.append(("scaling", "full", dt, spec, args.extra_repeats))
    n, st = args.variant_n, args.variant_steps
    if "physics" in args.sections:
        for dt in args.dtypes:
            out.append(
                (
                    "physics",
                    "normal-only cap12",
                    dt,
                    _spec(n, st, capacity=12, normal_only=True),
                    args.repeats,
                )
            )
            out.append(("physics", "full cap12", dt, _spec(n, st, capacity=12), args.repeats))
            out.append(("physics", "full cap8", dt, _spec(n, st), args.repeats))
    if "neighbors" in args.sections:
        for dt in args.dtypes:
            out.append(("neighbors", "skin 0.1R", dt, _spec(n, st), args.repeats))
            out.append(("neighbors", "skin 0", dt, _spec(n, st, skin_R=0.0), args.repeats))
    if "engines" in args.sections:
        for dt in args.dtypes:
            for rev in args.compare_engines:
                label = f"engine {_short(rev)}"
                out.append(("engines", label, f"{dt}@{rev}", _spec(n, st), args.repeats))
    return out


def run_throughput(args) -> list[dict]:
    configs = plan(args)
    load_start = loadavg()
    date = datetime.datetime.now().isoformat(timespec="seconds")
    pool = WorkerPool(sorted({c[2] for c in configs}))
    times: dict[int, list] = {i: [] for i in range(len(configs))}
    cpus: dict[int, list] = {i: [] for i in range(len(configs))}
    info: dict[int, dict] = {}
    try:
        for r in range(max(c[4] for c in configs)):
            for i, (section, variant, key, spec, reps) in enumerate(configs):
                if r >= reps:
                    continue
                res = pool.call(key, {"cmd": "run", "spec": spec})
                times[i].append(res["seconds"])
                cpus[i].append(res["cpu_s"])
                info[i] = res
                print(
                    f"round {r} {section:9s} {variant:18s} n={spec['n']:3d} {key} "
                    f"{spec['scheme']:11s} {res['seconds']:8.3f} s  builds {res['n_builds']}",
                    flush=True,
                )
    finally:
        pool.close()
    load_end = loadavg()
    cmd = command_line()
    rows = []
    # engines: per round, time of the first revision / time of this one (same round, so the
    # same load), median over rounds: steadier than ratios of medians on a loaded machine
    first = {}
    for i, (section, _v, key, _spec, _reps) in enumerate(configs):
        if section == "engines":
            first.setdefault(key.partition("@")[0], i)
    for i, (section, variant, key, spec, _reps) in enumerate(configs):
        res, ts = info[i], times[i]
        dt = key.partition("@")[0]
        p, steps = res["particles"], spec["steps"]
        med, best = statistics.median(ts), min(ts)
        rows.append(
            {
                "section": section,
                "variant": variant,
                "n": spec["n"],
                "particles": p,
                "dtype": dt,
                "scheme": spec["scheme"],
                "steps": steps,
                "capacity": spec["capacity"],
                "skin_R": spec["skin_R"],
                "repeats": len(ts),
                "compile_s": round(res["compile_s"], 3),
                "median_s": round(med, 4),
                "min_s": round(best, 4),
                "particle_steps_per_s": float(f"{p * steps / med:.4g}"),
                "particle_steps_per_s_best": float(f"{p * steps / best:.4g}"),
                "contact_updates_per_s": float(f"{res['contacts'] / 2 * steps / med:.4g}"),
                "contacts_per_particle": round(res["contacts"] / p, 3),
                "n_builds": res["n_builds"],
                "mean_normal_force_final": res["mean_normal_force_final"],
                "engine": pool.engines[key],
                "date": date,
                "load_start": load_start,
                "load_end": load_end,
                "command": cmd,
                "cpu_median_s": round(statistics.median(cpus[i]), 4),
                "cpu_min_s": round(min(cpus[i]), 4),
                "paired_ratio_median": (
                    round(statistics.median(_per_round(times[first[dt]], ts)), 3)
                    if section == "engines"
                    else ""
                ),
            }
        )
    return rows


def _per_round(base: list, ts: list) -> list:
    """base[r] / ts[r]: the speed-up within each round (same load)."""
    return [a / b for a, b in zip(base, ts, strict=True)]


def _key(r):
    return (r["section"], r["variant"], int(r["n"]), r["dtype"], r["scheme"], int(r["steps"]))


def read_csv(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def slope(rows, key="median_s") -> float | None:
    """Least-squares slope of log(seconds per step) vs log(particles)."""
    pts = [
        (math.log(float(r["particles"])), math.log(float(r[key]) / float(r["steps"]))) for r in rows
    ]
    if len({x for x, _ in pts}) < 2:
        return None
    mx = sum(x for x, _ in pts) / len(pts)
    my = sum(y for _, y in pts) / len(pts)
    sxx = sum((x - mx) ** 2 for x, _ in pts)
    return sum((x - mx) * (y - my) for x, y in pts) / sxx


def _cpu(r, key) -> str:
    v = r.get(key)
    return "" if v in (None, "") else _g(v, ".4f")


def _g(x, fmt=".3g"):
    return format(float(x), fmt)


def reading(rows) -> list[str]:
    """A few ratios computed from the rows, as text: median-based (best-run-based)."""

    def get(section, variant, dtype, n=None, scheme="trapezoid"):
        for r in rows:
            if (
                r["section"] == section
                and r["variant"] == variant
                and r["dtype"] == dtype
                and r["scheme"] == scheme
                and (n is None or int(r["n"]) == n)
            ):
                return float(r["particle_steps_per_s"]), float(r["particle_steps_per_s_best"])
        return None

    def ratio(a, b):
        return f"{a[0] / b[0]:.2f}x ({a[1] / b[1]:.2f}x)"

    out = [
        "",
        "Reading (ratios of particle-steps/s from the medians, in brackets from the best runs; "
        "the machine's",
        "occasional fast phase makes single best runs unrepresentative, the medians are the "
        "safer figure):",
        "",
    ]
    f64, f32 = get("scaling", "full", "float64", 20), get("scaling", "full", "float32", 20)
    if f64 and f32:
        out.append(f"- float32 / float64 at n = 20 (trapezoid): {ratio(f32, f64)}.")
    for dt in ("float64", "float32"):
        sc = [
            r
            for r in rows
            if r["section"] == "scaling" and r["dtype"] == dt and r["scheme"] == "trapezoid"
        ]
        if len(sc) >= 2:
            lo = min(sc, key=lambda r: int(r["particles"]))
            hi = max(sc, key=lambda r: int(r["particles"]))
            a = get("scaling", "full", dt, int(lo["n"]))
            b = get("scaling", "full", dt, int(hi["n"]))
            out.append(
                f"- {dt}: particle-steps/s at {lo['particles']} particles is {ratio(a, b)} that "
                f"at {hi['particles']}: cost per particle grows with size (cache, not algorithm; "
                "engine_profile.md)."
            )
    for dt in ("float64", "float32"):
        a = get("physics", "normal-only cap12", dt)
        b = get("physics", "full cap12", dt)
        c = get("physics", "full cap8", dt)
        if a and b:
            out.append(
                f"- {dt}: normal-only is {ratio(a, b)} the full physics at capacity 12"
                + (f"; 12 slots take {ratio(c, b)} the time of 8." if c else ".")
            )
        a, b = get("neighbors", "skin 0.1R", dt), get("neighbors", "skin 0", dt)
        if a and b:
            out.append(f"- {dt}: the 0.1 R skin is {ratio(a, b)} rebuilding every step (skin 0).")
    return out if len(out) > 4 else []


def throughput_md(rows: list[dict], info: dict, main_sizes=MAIN_SIZES) -> str:
    md = [
        "# Engine forward throughput (benchmark lattice scene)",
        "",
        "Scene of `dem-jax bench lattice` (n^3 spheres R = 1 mm, simple cubic at 0.99 x 2R,",
        "periodic, 6 contacts per particle, creep normal + shear with 2 Kelvin units, Coulomb",
        "mu = 0.5, rotation, dt = 1e-5 s, capacity 8, skin 0.1 R). Timed as",
        "`dem_jax.bench.run_bench` does (one `make_rollout(sim, measure, steps, 1)`, jit-compiled",
        "once, compile apart), but each configuration compiled once and run `repeats` times, the",
        "repeats of all configurations interleaved (ABAB); float64 and float32 in two worker",
        "processes (x64 is process-wide). particle-steps/s and contact updates/s (active pairs,",
        "each once, x steps / s) from the median; `best` from the fastest run.",
        "Produced by `benchmarks/bench_engine.py`.",
        "",
        f"- machine: nproc = {info['nproc']}, CPU: {info['cpu']}; jax {info['jax']} "
        f"({info['backend']}), numpy {info['numpy']}, Python {info['python']}",
    ]
    runs = {}
    for r in rows:
        runs.setdefault((r["command"], r["date"]), r)
    for (cmd, date), r in runs.items():
        md.append(
            f"- run {date}: `{cmd}`; engine: {r.get('engine') or 'unknown'}; load average at "
            f"start {r['load_start']}, at end {r['load_end']}"
        )
    md += [
        "- The machine (2 cores) was shared with other jobs during these runs: expect +-20 %",
        "  between runs and occasional 1.8x swings; compare rows of one run (same date).",
        "",
        "## Scaling",
        "",
        "CPU s: the worker's CPU time (`time.process_time`; steadier than the wall time on a",
        "loaded machine; empty for runs before it was recorded).",
        "",
        "| n | particles | dtype | scheme | steps | particle-steps/s | best | contact updates/s "
        "| median s | min s | CPU s median | CPU s min | compile s | builds | engine |",
        "|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    sc = [r for r in rows if r["section"] == "scaling"]
    sc.sort(key=lambda r: (r["dtype"], r["scheme"], int(r["n"])))
    for r in sc:
        md.append(
            f"| {r['n']} | {r['particles']} | {r['dtype']} | {r['scheme']} | {r['steps']} | "
            f"{_g(r['particle_steps_per_s'])} | {_g(r['particle_steps_per_s_best'])} | "
            f"{_g(r['contact_updates_per_s'])} | {_g(r['median_s'], '.4f')} | "
            f"{_g(r['min_s'], '.4f')} | {_cpu(r, 'cpu_median_s')} | {_cpu(r, 'cpu_min_s')} | "
            f"{_g(r['compile_s'], '.2f')} | {r['n_builds']} | "
            f"{(r.get('engine') or '').split(' ')[0]} |"
        )
    md += [
        "",
        "Log-log slope of (median seconds / step) vs particles (1 = linear cost):",
        "",
        "| dtype | scheme | sizes | slope (median) | slope (min) |",
        "|---|---|---|---:|---:|",
    ]
    groups = {}
    for r in sc:
        groups.setdefault((r["dtype"], r["scheme"]), []).append(r)
    for (dt, scheme), g in sorted(groups.items()):
        main = [r for r in g if int(r["n"]) in main_sizes]
        for label, sel in (("main", main), ("all", g)):
            s = slope(sel)
            if s is None or (label == "all" and len(sel) == len(main)):
                continue
            ns = ", ".join(str(r["n"]) for r in sel)
            md.append(f"| {dt} | {scheme} | n = {ns} | {s:.2f} | {slope(sel, 'min_s'):.2f} |")

    def ratio_table(section, base, title, note):
        sel = [r for r in rows if r["section"] == section]
        if not sel:
            return []
        if section == "engines":
            return engines_table(sel, title, note)
        out = [
            "",
            f"## {title}",
            "",
            note,
            "",
            "| variant | dtype | n | steps | capacity | skin / R | particle-steps/s | best | "
            f"median s | min s | builds | speed-up vs {base} (median; min) |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in sorted(sel, key=lambda r: (r["dtype"], r["variant"])):
            ref = [b for b in sel if b["variant"] == base and b["dtype"] == r["dtype"]]
            sp = ""
            if ref:
                b = ref[0]
                sp = (
                    f"{float(b['median_s']) / float(r['median_s']):.2f}; "
                    f"{float(b['min_s']) / float(r['min_s']):.2f}"
                )
            out.append(
                f"| {r['variant']} | {r['dtype']} | {r['n']} | {r['steps']} | {r['capacity']} | "
                f"{r['skin_R']} | {_g(r['particle_steps_per_s'])} | "
                f"{_g(r['particle_steps_per_s_best'])} | {_g(r['median_s'], '.4f')} | "
                f"{_g(r['min_s'], '.4f')} | {r['n_builds']} | {sp} |"
            )
        return out

    def engines_table(sel, title, note):
        out = ["", f"## {title}", "", note, ""]
        by_run = {}
        for r in sel:
            by_run.setdefault(r["date"], []).append(r)
        for date, rs in sorted(by_run.items()):
            base = rs[0]["variant"]
            out += [
                f"Run {date} (load average at start {rs[0]['load_start']}, at end "
                f"{rs[0]['load_end']}); speed-ups vs {base} of the same run:",
                "",
                "| variant | dtype | n | steps | particle-steps/s | best | median s | min s | "
                "CPU s median | CPU s min | builds | speed-up (median; min) | speed-up CPU "
                "(median; min) | per-round speed-up, median |",
                "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
            ]
            for r in sorted(rs, key=lambda r: r["dtype"]):
                b = next(x for x in rs if x["variant"] == base and x["dtype"] == r["dtype"])
                cpu = r.get("cpu_median_s") not in (None, "")

                def q(key, b=b, r=r):
                    return f"{float(b[key]) / float(r[key]):.2f}"

                out.append(
                    f"| {r['variant']} | {r['dtype']} | {r['n']} | {r['steps']} | "
                    f"{_g(r['particle_steps_per_s'])} | {_g(r['particle_steps_per_s_best'])} | "
                    f"{_g(r['median_s'], '.4f')} | {_g(r['min_s'], '.4f')} | "
                    + (
                        f"{_g(r['cpu_median_s'], '.4f')} | {_g(r['cpu_min_s'], '.4f')} | "
                        if cpu
                        else " | | "
                    )
                    + f"{r['n_builds']} | {q('median_s')}; {q('min_s')} | "
                    + (f"{q('cpu_median_s')}; {q('cpu_min_s')}" if cpu else "")
                    + f" | {r.get('paired_ratio_median') or ''} |"
                )
            out.append("")
        return out

    md += reading(rows)
    md += ratio_table(
        "physics",
        "full cap12",
        "Model only what a scene requires: normal-only vs full physics",
        "normal-only: the `[contact.shear]` table removed from the config dict, so the scene has "
        "no shear state,\nno rotation and no Coulomb cap (the compiled step does none of it). "
        "Few steps and capacity 12:\na frictionless simple-cubic lattice is unstable over long "
        "runs. `full cap8` is the default capacity\n(the cost of 4 more, mostly empty, slots).",
    )
    md += ratio_table(
        "engines",
        next((r["variant"] for r in rows if r["section"] == "engines"), ""),
        "Engine revisions",
        "The default scene at each git revision of `dem_jax/` (exported with `git archive`), "
        "interleaved in one run.",
    )
    md += ratio_table(
        "neighbors",
        "skin 0",
        "Neighbour policy: Verlet skin vs rebuilding every step",
        "skin 0: `neighbors.skin = 0`; `maybe_rebuild` then rebuilds whenever any particle "
        "moved at all (here:\nevery step, `builds` = steps + 1 with the allocation), each "
        "rebuild a cell search plus the\nhistory re-match by partner id (`remap_contacts`). "
        "skin 0.1 R: no rebuild in these runs\n(`builds` = 1, the allocation); the displacement "
        "check runs every step.",
    )
    return "\n".join(md) + "\n"


# ----------------------------------------------------------------------------- profile


def _live_state(n: int):
    """Bench setup at n, advanced 20 steps (contacts carry history), and its prepared material."""
    import jax
    import numpy as np

    from dem_jax import scenes
    from dem_jax.bench import bench_config
    from dem_jax.rollout import make_rollout
    from dem_jax.simulate import prepare

    x64 = jax.config.jax_enable_x64
    setup = scenes.build(bench_config(n, 20), dtype=np.float64 if x64 else np.float32)
    sys_, _ = jax.jit(make_rollout(setup.sim, lambda m, s: (), 20, 1))(setup.material, setup.system)
    prep = jax.jit(lambda m: prepare(setup.sim.scene, m))(setup.material)
    return setup, jax.block_until_ready(sys_), prep


def profile_pieces(setup, sys0, prep) -> dict:
    """name -> (function, args): the engine's own stage functions, each on the arrays the
    previous stages produced from a live state (precomputed).

    No copy of the step: the pieces are ``simulate.StepParts`` (maybe_rebuild,
    particle_forces), :func:`dem_jax.geometry.pair_geometry`, the contact law's functions
    (``contacts.reset``, ``contacts.scalar_step``, ``contacts.pair_law``), the neighbour
    search's stages (``neighbors.cell_order``, ``neighbors.build_cell``, the factory's
    ``build``) and ``simulate.remap_contacts``, so an engine change shows here as it is.
    """
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dem_jax import contacts as ct
    from dem_jax import neighbors as nb
    from dem_jax.geometry import pair_geometry, slot_partners
    from dem_jax.rollout import make_rollout
    from dem_jax.simulate import remap_contacts

    sim = setup.sim
    scene, parts = sim.scene, sim.parts
    dt, p_count = scene.dt, scene.n
    dtype = sys0.pos.dtype
    rad = jnp.asarray(scene.radius).astype(dtype)
    box = np.asarray(scene.box, float)
    r_max = float(np.max(scene.radius))
    s, cs = sys0, sys0.contacts
    w_half = s.omega  # the live state's spins and velocities stand in for the half-step ones

    lo_t = None if s.pos_lo is None else s.pos_lo.T  # float32: compensated positions

    def geometry(j, valid, pos_t, lo_t, vel_t, spin):
        return pair_geometry(
            pos_t, j, valid, rad, box, scene.periodic, lo_t=lo_t, vel_t=vel_t, spin=spin, store=True
        )

    def particle_forces(c, nbrs, pos, pos_lo, vel, spin):
        return parts.particle_forces(prep, c, nbrs, rad, pos, pos_lo, vel, spin)

    def pair_law(c, n, overlap, v_rel, active):
        return ct.pair_law(prep.normal, prep.shear, c, n, overlap, v_rel, active, dt, prep.mu)

    def rebuild(pos, nbrs):
        return sim.neighbor_fns.build(pos, rad, nbrs)

    def remap(old_idx, new_idx, c):
        return remap_contacts(old_idx, new_idx, c, p_count)

    def cell_order(pos):
        return nb.cell_order(pos, s.nbrs.grid, box, scene.periodic)

    def build_cell(pos, nbrs):
        return nb.build_cell(pos, rad, nbrs, box, scene.periodic, scene.skin, r_max)

    roll = make_rollout(sim, lambda m, x: (), 20, 1)

    def steps20(mat, x):
        return roll(mat, x)[0]

    # The chain of intermediates, evaluated once (jit'ed) to feed the pieces.
    jj = jax.jit
    j, valid = jj(slot_partners, static_argnums=1)(s.nbrs.idx, p_count)
    g = jj(geometry)(j, valid, s.pos.T, lo_t, s.vel.T, w_half)
    state = jj(ct.reset)(cs, g.active)
    du_n = jnp.where(g.active, g.overlap - state.delta, 0.0)
    v_t = g.v_rel - ct.dot(g.v_rel, g.normal) * g.normal
    old_t = state.shear  # the engine projects it to the contact plane first: same cost
    new_nbrs = jj(rebuild)(s.pos, s.nbrs)

    def normal_step(st, du):
        return ct.scalar_step(prep.normal, st, du, False)

    def shear_step(st, du):
        return ct.scalar_step(prep.shear, st, du, False, lead=1)

    tri_a = jnp.ones(TRIAD_ELEMENTS, dtype)
    tri_b = jnp.full(TRIAD_ELEMENTS, 0.5, dtype)
    return {
        TRIAD: (lambda a, b: 1.5 * a + b, (tri_a, tri_b)),
        "maybe_rebuild: check + cond (not taken)": (
            parts.maybe_rebuild,
            (s.pos, s.nbrs, cs, rad),
        ),
        "pair geometry (geometry.pair_geometry, stored: n, overlap, v_rel)": (
            geometry,
            (j, valid, s.pos.T, lo_t, s.vel.T, w_half),
        ),
        "contact reset (contacts.reset)": (ct.reset, (cs, g.active)),
        "normal creep step (contacts.scalar_step)": (normal_step, (state.normal, du_n)),
        "shear creep step (contacts.scalar_step, lead 1)": (shear_step, (old_t, v_t * dt)),
        "pair_law as one function (contacts.pair_law)": (
            pair_law,
            (cs, g.normal, g.overlap, g.v_rel, g.active),
        ),
        "particle forces (StepParts.particle_forces: geometry + pair_law + slot sums)": (
            particle_forces,
            (cs, s.nbrs, s.pos, s.pos_lo, s.vel, w_half),
        ),
        "whole step, one call (jit(sim.step))": (lambda x: sim.step(prep, x), (s,)),
        RSTEP: (steps20, (setup.material, s)),
        "neighbour rebuild (cell search, neighbor_fns.build)": (rebuild, (s.pos, s.nbrs)),
        "cell search: cell order stage (neighbors.cell_order)": (cell_order, (s.pos,)),
        "cell search: all stages (neighbors.build_cell)": (build_cell, (s.pos, s.nbrs)),
        "history re-match (simulate.remap_contacts)": (remap, (s.nbrs.idx, new_nbrs.idx, cs)),
        "rebuild + re-match (taken branch)": (
            lambda p, n_, c: (lambda new: (new, remap(n_.idx, new.idx, c)))(rebuild(p, n_)),
            (s.pos, s.nbrs, cs),
        ),
    }


def profile_piece(worker: Worker, n: int, name: str, target_s: float) -> dict:
    import jax

    entry = _profile_entry(worker, n)
    fn, args = entry["pieces"][name]
    if name not in entry["compiled"]:
        t0 = time.perf_counter()
        c = jax.jit(fn).lower(*args).compile()
        jax.block_until_ready(c(*args))
        entry["compiled"][name] = (c, time.perf_counter() - t0)
    c, t_c = entry["compiled"][name]
    t0 = time.perf_counter()
    jax.block_until_ready(c(*args))
    first = time.perf_counter() - t0
    calls = max(3, min(200, int(target_s / max(first, 1e-6))))
    ts = []
    for _ in range(calls):
        t0 = time.perf_counter()
        jax.block_until_ready(c(*args))
        ts.append(time.perf_counter() - t0)
    scale = 20.0 if "/ 20" in name else 1.0
    m = c.memory_analysis()
    return {
        "io_bytes": (m.argument_size_in_bytes + m.output_size_in_bytes) / scale,
        "median_ms": 1e3 * statistics.median(ts) / scale,
        "min_ms": 1e3 * min(ts) / scale,
        "calls": calls,
        "compile_s": t_c,
    }


# HLO text of XLA:CPU: computations "%name (params) -> type {", instructions
# "  [ROOT] %name = type opcode(operands), attrs".
_COMP = re.compile(r"^(ENTRY )?%(\S+) \((.*)\) -> (.*) \{\s*$")
_INSTR = re.compile(r"^\s+(?:ROOT )?%(\S+) = (.*)$")
_BYTES = {
    "f64": 8,
    "s64": 8,
    "u64": 8,
    "f32": 4,
    "s32": 4,
    "u32": 4,
    "pred": 1,
    "f16": 2,
    "bf16": 2,
    "s8": 1,
    "u8": 1,
    "s16": 2,
    "u16": 2,
}


_SHAPE = r"\b(" + "|".join(_BYTES) + r")\[([\d,]*)\]"


def _shape_bytes(text: str) -> int:
    total = 0
    for dt, dims in re.findall(_SHAPE, text):
        size = 1
        for d in filter(None, dims.split(",")):
            size *= int(d)
        total += _BYTES[dt] * size
    return total


def _split_type(rest: str) -> tuple[str, str]:
    """'type opcode(...)...' -> (type, remainder starting at the opcode)."""
    if rest.startswith("("):
        depth = 0
        for i, ch in enumerate(rest):
            depth += ch == "("
            depth -= ch == ")"
            if depth == 0:
                return rest[: i + 1], rest[i + 1 :].lstrip()
    ty, _, tail = rest.partition(" ")
    return ty, tail


def parse_hlo(text: str) -> tuple[dict, str]:
    """{computation: {"params": str, "instrs": [(name, opcode, type, line)]}}, entry name."""
    comps, cur, entry = {}, None, None
    for line in text.splitlines():
        m = _COMP.match(line)
        if m:
            cur = m.group(2)
            comps[cur] = {"params": m.group(3), "instrs": []}
            if m.group(1):
                entry = cur
            continue
        if cur is None:
            continue
        if line.startswith("}"):
            cur = None
            continue
        m = _INSTR.match(line)
        if m:
            ty, tail = _split_type(m.group(2))
            opcode = tail.split("(", 1)[0].strip()
            comps[cur]["instrs"].append((m.group(1), opcode, ty, line))
    return comps, entry


def _called(line: str, key: str) -> list[str]:
    m = re.search(key + r"=\{?([^}\s,]+(?:, %[^}\s,]+)*)\}?", line)
    return [c.strip().lstrip("%") for c in m.group(1).split(",")] if m else []


def _fused_opcodes(comps, name, seen=None) -> dict:
    """Opcode histogram inside a fused computation (and the fusions nested in it)."""
    hist: dict = {}
    for _, op, _, line in comps.get(name, {"instrs": []})["instrs"]:
        hist[op] = hist.get(op, 0) + 1
        for sub in _called(line, "calls"):
            for k, v in _fused_opcodes(comps, sub).items():
                hist[k] = hist.get(k, 0) + v
    return hist


def loop_stats(comps: dict, body: str) -> dict:
    """Kernels of one while body: top-level opcodes, opcodes inside its fusions, bytes."""
    top, inner, kinds = {}, {}, {}
    out_b = in_b = 0
    conds = []
    for _, op, ty, line in comps[body]["instrs"]:
        top[op] = top.get(op, 0) + 1
        if op in ("parameter", "get-tuple-element", "tuple", "constant", "bitcast"):
            continue
        out_b += _shape_bytes(ty)
        if op == "fusion":
            k = re.search(r"kind=(\w+)", line)
            kinds[k.group(1) if k else "?"] = kinds.get(k.group(1) if k else "?", 0) + 1
            for sub in _called(line, "calls"):
                in_b += _shape_bytes(comps[sub]["params"])
                for kk, v in _fused_opcodes(comps, sub).items():
                    inner[kk] = inner.get(kk, 0) + v
        if op == "conditional":
            conds.append(
                _called(line, "branch_computations")
                or _called(line, "true_computation") + _called(line, "false_computation")
            )
    return {
        "top": top,
        "inner": inner,
        "fusion_kinds": kinds,
        "out_bytes": out_b,
        "fusion_in_bytes": in_b,
        "conditionals": conds,
    }


def analyse_hlo(text: str, steps: int, particles: int, slots: int) -> dict:
    """Loop-body statistics of a compiled rollout (the while loop with ``steps`` trips)."""
    comps, entry = parse_hlo(text)
    whiles = []

    def visit(name, depth):
        for _, op, _, line in comps[name]["instrs"]:
            if op == "while":
                body = _called(line, "body")[0]
                trip = re.search(r'"known_trip_count":\{"n":"(\d+)"', line)
                whiles.append((body, int(trip.group(1)) if trip else None, depth))
                visit(body, depth + 1)
            for sub in (
                _called(line, "branch_computations")
                + _called(line, "true_computation")
                + _called(line, "false_computation")
            ):
                visit(sub, depth + 1)

    visit(entry, 0)
    body = next((b for b, t, _ in whiles if t == steps), None)
    if body is None:  # the biggest loop body
        body = max(whiles, key=lambda w: len(comps[w[0]]["instrs"]))[0]
    st = loop_stats(comps, body)
    # fusions that read slot-sized gathered arrays, and that recompute the minimum image
    ps = f"[{particles * slots}"
    reading, rounding = 0, 0
    for _, op, _, line in comps[body]["instrs"]:
        if op != "fusion":
            continue
        sub = _called(line, "calls")[0]
        reading += ps in comps[sub]["params"]
        rounding += any(k.startswith("round-nearest") for k in _fused_opcodes(comps, sub))
    st["fusions_reading_gathered"] = reading
    st["fusions_with_round"] = rounding
    branches = []
    for br in st["conditionals"]:
        branches.append([{"name": b, **loop_stats(comps, b)} for b in br])
    return {
        "particles": particles,
        "steps": steps,
        "loop_body": body,
        "whiles": whiles,
        "body": st,
        "branches": branches,
        "hlo_lines": len(text.splitlines()),
    }


def hlo_report(n: int, steps: int, dump: str | None) -> dict:
    """The engine's rollout of ``steps`` steps at n, compiled; its loop body analysed."""
    import jax

    from dem_jax.rollout import make_rollout

    setup, sys0, _ = _live_state(n)
    fn = jax.jit(make_rollout(setup.sim, lambda m, s: (), steps, 1))
    text = fn.lower(setup.material, sys0).compile().as_text()
    if dump:
        Path(dump).write_text(text)
    return analyse_hlo(text, steps, setup.sim.scene.n, sys0.nbrs.idx.shape[1])


def _profile_entry(worker: Worker, n: int) -> dict:
    if n not in worker.profile_cache:
        setup, sys0, prep = _live_state(n)
        worker.profile_cache[n] = {
            "pieces": profile_pieces(setup, sys0, prep),
            "compiled": {},
            "sys0": sys0,
            "radius": setup.sim.scene.radius,
        }
    return worker.profile_cache[n]


def run_profile(args) -> None:
    load_start = loadavg()
    date = datetime.datetime.now().isoformat(timespec="seconds")
    pool = WorkerPool(args.dtypes)
    res: dict = {}
    try:
        # piece names from a throw-away call (cheap: the state is cached in the worker)
        first = "whole step, one call (jit(sim.step))"
        for dt in args.dtypes:
            pool.call(dt, {"cmd": "piece", "n": args.profile_n, "name": first, "target_s": 0.05})
        for r in range(args.repeats):
            for name in PIECE_ORDER:
                for dt in args.dtypes:
                    out = pool.call(
                        dt,
                        {
                            "cmd": "piece",
                            "n": args.profile_n,
                            "name": name,
                            "target_s": args.piece_seconds,
                        },
                    )
                    res.setdefault((name, dt), []).append(out)
                    print(f"round {r} {dt} {name:55s} {out['median_ms']:9.3f} ms", flush=True)
        hlo = {}
        for dt in args.dtypes:
            hlo[dt] = pool.call(
                dt,
                {
                    "cmd": "hlo",
                    "n": args.profile_n,
                    "steps": 50,
                    "dump": args.hlo_dump and f"{args.hlo_dump}.{dt}.hlo",
                },
            )
    finally:
        pool.close()
    load_end = loadavg()
    info = machine_info()
    text = profile_md(res, hlo, args, info, date, load_start, load_end)
    path = args.out / "engine_profile.md"
    old = path.read_text() if path.exists() else ""
    begin, end = _markers(args.label)
    block = f"{begin}\n{text}{end}"
    if begin in old and end in old:
        a, rest = old.split(begin, 1)
        _, b = rest.split(end, 1)
        new = a + block + b
    else:
        new = (old or "# Engine profile\n") + "\n" + block + "\n"
    path.write_text(new)
    if args.raw:
        raw = {"pieces": {f"{k[0]} | {k[1]}": v for k, v in res.items()}, "hlo": hlo}
        Path(args.raw).write_text(json.dumps(raw, indent=1))
    print(f"wrote {path}")


RSTEP = "whole step in the rollout (scan of 20) / 20"
TRIAD = "reference: triad 1.5 a + b over 2^23 elements"
TRIAD_ELEMENTS = 2**23
PIECE_ORDER = [
    TRIAD,
    "maybe_rebuild: check + cond (not taken)",
    "pair geometry (geometry.pair_geometry, stored: n, overlap, v_rel)",
    "contact reset (contacts.reset)",
    "normal creep step (contacts.scalar_step)",
    "shear creep step (contacts.scalar_step, lead 1)",
    "pair_law as one function (contacts.pair_law)",
    "particle forces (StepParts.particle_forces: geometry + pair_law + slot sums)",
    "whole step, one call (jit(sim.step))",
    RSTEP,
    "neighbour rebuild (cell search, neighbor_fns.build)",
    "cell search: cell order stage (neighbors.cell_order)",
    "cell search: all stages (neighbors.build_cell)",
    "history re-match (simulate.remap_contacts)",
    "rebuild + re-match (taken branch)",
]
# a step without rebuild: the rebuild check, then the particle forces (the rest of the step is
# the kicks and the drift)
STEP_PIECES = [PIECE_ORDER[1], PIECE_ORDER[7]]


_SKIP = {"parameter", "get-tuple-element", "tuple", "constant", "bitcast"}


def _kernels(h) -> int:
    return sum(v for k, v in h["body"]["top"].items() if k not in _SKIP)


def _traffic(h) -> int:
    """Bytes per step of the loop body: kernel outputs written + fusion parameters read."""
    return h["body"]["out_bytes"] + h["body"]["fusion_in_bytes"]


def profile_md(res, hlo, args, info, date, load_start, load_end) -> str:
    dts = args.dtypes
    med = {k: statistics.median(x["median_ms"] for x in v) for k, v in res.items()}
    best = {k: min(x["min_ms"] for x in v) for k, v in res.items()}
    p = hlo[dts[0]]["particles"]
    lines = [
        f"Generated by `{command_line()}` on {date} (engine: {engine_description()}); load "
        f"average at start {load_start}, at "
        f"end {load_end}; nproc = {info['nproc']}, CPU: {info['cpu']}, jax {info['jax']} "
        f"({info['backend']}).",
        "",
        f"### Pieces of one step in isolation (n = {args.profile_n}, {p} particles, 8 slots)",
        "",
        "Each piece is one of the engine's own functions, jit-compiled on its own and called on "
        "precomputed inputs\nfrom a live state (20 steps into the run); ms per call: median "
        "over rounds of the per-round median "
        f"(rounds interleaved over pieces and dtypes, {args.repeats} rounds), and the minimum. "
        "`share` is\nthe median over the whole step in the rollout. MB in+out: the piece's "
        "arguments + outputs (`memory_analysis`),\nthe least traffic it can have; GB/s: that "
        "over the min time (the triad's is the machine's streaming rate).",
        "",
        "| piece | "
        + " | ".join(f"{d} ms | {d} min | {d} share | {d} MB in+out | {d} GB/s" for d in dts)
        + " |",
        "|---|" + "---:|---:|---:|---:|---:|" * len(dts),
    ]
    io = {k: v[-1]["io_bytes"] for k, v in res.items()}
    whole = {d: med[(RSTEP, d)] for d in dts}
    for name in PIECE_ORDER:
        cells = []
        for d in dts:
            cells.append(
                f"{med[(name, d)]:.3f} | {best[(name, d)]:.3f} | "
                f"{100 * med[(name, d)] / whole[d]:.0f}% | {io[(name, d)] / 1e6:.2f} | "
                f"{io[(name, d)] / 1e6 / best[(name, d)]:.1f}"
            )
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    cells = []
    for d in dts:
        s = sum(med[(k, d)] for k in STEP_PIECES)
        sb = sum(best[(k, d)] for k in STEP_PIECES)
        mb = sum(io[(k, d)] for k in STEP_PIECES) / 1e6
        cells.append(f"{s:.3f} | {sb:.3f} | {100 * s / whole[d]:.0f}% | {mb:.2f} | {mb / sb:.1f}")
    lines.append(
        "| maybe_rebuild + particle forces (a step without rebuild, less kicks and drift) | "
        + " | ".join(cells)
        + " |"
    )
    lines += [
        "",
        "### Compiled loop body (XLA:CPU HLO of the rollout, 50 steps)",
        "",
        "Counts over the while body of the step loop (`known_trip_count` 50): top-level "
        "instructions (each fusion\nor unfused op is one kernel / one pass over memory), the "
        "ops inside its fusions, and the bytes\nwritten by the kernels (outputs) and read by "
        "the fusions (parameters) per step.",
        "",
        "| | " + " | ".join(dts) + " |",
        "|---|" + "---:|" * len(dts),
    ]

    def row(label, f):
        lines.append(f"| {label} | " + " | ".join(str(f(hlo[d])) for d in dts) + " |")

    def top(h, op):
        return h["body"]["top"].get(op, 0)

    def inner(h, op):
        return h["body"]["inner"].get(op, 0)

    skip = {"parameter", "get-tuple-element", "tuple", "constant", "bitcast"}
    row("kernels (top-level ops, less parameter/tuple/constant/bitcast)", _kernels)
    row("fusions", lambda h: top(h, "fusion"))
    row(
        "fusion kinds",
        lambda h: ", ".join(f"{k} {v}" for k, v in sorted(h["body"]["fusion_kinds"].items())),
    )
    for op in (
        "copy",
        "transpose",
        "gather",
        "scatter",
        "reduce",
        "conditional",
        "sort",
        "custom-call",
    ):
        row(f"unfused `{op}`", lambda h, op=op: top(h, op))
    for op in (
        "gather",
        "transpose",
        "copy",
        "reduce",
        "dynamic-slice",
        "concatenate",
        "broadcast",
        "select",
    ):
        row(f"`{op}` inside fusions", lambda h, op=op: inner(h, op))
    row(
        "fusions reading gathered (slot-sized) neighbour data",
        lambda h: h["body"]["fusions_reading_gathered"],
    )
    row(
        "fusions recomputing the minimum image (contain round-nearest)",
        lambda h: h["body"]["fusions_with_round"],
    )
    row("MB written per step (kernel outputs)", lambda h: f"{h['body']['out_bytes'] / 1e6:.1f}")
    row(
        "MB read per step by fusions (parameters)",
        lambda h: f"{h['body']['fusion_in_bytes'] / 1e6:.1f}",
    )
    lines.append(
        "| GB/s of the step at that traffic (read + written / min step time) | "
        + " | ".join(f"{_traffic(hlo[d]) / 1e6 / best[(RSTEP, d)]:.1f}" for d in dts)
        + " |"
    )
    for i in range(len(hlo[dts[0]]["branches"])):
        for bi in range(len(hlo[dts[0]]["branches"][i])):
            row(
                f"conditional {i} branch {bi}: kernels / fusions / gathers in fusions / sorts",
                lambda h, i=i, bi=bi: "{} / {} / {} / {}".format(
                    sum(v for k, v in h["branches"][i][bi]["top"].items() if k not in skip),
                    h["branches"][i][bi]["top"].get("fusion", 0),
                    h["branches"][i][bi]["inner"].get("gather", 0),
                    h["branches"][i][bi]["top"].get("sort", 0)
                    + h["branches"][i][bi]["inner"].get("sort", 0),
                ),
            )
    lines.append("")
    for d in dts:
        top_ops = ", ".join(
            f"{k} {v}" for k, v in sorted(hlo[d]["body"]["top"].items(), key=lambda kv: -kv[1])
        )
        lines.append(f"- {d} top-level opcodes of the loop body: {top_ops}")
    lines.append("")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- main


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--worker", choices=("float32", "float64"), help=argparse.SUPPRESS)
    ap.add_argument(
        "--sections",
        nargs="+",
        default=["scaling", "physics", "neighbors"],
        choices=("scaling", "physics", "neighbors", "engines"),
    )
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 16, 20, 24])
    ap.add_argument("--steps", type=int, default=200, help="steps per run (scaling)")
    ap.add_argument(
        "--extra-sizes",
        type=int,
        nargs="*",
        default=[],
        help="larger n, trapezoid only, --extra-steps steps, --extra-repeats runs",
    )
    ap.add_argument("--extra-steps", type=int, default=100)
    ap.add_argument("--extra-repeats", type=int, default=2)
    ap.add_argument(
        "--dtypes", nargs="+", default=["float64", "float32"], choices=("float64", "float32")
    )
    ap.add_argument(
        "--schemes",
        nargs="+",
        default=["trapezoid", "exponential"],
        choices=("trapezoid", "exponential"),
    )
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per configuration")
    ap.add_argument("--variant-n", type=int, default=20, help="n of the physics/neighbors runs")
    ap.add_argument("--variant-steps", type=int, default=200)
    ap.add_argument(
        "--merge",
        action="store_true",
        help="keep the rows of the existing CSV that this run does not re-measure",
    )
    ap.add_argument(
        "--md-only", action="store_true", help="rewrite engine_throughput.md from the CSV"
    )
    ap.add_argument("--profile", action="store_true", help="profile one step (engine_profile.md)")
    ap.add_argument("--profile-n", type=int, default=20)
    ap.add_argument(
        "--piece-seconds", type=float, default=0.3, help="time per piece per round (profile)"
    )
    ap.add_argument(
        "--label",
        default="",
        help="profile: name of the generated block in engine_profile.md (one per label)",
    )
    ap.add_argument("--hlo-dump", default=None, help="write the loop HLO to PREFIX.<dtype>.hlo")
    ap.add_argument("--raw", default=None, help="also write the raw profile numbers (JSON) here")
    ap.add_argument("--out", type=Path, default=RESULTS, help="folder for the results")
    ap.add_argument(
        "--compare-engines",
        nargs="+",
        default=["HEAD"],
        metavar="REV",
        help="section engines: the n = --variant-n scene at each git REV, interleaved",
    )
    ap.add_argument(
        "--engine",
        default=None,
        metavar="REV",
        help="measure dem_jax/ and fitting/ as committed at git REV (exported to a temporary "
        "folder) instead of the working tree",
    )
    args = ap.parse_args(argv)

    if args.worker:
        worker_main(args.worker)
        return
    if args.engine and not os.environ.get("DEM_JAX_BENCH_ENGINE"):
        folder, sha = pin_engine(args.engine)
        os.environ["PYTHONPATH"] = os.pathsep.join(
            [str(folder)] + [p for p in [os.environ.get("PYTHONPATH")] if p]
        )
        os.environ["DEM_JAX_BENCH_ENGINE"] = f"{sha} (git archive of {args.engine!r})"
        os.execv(sys.executable, [sys.executable, str(Path(__file__).resolve())] + sys.argv[1:])
    if args.profile:
        run_profile(args)
        return
    path = args.out / "engine_throughput.csv"
    if args.md_only:
        (args.out / "engine_throughput.md").write_text(
            throughput_md(read_csv(path), machine_info())
        )
        print(f"wrote {args.out / 'engine_throughput.md'} from {path}")
        return
    rows = run_throughput(args)
    if args.merge:
        new = {_key(r) for r in rows}
        rows = [r for r in read_csv(path) if _key(r) not in new] + rows
    args.out.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=FIELDS)
        w.writeheader()
        w.writerows(rows)
    (args.out / "engine_throughput.md").write_text(throughput_md(rows, machine_info()))
    print(f"wrote {path} and {args.out / 'engine_throughput.md'}")


if __name__ == "__main__":
    main()
