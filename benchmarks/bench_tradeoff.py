"""Speed-accuracy trade study of the creep-test scene (and the lattice scene's closed form).

What is measured, per variant: the wall time of one forward rollout (compile excluded and
reported apart), steps, particle-steps/s, and the error of the bulk creep curve J(t) (1/Pa) at
the records against a reference curve at the *same record times* (a record every
``RECORD_S`` = 1 ms for every variant: dt is chosen as RECORD_S / k with k the smallest whole
number of steps per record that keeps dt <= the asked fraction of the stable step).

Error metrics (:func:`rel_rms_err`, :func:`max_rel_err`):

* ``rel_rms_err`` = rms_t(J - J_ref) / rms_t(J_ref) over all records (a normalised rms: the
  curve starts at J = 0 during the load ramp, so a pointwise relative error is meaningless
  there);
* ``max_rel_err`` = max_t |J - J_ref| / |J_ref| over the records with t >= 2 x the load ramp
  (past the ramp and its settling: the window :mod:`fitting.dem` fits).

Reference (``error_vs = "ref"``): the same packing, float64, the exponential scheme, no mass
scaling, dt = ``--ref-fraction`` (0.1) of the stable step; its own convergence is shown by a run
at half that dt (row ``reference, dt/2``: its error against the reference must be far below the
errors of the other rows). Other references: ``"n=<largest>"`` (coarse-graining rows: the curve
of the largest packing), ``"closed form"`` (lattice rows: :func:`dem_jax.scenes.lattice.
analytic_compliance`), ``""`` (cost-only rows: N Kelvin units, a different material).

Studies (one knob at a time from the base: exponential, float64, dt = 0.9 of the stable step,
mass scaling 1, skin 0.1 R, N = 2, and a few combinations):

* ``dt``: dt fraction 0.9 / 0.5 / 0.25 (trapezoid), 0.9 / 0.5 (exponential; its 0.1 is the
  reference);
* ``chaos``: the base run with its initial positions multiplied by 1 + 1e-12: the chaos floor,
  below which no difference between variants means anything (a random packing is chaotic);
* ``mass``: time.mass_scaling 10 / 100 / 1000 at dt = 0.9 of its (larger) stable step;
* ``dtype``: float32 (a worker process: x64 is process-wide) vs float64; float32 with the
  default compensated positions (``numerics.compensated = "auto"``: on in float32) and with
  ``numerics.compensated = false`` (rows "... float32 uncompensated"); and both again on the
  packing made in float64 (rows "..., float64 packing"): the packing is made in the working
  dtype, so a plain float32 run is also a different random sample;
* ``kelvin``: N = 1, 3, 4 Kelvin units (exponential; same total Kelvin compliance, time
  constants log-spaced over 0.01..0.1 s): cost only; how well N units represent the PEG 1500
  data is the closed-form bulk fit (:func:`fitting.bulk.fit_bulk`, study ``peg``,
  ``tradeoff_peg_kelvin.csv``), with a spring || dashpot (the linear law) as N = 0;
* ``particles``: 50..400 (quick) or 100..800 (full) particles, the other seeds of 0, 1, 2 at
  the base size: how J(t) converges with the packing size against the sample-to-sample
  spread, and the cost;
* ``skin``: neighbour skin 0 (rebuild every step) / 0.3 R at the base dt;
* ``linear``: the spring || dashpot law (``contact.scheme = "linear"``) fitted to the contact
  creep law over the record window. Its explicit stable step (dashpot included) is ~5e-4 of the
  creep law's, so a full rollout is not run: its cost is *projected* from a short run at its
  stable step (flagged in the CSV), its error is that of the closed form (lattice formula with
  the linear contact law against the creep law's);
* ``lattice``: ``configs/lattice_creep.toml`` against its closed form, dt fraction x scheme;
* gradients / checkpointing: not re-measured; ``benchmarks/results/gradient_cost.csv``
  (``benchmarks/bench_gradient.py``) is read and summarised in the report.

Sizes: ``--quick`` (default): 100-sphere packing (seed 1, see ``SIZES``); ``--full``: the
shipped 400-sphere scene (configs/creep_test.toml), ~6x the cost. Both: 0.3 s of creep, 300
records. Single wall times on a loaded machine are noisy; ``--cost`` (:func:`cost_study`) times
the per-step cost of the knobs with interleaved rounds instead (``tradeoff_cost.{csv,md}``).
Rows are written to ``tradeoff.partial.csv`` as they come; ``--merge LOG DIR`` rebuilds the
report from a stopped run's log and a second run's folder (``--skip-reference --only ...``).

Usage:
    python benchmarks/bench_tradeoff.py --quick
    python benchmarks/bench_tradeoff.py --full
    python benchmarks/bench_tradeoff.py --quick --cost

Writes ``benchmarks/results/tradeoff.csv``, ``tradeoff.md``, ``tradeoff_pareto.png`` and
``tradeoff_peg_kelvin.csv``.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import io
import json
import math
import os
import platform
import re
import shlex
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RESULTS = Path(__file__).resolve().parent / "results"
CREEP_CFG = ROOT / "configs" / "creep_test.toml"
LATTICE_CFG = ROOT / "configs" / "lattice_creep.toml"
PEG_CSV = ROOT / "fitting" / "data" / "peg1500_purwar1984.csv"
RECORD_S = 1e-3  # s between records, every variant
DURATION_S = 0.3  # s of creep (3 slow Kelvin times)
# seed: the base packing. Seed 0 of the 100-sphere packing rearranges ~30 ms into the shear
# creep (a 1e-12 relative perturbation of the positions changes J by 4 % at 0.11 s), seed 1 does
# not (3e-5): seed 1 is the quick base, seed 0 is kept in the particle study to show it.
SIZES = {
    "quick": {"n": 100, "seed": 1, "counts": [50, 100, 200, 400]},
    "full": {"n": 400, "seed": 0, "counts": [100, 200, 400, 800]},
}
PERTURB = 1e-12  # relative perturbation of the initial positions: the chaos floor of J
FIELDS = [
    "study",
    "variant",
    "scene",
    "particles",
    "scheme",
    "dtype",
    "dt_fraction",
    "dt_s",
    "mass_scaling",
    "n_kelvin",
    "skin",
    "seed",
    "steps",
    "wall_s",
    "compile_s",
    "particle_steps_per_s",
    "rel_rms_err",
    "max_rel_err",
    "error_vs",
    "J_end_per_Pa",
    "note",
]


# --------------------------------------------------------------------------- pure helpers


def rel_rms_err(j, j_ref) -> float:
    """rms(J - J_ref) / rms(J_ref) over all points: a normalised rms error (dimensionless)."""
    j, j_ref = np.asarray(j, float), np.asarray(j_ref, float)
    return float(np.sqrt(np.mean((j - j_ref) ** 2)) / np.sqrt(np.mean(j_ref**2)))


def max_rel_err(j, j_ref, t, t_min: float) -> float:
    """max |J - J_ref| / |J_ref| over the points with t >= t_min."""
    j, j_ref, t = (np.asarray(a, float) for a in (j, j_ref, t))
    m = t >= t_min
    if not m.any():
        raise ValueError(f"no record at t >= {t_min} s")
    return float(np.max(np.abs(j[m] - j_ref[m]) / np.abs(j_ref[m])))


def steps_per_record(limit_s: float, fraction: float, record_s: float = RECORD_S) -> int:
    """Smallest whole number k of steps per record with record_s / k <= fraction * limit_s."""
    if not (0 < fraction and limit_s > 0):
        raise ValueError(f"need fraction > 0 and a positive stable step, got {fraction}, {limit_s}")
    return max(1, math.ceil(record_s / (fraction * limit_s) * (1 - 1e-12)))


def csv_text(rows: list[dict], fields: list[str]) -> str:
    """The rows as CSV text with a header."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def pareto_front(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the points (time, error) not dominated by another one (lower in both), in
    increasing time."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front, best = [], math.inf
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


