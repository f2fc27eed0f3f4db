"""The C reference DEM (benchmarks/reference/lattice_dem.c) against the JAX engine.

The figure the JAX engine must beat is a carefully compiled single-thread DEM of the same scene
on the same machine. This script builds that reference with gcc, feeds it the exact initial
state of ``dem-jax bench lattice`` (positions, the numpy ``default_rng(seed)`` velocities,
radii, masses, moments of inertia, box, dt, skin, Coulomb coefficient and creep parameters,
all taken from the JAX scene itself), runs it and the JAX bench (``dem-jax bench lattice``, one
fresh process per run, compile time excluded by the bench) for each size and dtype, and writes
``benchmarks/results/reference_vs_jax.csv`` and ``.md`` (command line, machine, medians).

C builds (all single thread, ``-DNK=<Kelvin units>``):

* ``O3-native``: ``-O3 -march=native`` (GNU C default ``-ffp-contract=fast``: multiply-adds may
  be fused into FMAs, which is IEEE-conforming; no reassociation, NaN/inf semantics kept). The
  headline figure.
* ``O3-native-strict``: ``-O3 -march=native -ffp-contract=off``: every operation rounded as
  written (closest to the JAX/XLA evaluation order).
* ``O3-native-fastmath``: ``-O3 -march=native -ffast-math``: for scale; not IEEE.
* ``O3-native-simd``: ``-O3 -march=native -fno-math-errno -fopenmp-simd -DSIMD_PAIRS``: the
  pair loop split into a vectorised pass over all pairs (gathers, branch-free contact rules)
  and a scalar scatter pass. Not what LAMMPS' granular styles do: a higher bar, for scale.
  ``-fno-math-errno`` only lets ``sqrt`` vectorise; results stay IEEE.

Usage:
    python benchmarks/bench_reference.py --sizes 16 20 24 --steps 1000 --repeats 3 --one-core

Only the helpers (:func:`compile_reference`, :func:`write_input`, :func:`run_reference`,
:func:`read_dump`) are imported by tests/test_reference_dem.py.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import os
import shutil
import statistics
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # benchmarks/machine.py, also when loaded from tests/
from machine import loadavg  # noqa: E402
from machine import machine_info as base_machine_info  # noqa: E402

SOURCE = HERE / "reference" / "lattice_dem.c"
RESULTS = HERE / "results"

BUILDS = {
    "O3-native": ["-O3", "-march=native"],
    "O3-native-strict": ["-O3", "-march=native", "-ffp-contract=off"],
    "O3-native-fastmath": ["-O3", "-march=native", "-ffast-math"],
    "O3-native-simd": ["-O3", "-march=native", "-fno-math-errno", "-fopenmp-simd", "-DSIMD_PAIRS"],
}

MAGIC_IN = b"LDEMIN01"
MAGIC_OUT = b"LDEMOUT1"

FIELDS = [
    "engine",
    "build",
    "dtype",
    "n",
    "particles",
    "steps",
    "repeats",
    "contacts_mean",
    "median_s",
    "min_s",
    "median_cpu_s",
    "particle_steps_per_s",
    "particle_steps_per_s_best",
    "particle_steps_per_cpu_s",
    "contact_updates_per_s",
    "mean_normal_force_final",
    "rel_diff_vs_c",
    "rebuilds",
]


# --------------------------------------------------------------------------- the C side


def compile_reference(
    out: Path, flags: list[str] | None = None, n_kelvin: int = 2, cc: str = "gcc"
) -> Path:
    """Compile lattice_dem.c to ``out`` (single thread). Returns ``out``."""
    flags = BUILDS["O3-native"] if flags is None else flags
    cmd = [cc, *flags, "-std=gnu11", f"-DNK={n_kelvin}", str(SOURCE), "-o", str(out), "-lm"]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"compiling the reference failed: {' '.join(cmd)}\n{res.stderr}")
    return out


def bench_setup(n: int, steps: int, overrides=None):
    """The JAX benchmark scene in float64 (needs ``jax_enable_x64``): (cfg, Setup)."""
    import jax

    if not jax.config.jax_enable_x64:
        raise RuntimeError("bench_setup needs jax_enable_x64 (the scene is written in float64)")
    from dem_jax import scenes
    from dem_jax.bench import bench_config

    cfg = bench_config(n, steps, "trapezoid", overrides)
    return cfg, scenes.build(cfg, dtype=np.float64)


def _law(p, name: str) -> list[float]:
    kk = np.atleast_1d(np.asarray(p.k_kelvin, float))
    ck = np.atleast_1d(np.asarray(p.c_kelvin, float))
    if kk.ndim != 1 or kk.shape != ck.shape:
        raise ValueError(f"{name}: the reference takes one uniform creep law per direction")
    return [float(p.k_maxwell), float(p.c_maxwell), *map(float, kk), *map(float, ck)]


def write_input(path: Path, setup) -> dict:
    """Write the reference's input from a dem_jax Setup of the lattice bench scene.

    Everything is read off the JAX scene and initial system, so both engines start from the
    same bits. Raises ValueError for a scene outside what the reference implements.
    Returns a small description (particles, n_kelvin).
    """
    scene, mat, sys0 = setup.sim.scene, setup.material, setup.system
    unsupported = {
        "dim != 3": scene.dim != 3,
        "non-periodic axis": not all(scene.periodic),
        "scheme != trapezoid": scene.scheme != "trapezoid",
        "no rotation": not scene.rotation,
        "no shear": not scene.shear,
        "no friction": not scene.friction,
        "gravity": scene.gravity is not None,
        "walls": bool(scene.walls),
        "heterogeneous contacts": scene.heterogeneous,
    }
    bad = [k for k, v in unsupported.items() if v]
    if bad:
        raise ValueError(f"the C reference does not implement: {', '.join(bad)}")
    normal, shear = _law(mat.normal, "normal"), _law(mat.shear, "shear")
    nk = (len(normal) - 2) // 2
    if (len(shear) - 2) // 2 != nk:
        raise ValueError("the reference needs the same number of Kelvin units in both directions")
    p = scene.n
    omega = np.zeros((p, 3)) if sys0.omega is None else np.asarray(sys0.omega, np.float64)
    head = struct.pack("<8sqq", MAGIC_IN, p, nk)
    scal = np.array([*scene.box, scene.dt, scene.skin, float(mat.mu), *normal, *shear], dtype="<f8")
    arrays = [
        np.asarray(sys0.pos, "<f8"),
        np.asarray(sys0.vel, "<f8"),
        np.asarray(omega, "<f8"),
        np.asarray(scene.radius, "<f8"),
        np.asarray(scene.mass, "<f8"),
        np.asarray(scene.inertia, "<f8"),
    ]
    with open(path, "wb") as fh:
        fh.write(head)
        fh.write(scal.tobytes())
        for a in arrays:
            fh.write(np.ascontiguousarray(a).tobytes())
    return {"particles": p, "n_kelvin": nk}


def run_reference(exe: Path, input_path: Path, steps: int, dump: Path | None = None) -> dict:
    """Run the reference once; its JSON record."""
    cmd = [str(exe), str(input_path), str(steps)] + ([str(dump)] if dump else [])
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({res.returncode}): {res.stderr}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def read_dump(path: Path) -> dict:
    """The reference's final state: pos, vel, omega (P, 3); pairs (M, 2) int; delta, f_n (M,);
    f_t (M, 3) (the shear element force on the lower-index particle)."""
    raw = Path(path).read_bytes()
    magic, p, m = struct.unpack_from("<8sqq", raw)
    if magic != MAGIC_OUT:
        raise ValueError(f"{path}: not a lattice_dem dump")
    off = struct.calcsize("<8sqq")
    state = np.frombuffer(raw, "<f8", 9 * p, off).reshape(3, p, 3)
    off += 72 * p
    rec = np.dtype([("ij", "<i8", 2), ("v", "<f8", 5)])
    pairs = np.frombuffer(raw, rec, m, off)
    return {
        "pos": state[0],
        "vel": state[1],
        "omega": state[2],
        "pairs": pairs["ij"],
        "delta": pairs["v"][:, 0],
        "f_n": pairs["v"][:, 1],
        "f_t": pairs["v"][:, 2:5],
    }


# --------------------------------------------------------------------------- the JAX side


def jax_command(
    n: int, steps: int, dtype: str, one_core: bool = False, pairs: str | None = None
) -> list[str]:
    """The JAX bench command; ``one_core``: pinned to CPU 0 with ``taskset`` (Linux), the same
    single core the C reference uses (XLA:CPU otherwise spreads a step over all cores);
    ``pairs``: ``neighbors.pairs`` (None: the shipped config's)."""
    exe = shutil.which("dem-jax")
    base = (
        [exe]
        if exe
        else [sys.executable, "-c", "import sys; from dem_jax_cli import main; sys.exit(main())"]
    )
    pin = ["taskset", "-c", "0"] if one_core else []
    cmd = ["bench", "lattice", "--n", str(n), "--steps", str(steps), "--dtype", dtype]
    return pin + base + cmd + ([] if pairs is None else ["--set", f"neighbors.pairs={pairs}"])


def run_jax(
    n: int, steps: int, dtype: str, one_core: bool = False, pairs: str | None = None
) -> dict:
    """One ``dem-jax bench lattice`` in a fresh process (its timing excludes compilation)."""
    cmd = jax_command(n, steps, dtype, one_core, pairs)
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed: {res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------- reporting


def machine_info(cc: str = "gcc") -> dict:
    """machine.machine_info() plus the C compiler and the load average."""
    try:
        gcc = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout
        gcc = gcc.splitlines()[0]
    except (OSError, IndexError):
        gcc = "unknown"
    return dict(base_machine_info(), gcc=gcc, loadavg=loadavg())


def summarise(engine, build, dtype, n, runs, ref_force=None) -> dict:
    secs = [r["seconds"] for r in runs]
    med = statistics.median(secs)
    r0 = runs[0]
    p, steps = r0["particles"], r0["steps"]
    f = r0["mean_normal_force_final"]
    cpu = statistics.median(r["cpu_seconds"] for r in runs) if "cpu_seconds" in r0 else None
    return {
        "engine": engine,
        "build": build,
        "dtype": dtype,
        "n": n,
        "particles": p,
        "steps": steps,
        "repeats": len(runs),
        "contacts_mean": r0["contacts_mean"],
        "median_s": round(med, 5),
        "min_s": round(min(secs), 5),
        "median_cpu_s": "" if cpu is None else round(cpu, 5),
        "particle_steps_per_s": float(f"{p * steps / med:.4g}"),
        "particle_steps_per_s_best": float(f"{p * steps / min(secs):.4g}"),
        "particle_steps_per_cpu_s": "" if cpu is None else float(f"{p * steps / cpu:.4g}"),
        "contact_updates_per_s": float(f"{r0['contacts_mean'] * p / 2 * steps / med:.4g}"),
        "mean_normal_force_final": f,
        "rel_diff_vs_c": ""
        if ref_force is None
        else float(f"{abs(f - ref_force) / abs(ref_force):.3g}"),
        "rebuilds": r0.get("rebuilds", ""),
    }


def table(rows) -> str:
    head = (
        "| n | particles | engine | build / dtype | particle-steps/s (median) | best run | "
        "per CPU-s | vs C O3-native | contact updates/s | median s | "
        "contacts/particle | mean f_n final (N) | rel. diff vs C |"
    )
    lines = [head, "|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    base = {
        r["n"]: r["particle_steps_per_s"]
        for r in rows
        if r["engine"] == "c-reference" and r["build"] == "O3-native"
    }
    for r in rows:
        ratio = r["particle_steps_per_s"] / base[r["n"]] if r["n"] in base else float("nan")
        what = r["build"] if r["engine"] == "c-reference" else f"jax {r['dtype']}"
        what += " (1 core)" if r["build"].startswith("jit-1core") else ""
        for p in ("full", "half"):
            what += f", {p} list" if r["build"].endswith("-" + p) else ""
        rel = r["rel_diff_vs_c"]
        cpu = r["particle_steps_per_cpu_s"]
        lines.append(
            f"| {r['n']} | {r['particles']} | {r['engine']} | {what} | "
            f"{r['particle_steps_per_s']:.3g} | {r['particle_steps_per_s_best']:.3g} | "
            f"{'' if cpu == '' else f'{cpu:.3g}'} | {ratio:.3f} | "
            f"{r['contact_updates_per_s']:.3g} | {r['median_s']:.4f} | {r['contacts_mean']:.4g} | "
            f"{r['mean_normal_force_final']:.12g} | {'' if rel == '' else f'{rel:.2g}'} |"
        )
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[16, 20, 24], help="n (n^3 spheres)")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per configuration")
    ap.add_argument("--builds", nargs="+", default=list(BUILDS), choices=list(BUILDS))
    ap.add_argument("--dtypes", nargs="+", default=["float64", "float32"], help="JAX dtypes")
    ap.add_argument("--no-jax", action="store_true", help="only the C reference")
    ap.add_argument(
        "--one-core",
        action="store_true",
        help="also run the JAX bench pinned to one core (taskset -c 0), like the C reference",
    )
    ap.add_argument(
        "--pairs",
        nargs="+",
        choices=["full", "half"],
        default=None,
        help="neighbors.pairs of the JAX runs, one row each (default: the shipped config's)",
    )
    ap.add_argument("--cc", default="gcc")
    ap.add_argument("--out", type=Path, default=RESULTS, help="folder for the .csv and .md")
    ap.add_argument("--note", default="", help="free text added to the .md (e.g. machine load)")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)

    work = Path(os.environ.get("TMPDIR", "/tmp")) / f"bench_reference_{os.getpid()}"
    work.mkdir(parents=True, exist_ok=True)
    info = machine_info(args.cc)
    exes = {}
    for b in args.builds:
        exes[b] = compile_reference(work / f"lattice_dem_{b}", BUILDS[b], cc=args.cc)

    rows = []
    for n in args.sizes:
        _, setup = bench_setup(n, args.steps)
        inp = work / f"lattice_n{n}.bin"
        write_input(inp, setup)
        ref_force = None
        # interleave the repeats of the configurations so that a slow phase of the shared
        # machine does not land on one configuration only
        confs = [("c-reference", b, "float64") for b in args.builds]
        if not args.no_jax:
            tags = [""] if args.pairs is None else [f"-{p}" for p in args.pairs]
            confs += [("dem-jax", "jit" + t, dt) for t in tags for dt in args.dtypes]
            if args.one_core:
                confs += [("dem-jax", "jit-1core" + t, dt) for t in tags for dt in args.dtypes]
        runs = {c: [] for c in confs}
        for rep in range(args.repeats):
            for c in confs:
                engine, build, dtype = c
                if engine == "c-reference":
                    r = run_reference(exes[build], inp, args.steps)
                else:
                    pairs = build.rsplit("-", 1)[1] if build.endswith(("-full", "-half")) else None
                    r = run_jax(n, args.steps, dtype, build.startswith("jit-1core"), pairs)
                runs[c].append(r)
                print(
                    f"n={n} rep={rep} {engine:12s} {build:18s} {dtype:8s} "
                    f"{r['particle_steps_per_s']:10.4g} particle-steps/s  "
                    f"f_n={r['mean_normal_force_final']:.15g}",
                    flush=True,
                )
        for c in confs:
            engine, build, dtype = c
            if engine == "c-reference" and build == args.builds[0]:
                ref_force = runs[c][0]["mean_normal_force_final"]
        for c in confs:
            engine, build, dtype = c
            rows.append(summarise(engine, build, dtype, n, runs[c], ref_force))

    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "reference_vs_jax.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=FIELDS)
        w.writeheader()
        w.writerows(rows)

    cmd = "python " + " ".join([os.path.relpath(sys.argv[0])] + (argv or sys.argv[1:]))
    flags = "; ".join(f"{b}: `gcc {' '.join(BUILDS[b])} -std=gnu11 -DNK=2`" for b in args.builds)
    md = [
        "# C reference DEM vs the JAX engine (lattice bench scene)",
        "",
        "Scene of `dem-jax bench lattice` (n^3 spheres, R = 1 mm, density 1000, simple cubic at",
        "0.99 x 2R, periodic, initial velocities U(-1e-3, 1e-3) m/s from numpy default_rng(0),",
        "creep normal + shear with 2 Kelvin units (trapezoid), Coulomb mu = 0.5, rotation,",
        f"dt = 1e-5 s, {args.steps} steps). C: `benchmarks/reference/lattice_dem.c`, single",
        "thread, binned half Verlet list (skin 0.1 R, rebuilt on a displacement > skin/2), pair",
        "history carried by partner id. JAX: `dem-jax bench lattice` in a fresh process per run,",
        "compile time excluded. Seconds are wall time of the time loop; medians of",
        f"{args.repeats} runs, the configurations' repeats interleaved. Produced by",
        "`benchmarks/bench_reference.py`.",
        "",
        f"- command: `{cmd}`",
        f"- date: {datetime.datetime.now().isoformat(timespec='seconds')}",
        f"- machine: nproc = {info['nproc']}, CPU: {info['cpu']}; load average (1, 5, 15 min) "
        f"at the start: {info['loadavg']}, at the end: {machine_info(args.cc)['loadavg']}",
        f"- compiler: {info['gcc']}; builds: {flags}",
        f"- jax {info['jax']} (cpu), numpy {info['numpy']}, Python {info['python']}",
        "",
        table(rows),
        "",
        "Notes:",
        "- The machine has 2 cores shared with other work: expect +-20 % between runs, sometimes",
        "  1.8x; compare rows of one run. particle-steps/s is from the median wall time, best run",
        "  from the fastest; per CPU-s (C only) from the median CPU time of the C process's time",
        "  loop, the figure least disturbed by the other work. The JAX bench reports wall time",
        "  only (XLA:CPU may use both cores); rows marked (1 core) ran under `taskset -c 0`,",
        "  one core like the C loop (`--one-core`).",
        "- float32 (JAX only): the mean force differs from float64 by ~1e-4 relative, the float32",
        "  resolution of a 2e-5 m overlap computed from positions of up to n x 2 mm.",
        "- rel. diff vs C: |f_JAX - f_C| / f_C of the mean applied normal force over the active",
        "  contacts after the last step, against the first C build listed (float64).",
        "- contact updates/s: active pairs (each pair once) x steps / s, both engines.",
    ]
    if args.note:
        md.append(f"- {args.note}")
    (args.out / "reference_vs_jax.md").write_text("\n".join(md) + "\n")
    print()
    print(table(rows))
    print(f"\nwrote {args.out / 'reference_vs_jax.csv'} and {args.out / 'reference_vs_jax.md'}")
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