def kelvin_law(n: int, scale: float = 1.0) -> dict:
    """A contact law with N Kelvin units: the Maxwell unit and total Kelvin compliance (7e-4
    m/N) of configs/creep_test.toml, time constants log-spaced over 0.01..0.1 s (N = 1: 0.03 s).
    ``scale`` multiplies every k and c (0.5: the shear law)."""
    taus = np.geomspace(0.01, 0.1, n) if n > 1 else np.array([math.sqrt(1e-3)])
    k = np.full(n, n / 7e-4)
    return {
        "k_maxwell": 1e3 * scale,
        "c_maxwell": 1e3 * scale,
        "k_kelvin": [float(x) for x in k * scale],
        "c_kelvin": [float(x) for x in k * taus * scale],
    }


def fit_linear(t, j) -> tuple[float, float, float]:
    """Best spring || dashpot (k, c) for a compliance curve: J(t) ~ (1 - exp(-t k / c)) / k,
    least squares in relative residuals over log k, log c. Returns (k, c, rms relative)."""
    from scipy.optimize import least_squares

    t, j = np.asarray(t, float), np.asarray(j, float)

    def res(x):
        k, c = np.exp(x)
        return -np.expm1(-t * k / c) / k / j - 1.0

    x0 = np.log([1.0 / j[-1], t[len(t) // 2] / j[-1]])
    r = least_squares(res, x0, x_scale="jac")
    k, c = np.exp(r.x)
    return float(k), float(c), float(np.sqrt(np.mean(r.fun**2)))


# --------------------------------------------------------------------------- running a variant


def creep_overrides(n: int, scheme: str, mass: float, skin: float, seed: int, n_kelvin: int):
    """--set overrides of configs/creep_test.toml for one variant (dt excluded)."""
    ov = [
        f"packing.n_particles={n}",
        f"packing.seed={seed}",
        f"contact.scheme={scheme}",
        f"time.mass_scaling={mass!r}",
        f"neighbors.skin={skin!r}",
    ]
    if n_kelvin != 2:
        for tab, scale in (("normal", 1.0), ("shear", 0.5)):
            for key, val in kelvin_law(n_kelvin, scale).items():
                ov.append(f"contact.{tab}.{key}={val!r}")
    return ov


def _load(path: Path, overrides: list[str]) -> dict:
    from dem_jax import scenes
    from dem_jax.config import apply_overrides

    with open(path, "rb") as fh:
        raw = tomllib.load(fh)
    return scenes.resolve_config(apply_overrides(raw, overrides))


def _linearise(cfg: dict, laws: dict) -> dict:
    """cfg with contact.scheme = "linear" and the given {table: (k, c)}."""
    cfg["contact"]["scheme"] = "linear"
    for tab, (k, c) in laws.items():
        t = cfg["contact"][tab]
        for key in ("k_maxwell", "c_maxwell", "k_kelvin", "c_kelvin"):
            t[key] = None
        t["k"], t["c"] = k, c
    return cfg


def stable_step(path: Path, overrides: list[str], linear=None, dt_guess: float = 1e-5) -> float:
    """The engine's stable explicit step (:func:`dem_jax.simulate.stable_dt`) of a variant, at
    the dt it will run with (the step stiffness depends on dt: two fixed-point passes)."""
    from dem_jax import scenes
    from dem_jax.simulate import stable_dt

    cfg = _load(path, overrides + ["time.allow_unstable_dt=true", f"time.dt={dt_guess!r}"])
    if linear:
        cfg = _linearise(cfg, linear)
    setup = scenes.build(cfg)
    lim = stable_dt(setup.sim.scene, setup.material)
    for _ in range(2):
        lim = stable_dt(setup.sim.scene.replace(dt=0.9 * lim), setup.material)
    return lim


def simulate(spec: dict) -> dict:
    """Run one variant. spec: scene ("creep_test" | "lattice_creep"), overrides, dt, k (steps per
    record), n_records, dtype, linear ({table: (k, c)} or None), allow_unstable, max_steps
    (optional: run only that many steps, for a projected cost). Returns time (s), J (1/Pa),
    analytic (lattice) or None, wall_s, compile_s, steps, particles, repeats."""
    import jax

    from dem_jax import scenes
    from dem_jax.rollout import grow, make_rollout

    path = CREEP_CFG if spec["scene"] == "creep_test" else LATTICE_CFG
    k, n_rec = spec["k"], spec["n_records"]
    if spec.get("max_steps"):
        k, n_rec = spec["max_steps"], 1
    ov = spec["overrides"] + [
        f"time.dt={spec['dt']!r}",
        f"time.record_every={k}",
        f"time.steps={k * n_rec}",
        "output.frames=false",
    ]
    if spec.get("allow_unstable"):
        ov.append("time.allow_unstable_dt=true")
    cfg = _load(path, ov)
    if spec.get("linear"):
        cfg = _linearise(cfg, spec["linear"])
    kw = (
        {"dtype": np.float32}
        if spec["dtype"] == "float32" and spec["scene"] == "creep_test"
        else {}
    )
    if spec.get("packing64"):  # the float64 runs' sample, given explicitly (packing_from_cfg
        # makes it in float64 for every dtype since the f32-compensated merge; before, a float32
        # run made its own packing: the "its own (float32)" rows of compensated_positions.md)
        from dem_jax.scenes import creep_test

        with jax.enable_x64(True):
            kw["packing"] = creep_test.packing_from_cfg(cfg)
    setup = scenes.build(cfg, **kw)
    sim, system = setup.sim, setup.system
    if spec.get("perturb"):
        system = system._replace(pos=system.pos * (1.0 + spec["perturb"]))
    for _ in range(4):
        fn = jax.jit(make_rollout(sim, setup.measure, setup.record_every, n_rec))
        t0 = time.perf_counter()
        compiled = fn.lower(setup.material, system).compile()
        compile_s = time.perf_counter() - t0
        walls = []
        while True:
            t0 = time.perf_counter()
            final, rec = compiled(setup.material, system)
            jax.block_until_ready(rec)
            walls.append(time.perf_counter() - t0)
            # short runs are repeated (median of 3): a single sub-second run is too noisy
            if len(walls) >= 3 or sum(walls) > 3.0:
                break
        if not bool(final.nbrs.overflow):
            break
        sim, system = grow(sim, system, 2 * sim.scene.capacity)
    else:
        raise RuntimeError(f"neighbour buffer still overflows after growing: {spec}")
    j = np.asarray(setup.compliance(rec), float)
    analytic = None
    if spec["scene"] == "lattice_creep":
        analytic = np.asarray(
            setup.post(jax.tree_util.tree_map(np.asarray, rec))["creep"]["analytic_compliance"]
        )
    if not np.all(np.isfinite(j)):
        raise RuntimeError(f"non-finite compliance in variant {spec}")
    return {
        "time": np.asarray(rec["time"], float).tolist(),
        "J": j.tolist(),
        "analytic": None if analytic is None else analytic.tolist(),
        "wall_s": float(np.median(walls)),
        "compile_s": compile_s,
        "steps": k * n_rec,
        "particles": int(sim.scene.n),
        "repeats": len(walls),
    }


def worker(spec_path: str, out_path: str) -> None:
    """Float32 worker process: run the specs of a JSON file, write their results as JSON."""
    import jax

    jax.config.update("jax_enable_x64", False)
    specs = json.loads(Path(spec_path).read_text())
    out = []
    for s in specs:
        print(f"[float32 worker] {s['name']}", flush=True)
        out.append(simulate(s))
    Path(out_path).write_text(json.dumps(out))


def run_float32(specs: list[dict]) -> list[dict]:
    with tempfile.TemporaryDirectory() as d:
        sp, op = Path(d) / "specs.json", Path(d) / "out.json"
        sp.write_text(json.dumps(specs))
        subprocess.run([sys.executable, __file__, "--worker", str(sp), str(op)], check=True)
        return json.loads(op.read_text())


# --------------------------------------------------------------------------- the study


def variants(size: str) -> list[dict]:
    """The variants of the study (creep-test scene): knobs and the reference each is judged by."""
    n0 = SIZES[size]["n"]
    base = dict(
        scene="creep_test",
        n=n0,
        scheme="exponential",
        dtype="float64",
        fraction=0.9,
        mass=1.0,
        skin=0.1,
        seed=SIZES[size]["seed"],
        n_kelvin=2,
        error_vs="ref",
    )
    out = []

    def add(study, name, **kw):
        out.append({**base, "study": study, "name": name, **kw})

    # exponential dt 0.25 is the reference itself
    for scheme, fs in (("trapezoid", (0.9, 0.5, 0.25)), ("exponential", (0.9, 0.5))):
        for f in fs:
            add("dt", f"{scheme} dt {f}", scheme=scheme, fraction=f)
    add(
        "chaos",
        "exponential dt 0.9, positions x(1+1e-12)",
        perturb=PERTURB,
        error_vs="exponential dt 0.9",
    )
    for m in (10.0, 100.0, 1000.0):
        add("mass", f"exponential mass x{m:g}", mass=m)
    add("mass", "trapezoid mass x100", scheme="trapezoid", mass=100.0)
    add("combo", "exponential mass x100 dt 0.5", mass=100.0, fraction=0.5)
    for scheme in ("trapezoid", "exponential"):
        add("dtype", f"{scheme} float32", scheme=scheme, dtype="float32")
        add(
            "dtype",
            f"{scheme} float32 uncompensated",
            scheme=scheme,
            dtype="float32",
            compensated=False,
        )
    for scheme in ("trapezoid", "exponential"):
        for comp, tag in ((True, ""), (False, " uncompensated")):
            add(
                "dtype",
                f"{scheme} float32{tag}, float64 packing",
                scheme=scheme,
                dtype="float32",
                compensated=comp,
                packing64=True,
            )
    add("combo", "exponential float32 mass x100", dtype="float32", mass=100.0)
    for nk in (1, 3, 4):
        add("kelvin", f"exponential N={nk}", n_kelvin=nk, error_vs="")
    for s in (0.0, 0.3):
        add("skin", f"exponential skin {s:g}", skin=s)
    return out


def particle_variants(size: str) -> list[dict]:
    base = dict(
        scene="creep_test",
        scheme="exponential",
        dtype="float64",
        fraction=0.9,
        mass=1.0,
        skin=0.1,
        n_kelvin=2,
        study="particles",
    )
    counts = SIZES[size]["counts"]
    s0 = SIZES[size]["seed"]
    out = [{**base, "n": n, "seed": s0, "name": f"n={n} seed {s0}"} for n in counts]
    out += [
        {**base, "n": SIZES[size]["n"], "seed": s, "name": f"n={SIZES[size]['n']} seed {s}"}
        for s in sorted({0, 1, 2} - {s0})
    ]
    for v in out:
        v["error_vs"] = f"n={max(counts)}"
    return out


def spec_of(v: dict, limit_cache: dict, n_records: int) -> dict:
    """A runnable spec: the variant's dt from its stable step (skin variants: the base skin's)."""
    ov = creep_overrides(v["n"], v["scheme"], v["mass"], v["skin"], v["seed"], v["n_kelvin"])
    if v.get("compensated") is False:  # default "auto": compensated positions in float32
        ov.append("numerics.compensated=false")
    ov_lim = creep_overrides(v["n"], v["scheme"], v["mass"], 0.1, v["seed"], v["n_kelvin"])
    key = tuple(ov_lim)
    if key not in limit_cache:
        limit_cache[key] = stable_step(CREEP_CFG, ov_lim)
    lim = limit_cache[key]
    k = steps_per_record(lim, v["fraction"])
    dt = RECORD_S / k
    return {
        "name": v["name"],
        "scene": "creep_test",
        "overrides": ov,
        "dt": dt,
        "k": k,
        "n_records": n_records,
        "dtype": v["dtype"],
        "limit": lim,
        "allow_unstable": v["skin"] > 0.1,
        "perturb": v.get("perturb", 0.0),
        "packing64": bool(v.get("packing64")),
    }


def row(v, spec, res, ref=None, t_min=0.0, error_vs="", note=""):
    t = np.asarray(res["time"])
    j = np.asarray(res["J"])
    r = {
        "study": v["study"],
        "variant": v["name"],
        "scene": spec["scene"],
        "particles": res["particles"],
        "scheme": v["scheme"],
        "dtype": v["dtype"],
        "dt_fraction": round(spec["dt"] / spec["limit"], 4),
        "dt_s": f"{spec['dt']:.4g}",
        "mass_scaling": v.get("mass", 1.0),
        "n_kelvin": v.get("n_kelvin", 2),
        "skin": v.get("skin", 0.1),
        "seed": v.get("seed", 0),
        "steps": res["steps"],
        "wall_s": round(res["wall_s"], 3),
        "compile_s": round(res["compile_s"], 2),
        "particle_steps_per_s": f"{res['steps'] * res['particles'] / res['wall_s']:.3g}",
        "rel_rms_err": "",
        "max_rel_err": "",
        "error_vs": error_vs,
        "J_end_per_Pa": f"{j[-1]:.5g}",
        "note": note,
    }
    if ref is not None:
        t_ref, j_ref = ref
        # float32 accumulates its clock in float32 (drift ~1e-4 s over 0.3 s): compare by index
        tol = (0.5 if v["dtype"] == "float32" else 1e-6) * RECORD_S
        if len(t_ref) != len(t) or np.max(np.abs(t - t_ref)) > tol:
            raise RuntimeError(f"{v['name']}: record times differ from the reference's")
        r["rel_rms_err"] = f"{rel_rms_err(j, j_ref):.3g}"
        r["max_rel_err"] = f"{max_rel_err(j, j_ref, t, t_min):.3g}"
    return r


def lattice_study(n_records: int, log) -> list[dict]:
    """configs/lattice_creep.toml against its closed form: dt fraction x scheme, and the linear
    law's closed form against the creep law's."""
    from dem_jax import creep
    from dem_jax.scenes.lattice import analytic_compliance

    rows = []
    cfg = _load(LATTICE_CFG, [])
    ramp = cfg["load"]["ramp"]
    for scheme in ("trapezoid", "exponential"):
        ov = [f"contact.scheme={scheme}"]
        lim = stable_step(LATTICE_CFG, ov)
        for f in (0.9, 0.5, 0.25, 0.1):
            k = steps_per_record(lim, f)
            spec = {
                "name": f"lattice {scheme} dt {f}",
                "scene": "lattice_creep",
                "overrides": ov,
                "dt": RECORD_S / k,
                "k": k,
                "n_records": n_records,
                "dtype": "float64",
                "limit": lim,
            }
            res = simulate(spec)
            v = {"study": "lattice", "name": spec["name"], "scheme": scheme, "dtype": "float64"}
            t = np.asarray(res["time"])
            # the closed form ignores inertia: errors after 2 ramps, and the rms over that window
            m = t >= 2 * ramp
            r = row(v, spec, res, (t, np.asarray(res["analytic"])), 2 * ramp, "closed form")
            r["rel_rms_err"] = (
                f"{rel_rms_err(np.asarray(res['J'])[m], np.asarray(res['analytic'])[m]):.3g}"
            )
            r["note"] = "rms over t >= 2 ramp (closed form is quasi-static)"
            rows.append(r)
            log(r)
    # the linear law, best fit to the contact creep law over the window, in the closed form
    t = (np.arange(n_records) + 1) * RECORD_S
    m = t >= 2 * ramp
    from dem_jax import scenes as sc

    setup = sc.build(cfg)
    mat = setup.material
    j_c = np.asarray(creep.compliance(mat.normal, t))
    kl, cl, _ = fit_linear(t[m], j_c[m])
    lin = creep.LinearParams(k=kl, c=cl)
    n_z = cfg["lattice"]["counts"][-1]
    r_ = cfg["particles"]["radius"]
    area_col = (2 * r_ * (1 + cfg["lattice"]["gap"])) ** 2
    height = 2 * r_ * n_z
    d_creep = analytic_compliance(mat, n_z, area_col, height, t, ramp)
    d_lin = analytic_compliance(
        mat._replace(normal=lin, wall_normal=lin), n_z, area_col, height, t, ramp
    )
    t10 = np.linspace(t[0], 10 * t[-1], 10 * n_records)
    d10c = analytic_compliance(mat, n_z, area_col, height, t10, ramp)
    d10l = analytic_compliance(
        mat._replace(normal=lin, wall_normal=lin), n_z, area_col, height, t10, ramp
    )
    rows.append(
        {
            **{f: "" for f in FIELDS},
            "study": "lattice",
            "variant": "lattice linear law (closed form)",
            "scene": "lattice_creep",
            "scheme": "linear",
            "dtype": "float64",
            "particles": setup.sim.scene.n,
            "rel_rms_err": f"{rel_rms_err(d_lin[m], d_creep[m]):.3g}",
            "max_rel_err": f"{max_rel_err(d_lin, d_creep, t, 2 * ramp):.3g}",
            "error_vs": "closed form (creep law)",
            "J_end_per_Pa": f"{d_lin[-1]:.5g}",
            "note": f"k = {kl:.4g} N/m, c = {cl:.4g} N s/m fitted over t in [2 ramp, {t[-1]:g} s]; "
            f"at 10x the duration off by {abs(d10l[-1] / d10c[-1] - 1):.0%}",
        }
    )
    log(rows[-1])
    return rows


def linear_creep_row(n: int, seed: int, ref_t, ref_j, n_records: int, log) -> dict:
    """The linear law on the creep-test scene: fitted to the contact creep law, stable step,
    cost projected from a short run at 0.9 of it; error of its closed-form shape."""
    from dem_jax import creep

    ov = creep_overrides(n, "exponential", 1.0, 0.1, seed, 2)
    cfg = _load(CREEP_CFG, ov)
    t = np.asarray(ref_t)
    m = t >= 2 * cfg["load"]["ramp"]
    laws = {}
    for tab in ("normal", "shear"):
        c = cfg["contact"][tab]
        p = creep.CreepParams(
            k_maxwell=c["k_maxwell"],
            c_maxwell=c["c_maxwell"],
            k_kelvin=c["k_kelvin"],
            c_kelvin=c["c_kelvin"],
        )
        kl, cl, _ = fit_linear(t[m], np.asarray(creep.compliance(p, t[m])))
        laws[tab] = (kl, cl)
    lim = stable_step(CREEP_CFG, ov, linear=laws, dt_guess=1e-9)
    dt = 0.9 * lim
    short = 2000
    spec = {
        "name": "linear law",
        "scene": "creep_test",
        "overrides": ov,
        "dt": dt,
        "k": short,
        "n_records": 1,
        "dtype": "float64",
        "linear": laws,
        "limit": lim,
        "max_steps": short,
    }
    res = simulate(spec)
    steps_full = math.ceil(n_records * RECORD_S / dt)
    per_step = res["wall_s"] / short
    # error: bulk ~ contact compliance shape (a linear network of one law shape): the best-fit
    # linear contact curve against the creep contact curve, rescaled to the reference's level
    from dem_jax.scenes.common import law_from_cfg

    p = law_from_cfg(cfg["contact"]["normal"], "exponential", "contact.normal")  # creep keys
    jc = np.asarray(creep.compliance(p, t))
    jl = np.asarray(creep.compliance(creep.LinearParams(*laws["normal"]), t))
    t10 = 10 * t[-1]
    off10 = abs(
        float(creep.compliance(creep.LinearParams(*laws["normal"]), t10))
        / float(creep.compliance(p, t10))
        - 1
    )
    r = {
        **{f: "" for f in FIELDS},
        "study": "linear",
        "variant": "linear law (projected)",
        "scene": "creep_test",
        "particles": res["particles"],
        "scheme": "linear",
        "dtype": "float64",
        "dt_fraction": 0.9,
        "dt_s": f"{dt:.3g}",
        "mass_scaling": 1.0,
        "n_kelvin": 0,
        "skin": 0.1,
        "seed": 0,
        "steps": steps_full,
        "wall_s": round(per_step * steps_full, 1),
        "compile_s": round(res["compile_s"], 2),
        "particle_steps_per_s": f"{short * res['particles'] / res['wall_s']:.3g}",
        "rel_rms_err": f"{rel_rms_err(jl[m], jc[m]):.3g}",
        "max_rel_err": f"{max_rel_err(jl, jc, t, t[m][0]):.3g}",
        "error_vs": "contact creep law (closed form)",
        "note": f"PROJECTED wall time: {short} steps measured, x {steps_full} steps; "
        f"k_n = {laws['normal'][0]:.4g} N/m, c_n = {laws['normal'][1]:.4g} N s/m; "
        f"stable step {lim:.3g} s; the fitted law at 10x the duration off by {off10:.0%}",
    }
    log(r)
    return r


def peg_kelvin_fits() -> list[dict]:
    """How well N = 1..4 Kelvin units (+ Maxwell) represent the PEG 1500 curve (closed-form bulk
    fit), with the spring || dashpot law as N = 0."""
    from fitting.bulk import fit_bulk
    from fitting.data import load_curve

    curve = load_curve(PEG_CSV)
    t0 = time.perf_counter()
    fit = fit_bulk(curve, "auto", n_max=4)
    wall = time.perf_counter() - t0
    rows = []
    kl, cl, rms0 = fit_linear(curve.time, curve.compliance)
    rows.append(
        {
            "n_kelvin": 0,
            "model": "spring || dashpot (linear law)",
            "n_params": 2,
            "rms_relative": f"{rms0:.3g}",
            "aicc": "",
            "chosen": "",
        }
    )
    for n, s in sorted(fit.selection.items()):
        rows.append(
            {
                "n_kelvin": n,
                "model": f"Maxwell + {n} Kelvin",
                "n_params": s["n_params"],
                "rms_relative": f"{s['rms_relative']:.3g}",
                "aicc": f"{s['aicc']:.2f}",
                "chosen": "yes" if n == fit.n_kelvin else "",
            }
        )
    for r in rows:
        r["fit_wall_s"] = round(wall, 1)
    return rows


def gradient_summary() -> list[str]:
    """Rows of benchmarks/results/gradient_cost.csv (checkpointing: memory vs recompute)."""
    p = RESULTS / "gradient_cost.csv"
    if not p.exists():
        return [
            "(benchmarks/results/gradient_cost.csv not found: run benchmarks/bench_gradient.py)"
        ]
    with open(p) as fh:
        rows = list(csv.DictReader(fh))
    keep = ("forward", "grad, checkpoint", "grad, no checkpoint", "jacfwd")
    out = ["| steps | variant | x forward | temp MB |", "|---:|---|---:|---:|"]
    for r in rows:
        if r["variant"] in keep:
            out.append(
                f"| {r['steps']} | {r['variant']} | {r['ratio_to_forward']} | {r['temp_MB']} |"
            )
    return out


def cost_study(size: str, steps: int, rounds: int, out: Path, info: dict) -> None:
    """Per-step cost of the knobs that change it, timed robustly: one compiled rollout of
    ``steps`` steps per variant, ``rounds`` rounds of all variants interleaved (ABAB..., so a
    change of machine load hits every variant alike); median and min per variant, and the ratio
    to the base in each round (median of the round ratios). float32: see bench_engine.py."""
    import statistics

    import jax

    from dem_jax import scenes
    from dem_jax.rollout import make_rollout

    n0, s0 = SIZES[size]["n"], SIZES[size]["seed"]
    vs = [("base: exponential N=2 skin 0.1", creep_overrides(n0, "exponential", 1.0, 0.1, s0, 2))]
    vs.append(("trapezoid", creep_overrides(n0, "trapezoid", 1.0, 0.1, s0, 2)))
    vs += [(f"N={nk}", creep_overrides(n0, "exponential", 1.0, 0.1, s0, nk)) for nk in (1, 3, 4)]
    vs += [
        (f"skin {sk:g}", creep_overrides(n0, "exponential", 1.0, sk, s0, 2)) for sk in (0.0, 0.3)
    ]
    vs += [
        (f"n={n}", creep_overrides(n, "exponential", 1.0, 0.1, s0, 2))
        for n in SIZES[size]["counts"]
        if n != n0
    ]
    progs = []
    for name, ov in vs:
        cfg = _load(
            CREEP_CFG,
            ov
            + [
                "time.dt=5e-6",
                f"time.record_every={steps}",
                f"time.steps={steps}",
                "time.allow_unstable_dt=true",
            ],
        )
        setup = scenes.build(cfg)
        fn = jax.jit(make_rollout(setup.sim, setup.measure, steps, 1))
        t0 = time.perf_counter()
        c = fn.lower(setup.material, setup.system).compile()
        comp = time.perf_counter() - t0
        jax.block_until_ready(c(setup.material, setup.system))  # warm
        progs.append((name, c, setup, comp))
        print(f"cost: compiled {name} ({comp:.1f} s)", flush=True)
    times = {name: [] for name, *_ in progs}
    for r in range(rounds):
        for name, c, setup, _ in progs:
            t0 = time.perf_counter()
            jax.block_until_ready(c(setup.material, setup.system))
            times[name].append(time.perf_counter() - t0)
        print(f"cost: round {r} done", flush=True)
    base = progs[0][0]
    rows = []
    for name, _, setup, comp in progs:
        ts = times[name]
        ratio = statistics.median(t / b for t, b in zip(ts, times[base], strict=True))
        p = int(setup.sim.scene.n)
        rows.append(
            {
                "variant": name,
                "particles": p,
                "steps": steps,
                "rounds": rounds,
                "median_s": round(statistics.median(ts), 4),
                "min_s": round(min(ts), 4),
                "time_ratio_to_base": round(ratio, 3),
                "particle_steps_per_s": f"{steps * p / statistics.median(ts):.3g}",
                "compile_s": round(comp, 1),
            }
        )
    from tradeoff_report import atomic_write

    atomic_write(out / "tradeoff_cost.csv", csv_text(rows, list(rows[0])))
    ns = [(r["particles"], r["median_s"]) for r in rows if r["variant"].startswith(("n=", "base"))]
    ns.sort()
    slope = math.log(ns[-1][1] / ns[0][1]) / math.log(ns[-1][0] / ns[0][0]) if len(ns) > 1 else 0
    md = [
        "# Per-step cost of the knobs (creep-test scene), interleaved timing",
        "",
        "Produced by `benchmarks/bench_tradeoff.py --cost` (function `cost_study`): each variant "
        f"compiled once as one rollout of {steps} steps",
        f"(dt = 5e-6 s; the cost per step does not depend on dt), then {rounds} rounds of all "
        "variants interleaved; `x base` is the",
        "median over rounds of (variant time / base time in the same round), robust to the "
        "load changes between rounds. Real measurements.",
        "",
        f"- command: `{info['cmd']}`",
        f"- date: {info['date']}; load average at start {info['load_start']}, at end "
        f"{loadavg_now()}",
        f"- machine: nproc = {info['nproc']}, CPU: {info['cpu']}; jax {info['jax']}; engine: "
        f"{info['engine']}",
        "",
        "| variant | particles | steps | median s | min s | x base | particle-steps/s | "
        "compile s |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        md.append(
            f"| {r['variant']} | {r['particles']} | {r['steps']} | {r['median_s']} | "
            f"{r['min_s']} | {r['time_ratio_to_base']} | {r['particle_steps_per_s']} | "
            f"{r['compile_s']} |"
        )
    md += [
        "",
        f"Log-log slope of the time per step vs particle count ({ns[0][0]}..{ns[-1][0]}): "
        f"{slope:.2f} (1 = linear cost).",
        "float32 vs float64: not here (x64 is process-wide); `engine_throughput.md` measured "
        "float32 1.78x faster (median) on the lattice benchmark.",
        "",
    ]
    atomic_write(out / "tradeoff_cost.md", "\n".join(md) + "\n")
    print(f"wrote {out}/tradeoff_cost.csv and .md")


LOG_LINE = re.compile(
    r"^(\w+)\s+(.+?)\s+wall\s+(\S+) s\s+compile\s+(\S+) s\s+err\s+(\S+) /\s+(\S+)\s+vs ?(.*)$"
)


def rows_from_log(log_path: Path, size: str, ref_fraction: float, n_records: int) -> list[dict]:
    """Rows of a run that stopped before writing its CSV, rebuilt from its printed lines (wall,
    compile, errors as measured) and its variants' specs (dt, steps: recomputed, deterministic).
    J_end is not printed: left empty."""
    names = {v["name"]: v for v in variants(size)}
    ref_v = dict(
        scene="creep_test",
        n=SIZES[size]["n"],
        scheme="exponential",
        dtype="float64",
        mass=1.0,
        skin=0.1,
        seed=SIZES[size]["seed"],
        n_kelvin=2,
        study="reference",
    )
    names["reference"] = {**ref_v, "name": "reference", "fraction": ref_fraction}
    names["reference, dt/2"] = {**ref_v, "name": "reference, dt/2", "fraction": ref_fraction / 2}
    limits: dict = {}
    rows = []
    for line in Path(log_path).read_text().splitlines():
        m = LOG_LINE.match(line)
        if not m or m.group(2) not in names:
            continue
        study, name, wall, comp, e1, e2, vs = m.groups()
        v = names[name]
        spec = spec_of(v, limits, n_records)
        steps = spec["k"] * n_records
        rows.append(
            {
                "study": study,
                "variant": name,
                "scene": "creep_test",
                "particles": v["n"],
                "scheme": v["scheme"],
                "dtype": v["dtype"],
                "dt_fraction": round(spec["dt"] / spec["limit"], 4),
                "dt_s": f"{spec['dt']:.4g}",
                "mass_scaling": v["mass"],
                "n_kelvin": v["n_kelvin"],
                "skin": v["skin"],
                "seed": v["seed"],
                "steps": steps,
                "wall_s": float(wall),
                "compile_s": float(comp),
                "particle_steps_per_s": f"{steps * v['n'] / float(wall):.3g}",
                "rel_rms_err": "" if e1 == "-" else e1,
                "max_rel_err": "" if e2 == "-" else e2,
                "error_vs": vs.strip(),
                "J_end_per_Pa": "",
                "note": "recovered from the log of run 1",
            }
        )
    return rows


def loadavg_now() -> str:
    from machine import loadavg

    return loadavg()


def machine_fields() -> dict:
    """cpu, nproc, jax, python, engine: the machine and code lines of every report."""
    import jax
    from bench_gradient import engine_description
    from machine import cpu_model

    return {
        "cpu": cpu_model(),
        "nproc": os.cpu_count(),
        "jax": jax.__version__,
        "python": platform.python_version(),
        "engine": engine_description(),
    }


def write_results(out: Path, rows, peg, curves, run: dict) -> None:
    """tradeoff.csv, tradeoff_peg_kelvin.csv (if any), tradeoff.md and the Pareto plot; ``run``:
    cmd, date, size, n0, load_start, load_end, total_s, ref_fraction, t_min."""
    from tradeoff_report import atomic_write, write_report

    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "tradeoff.csv", csv_text(rows, FIELDS))
    if peg:
        atomic_write(out / "tradeoff_peg_kelvin.csv", csv_text(peg, list(peg[0])))
    write_report(out, rows, peg, gradient_summary(), curves, dict(run, **machine_fields()))


def merge(args, size) -> None:
    """Report of run 1 (its log) + run 2 (its folder's tradeoff.csv, tradeoff_peg_kelvin.csv)."""
    log, part2 = Path(args.merge[0]), Path(args.merge[1])
    rows = rows_from_log(log, size, args.ref_fraction, args.records)
    with open(part2 / "tradeoff.csv") as fh:
        rows += list(csv.DictReader(fh))
    peg = []
    if (part2 / "tradeoff_peg_kelvin.csv").exists():
        with open(part2 / "tradeoff_peg_kelvin.csv") as fh:
            peg = list(csv.DictReader(fh))
    run = {
        "cmd": args.merge_cmd,
        "date": args.merge_date,
        "size": size,
        "n0": SIZES[size]["n"],
        "load_start": args.merge_load[0],
        "load_end": args.merge_load[1],
        "total_s": args.merge_total,
        "ref_fraction": args.ref_fraction,
        "t_min": 2 * _load(CREEP_CFG, [])["load"]["ramp"],
    }
    write_results(args.out, rows, peg, {}, run)
    print(f"wrote {args.out}/tradeoff.csv, tradeoff.md, tradeoff_pareto.png ({len(rows)} rows)")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--quick", action="store_const", const="quick", dest="size")
    g.add_argument("--full", action="store_const", const="full", dest="size")
    ap.add_argument("--ref-fraction", type=float, default=0.1, help="reference dt / stable step")
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--only", nargs="*", default=None, help="studies to run (default: all)")
    ap.add_argument(
        "--records",
        type=int,
        default=round(DURATION_S / RECORD_S),
        help="records of 1 ms (default 300: 0.3 s; fewer only to try the script)",
    )
    ap.add_argument("--n", type=int, default=None, help="base packing size (to try the script)")
    ap.add_argument("--cost", action="store_true", help="only the interleaved per-step cost study")
    ap.add_argument("--cost-steps", type=int, default=1000)
    ap.add_argument("--cost-rounds", type=int, default=5)
    ap.add_argument(
        "--skip-reference",
        action="store_true",
        help="no reference run (for --only particles linear lattice peg)",
    )
    ap.add_argument(
        "--merge",
        nargs=2,
        metavar=("LOG", "PART2"),
        help="write the report from a run's log (rows_from_log) and a second run's folder",
    )
    ap.add_argument("--merge-cmd", default="", help=argparse.SUPPRESS)
    ap.add_argument("--merge-date", default="", help=argparse.SUPPRESS)
    ap.add_argument("--merge-load", nargs=2, default=["?", "?"], help=argparse.SUPPRESS)
    ap.add_argument("--merge-total", type=float, default=0.0, help=argparse.SUPPRESS)
    ap.add_argument("--worker", nargs=2, metavar=("SPECS", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return worker(*args.worker)
    size = args.size or "quick"
    if args.n:
        SIZES[size]["n"] = args.n

    import jax

    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from machine import loadavg
    from tradeoff_report import atomic_write

    t_start = time.perf_counter()
    load_start = loadavg()
    date = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    if args.merge:
        return merge(args, size)
    if args.cost:
        cmd = "python " + shlex.join([os.path.relpath(sys.argv[0], ROOT)] + sys.argv[1:])
        info = dict(machine_fields(), cmd=cmd, date=date, load_start=load_start)
        return cost_study(size, args.cost_steps, args.cost_rounds, args.out, info)
    n_records = args.records
    n0 = SIZES[size]["n"]
    want = set(args.only) if args.only else None
    rows: list[dict] = []
    curves: dict = {}

    def log(r):
        # every row on disk as soon as it exists: a later failure loses nothing
        args.out.mkdir(parents=True, exist_ok=True)
        atomic_write(args.out / "tradeoff.partial.csv", csv_text(rows, FIELDS))
        print(
            f"{r['study']:9s} {r['variant']:34s} wall {r['wall_s']!s:>8} s  compile "
            f"{r['compile_s']!s:>5} s  err {r['rel_rms_err'] or '-':>9} / "
            f"{r['max_rel_err'] or '-':>9}"
            f"  vs {r['error_vs']}",
            flush=True,
        )

    limits: dict = {}
    ref_v = {
        "study": "reference",
        "scene": "creep_test",
        "n": n0,
        "scheme": "exponential",
        "dtype": "float64",
        "mass": 1.0,
        "skin": 0.1,
        "seed": SIZES[size]["seed"],
        "n_kelvin": 2,
    }
    ref_spec = spec_of(
        {**ref_v, "name": "reference", "fraction": args.ref_fraction}, limits, n_records
    )
    ramp = _load(CREEP_CFG, [])["load"]["ramp"]
    t_min = 2 * ramp
    ref_tj = ((np.arange(n_records) + 1) * RECORD_S, None)
    if not args.skip_reference:
        ref = simulate(ref_spec)
        ref_tj = (np.asarray(ref["time"]), np.asarray(ref["J"]))
        rows.append(
            row(
                {**ref_v, "name": "reference"}, ref_spec, ref, ref_tj, t_min, "ref", "the reference"
            )
        )
        log(rows[-1])
        curves["reference"] = ref_tj
        half = spec_of(
            {**ref_v, "name": "reference, dt/2", "fraction": args.ref_fraction / 2},
            limits,
            n_records,
        )
        res = simulate(half)
        rows.append(
            row(
                {**ref_v, "name": "reference, dt/2"},
                half,
                res,
                ref_tj,
                t_min,
                "ref",
                "convergence of the reference",
            )
        )
        log(rows[-1])

    todo = [v for v in variants(size) if want is None or v["study"] in want]
    specs = [spec_of(v, limits, n_records) for v in todo]
    f64 = [(v, s) for v, s in zip(todo, specs, strict=True) if v["dtype"] == "float64"]
    f32 = [(v, s) for v, s in zip(todo, specs, strict=True) if v["dtype"] == "float32"]
    for v, s in f64:
        res = simulate(s)
        against = {"ref": ref_tj, "": None}.get(v["error_vs"]) or curves.get(v["error_vs"])
        rows.append(row(v, s, res, against, t_min, v["error_vs"]))
        log(rows[-1])
        curves[v["name"]] = (np.asarray(res["time"]), np.asarray(res["J"]))
    if f32:
        for (v, s), res in zip(f32, run_float32([s for _, s in f32]), strict=True):
            rows.append(row(v, s, res, ref_tj, t_min, v["error_vs"]))
            log(rows[-1])

    if want is None or "particles" in want:
        pv = particle_variants(size)
        pres = [(v, s, simulate(s)) for v in pv for s in [spec_of(v, limits, n_records)]]
        big = next(
            r
            for v, s, r in pres
            if v["n"] == max(SIZES[size]["counts"]) and v["seed"] == SIZES[size]["seed"]
        )
        big_tj = (np.asarray(big["time"]), np.asarray(big["J"]))
        for v, s, res in pres:
            rows.append(row(v, s, res, big_tj, t_min, v["error_vs"]))
            log(rows[-1])
            curves[v["name"]] = (np.asarray(res["time"]), np.asarray(res["J"]))

    if want is None or "linear" in want:
        rows.append(linear_creep_row(n0, SIZES[size]["seed"], ref_tj[0], None, n_records, log))
    if want is None or "lattice" in want:
        rows += lattice_study(n_records, log)
    peg = peg_kelvin_fits() if want is None or "peg" in want else []

    load_end = loadavg()
    total = time.perf_counter() - t_start
    cmd = "python " + shlex.join([os.path.relpath(sys.argv[0], ROOT)] + sys.argv[1:])
    run = {
        "cmd": cmd,
        "date": date,
        "size": size,
        "n0": n0,
        "load_start": load_start,
        "load_end": load_end,
        "total_s": total,
        "ref_fraction": args.ref_fraction,
        "t_min": t_min,
    }
    write_results(args.out, rows, peg, curves, run)
    print(f"wrote {args.out}/tradeoff.csv, tradeoff.md, tradeoff_pareto.png in {total:.0f} s")


if __name__ == "__main__":
    main()
