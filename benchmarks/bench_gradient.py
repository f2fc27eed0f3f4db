"""Cost of differentiating a DEM rollout: reverse mode (with and without checkpointing) and the
forward-mode Jacobian the default DEM fit uses, in time (relative to the forward run) and in the
memory of the compiled programs.

Scene and loss: ``configs/lattice_creep.toml`` with ``lattice.counts = [3, 3, 4]`` (36 spheres
in 3 x 3 columns between a fixed wall and a loaded platen, normal creep contacts with 2 Kelvin
units; ``time.dt = 2e-5`` s), the loss of :func:`fitting.dem.make_problem` (mean squared
relative residual of the simulated bulk compliance, interpolated at ``--points`` data times, to
a synthetic curve from parameters 10% away) over the 6 log parameters of the contact law
(k_M, c_M, k_K1, k_K2, c_K1, c_K2). The load ramp is a fixed fraction (``--ramp-fraction``)
of the rollout so that every length has the same shape of problem; the data times span
[ramp, end].

Per rollout length (``--steps``, default 1e2, 1e3, 1e4):

* ``forward``: ``jit(problem.loss)``.
* ``grad, checkpoint``: ``jit(value_and_grad(loss))`` with ``make_rollout(..., checkpoint=True)``
  (``jax.checkpoint`` on every block of ``record_every`` steps) and ``record_every`` the divisor
  of ``steps`` nearest ``sqrt(steps)``. Reverse mode then stores one system per record (R of
  them) and, while one block is re-run backwards, the per-step residuals of that block
  (``steps / R`` of them): memory ~ R |system| + (steps / R) |residuals|, smallest for
  R ~ sqrt(steps): it grows like sqrt(steps).
* ``grad, checkpoint, record_every fixed``: the same with ``--fixed-every`` steps per record at
  every length (records grow like steps): memory linear again, the reason for sqrt.
* ``grad, no checkpoint``: ``make_rollout(..., checkpoint=False)``: every step's residuals are
  stored, memory linear in steps.
* ``jacfwd``: ``jit(jacfwd(problem.residuals))``, the Jacobian of the residual vector with
  respect to the 6 log parameters (what :func:`fitting.dem.levenberg_marquardt` computes each
  iteration), with the checkpointed rollout (forward mode ignores ``jax.checkpoint``); its
  time relative to ``jit(problem.residuals)``.

Times: compile once, then ``--repeats`` runs of every configuration, the repeats interleaved
(round r runs each once); median and min. Memory: ``Compiled.memory_analysis()`` of each
program (jax 0.10: a ``CompiledMemoryStats`` with ``argument_size_in_bytes``,
``output_size_in_bytes``, ``alias_size_in_bytes``, ``temp_size_in_bytes``,
``generated_code_size_in_bytes`` (0 on XLA:CPU), their ``host_*`` twins (0), the buffer
assignment as a serialized proto, and ``peak_memory_in_bytes``). ``temp`` is the scratch XLA's
buffer assignment allocates for the whole program (the reverse-mode residual stacks live
there); ``peak`` here = argument + output + temp - alias. ``peak_memory_in_bytes`` is kept in
the CSV but not used: on XLA:CPU it stays at 3-4 kB for every program here, whatever the
rollout length (it does not see the buffers of the loops).

Usage:
    python benchmarks/bench_gradient.py --steps 100 1000 10000 --repeats 3

Writes ``benchmarks/results/gradient_cost.csv`` and ``.md``.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import math
import os
import shlex
import statistics
import subprocess
import sys
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _pin_engine_and_reexec() -> None:
    """``--engine REV``: re-run this script on dem_jax/ and fitting/ as committed at git REV
    (exported with ``git archive`` to a temporary folder put first on PYTHONPATH)."""
    if "--engine" not in sys.argv or os.environ.get("DEM_JAX_BENCH_ENGINE"):
        return
    import io
    import tarfile
    import tempfile

    rev = sys.argv[sys.argv.index("--engine") + 1]
    git = ["git", "-C", str(ROOT)]
    sha = subprocess.check_output(git + ["rev-parse", "--short", rev], text=True).strip()
    data = subprocess.run(
        git + ["archive", sha, "dem_jax", "fitting"], capture_output=True, check=True
    ).stdout
    out = Path(tempfile.mkdtemp(prefix=f"dem_jax_{sha}_"))
    with tarfile.open(fileobj=io.BytesIO(data)) as tf:
        tf.extractall(out, filter="data")
    os.environ["PYTHONPATH"] = os.pathsep.join(
        [str(out)] + [p for p in [os.environ.get("PYTHONPATH")] if p]
    )
    os.environ["DEM_JAX_BENCH_ENGINE"] = f"{sha} (git archive of {rev!r})"
    os.execv(sys.executable, [sys.executable, str(Path(__file__).resolve())] + sys.argv[1:])


def engine_description() -> str:
    pinned = os.environ.get("DEM_JAX_BENCH_ENGINE")
    if pinned:
        return pinned
    try:
        git = ["git", "-C", str(ROOT)]
        sha = subprocess.check_output(git + ["rev-parse", "--short", "HEAD"], text=True).strip()
        dirty = subprocess.check_output(
            git + ["status", "--porcelain", "--", "dem_jax", "fitting"], text=True
        ).strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return f"working tree at {sha}" + (
        " with uncommitted changes in dem_jax/fitting" if dirty else ""
    )


_pin_engine_and_reexec()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)  # as the DEM fit (fitting/dem_mode.py)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from machine import loadavg, machine_info  # noqa: E402  (benchmarks/machine.py)

from dem_jax import creep  # noqa: E402
from fitting import dem  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
CONFIG = ROOT / "configs" / "lattice_creep.toml"
DT = 2e-5
PARTICLES = 36  # lattice.counts = [3, 3, 4]
# The contact law of configs/lattice_creep.toml (2 Kelvin units: 6 log parameters).
TRUE = creep.CreepParams(k_maxwell=1e3, c_maxwell=1e3, k_kelvin=[2e3, 5e3], c_kelvin=[20.0, 500.0])
FIELDS = [
    "steps",
    "variant",
    "record_every",
    "records",
    "repeats",
    "compile_s",
    "median_s",
    "min_s",
    "ratio_to_forward",
    "ratio_to_forward_min",
    "temp_MB",
    "argument_MB",
    "output_MB",
    "alias_MB",
    "peak_MB",
    "peak_memory_in_bytes",
    "per_step_ms",
]
VARIANTS = [
    "forward",
    "grad, checkpoint",
    "grad, checkpoint, record_every fixed",
    "grad, no checkpoint",
    "residuals (forward)",
    "jacfwd",
]


def sqrt_divisor(steps: int) -> int:
    """The divisor of ``steps`` nearest sqrt(steps) (the larger on a tie)."""
    divs = [d for d in range(1, steps + 1) if steps % d == 0]
    r = math.sqrt(steps)
    return min(divs, key=lambda d: (abs(d - r), -d))


def make(steps: int, record_every: int, checkpoint: bool, args, d_data=None):
    """The fit problem of :func:`fitting.dem.make_problem` with a rollout of exactly ``steps``."""
    ramp = args.ramp_fraction * steps * DT
    # make_problem runs to t_max + ramp / 2, rounded up to whole records: end at steps * dt.
    t_max = steps * DT - 0.5 * ramp - 0.25 * DT
    t_data = np.geomspace(ramp, t_max, args.points)
    ov = [
        "lattice.counts=[3, 3, 4]",
        f"time.record_every={record_every}",
        f"load.ramp={ramp!r}",
        f"time.dt={DT!r}",
    ]
    with open(CONFIG, "rb") as fh:
        raw = tomllib.load(fh)
    guess = jax.tree_util.tree_map(lambda x: np.asarray(x) * 1.1, TRUE)
    dd = np.ones_like(t_data) if d_data is None else d_data
    prob = dem.make_problem(raw, t_data, dd, guess, None, checkpoint=checkpoint, overrides=ov)
    if prob.setup.steps != steps:
        raise RuntimeError(f"rollout has {prob.setup.steps} steps, wanted {steps}")
    if prob.setup.sim.scene.n != PARTICLES:
        raise RuntimeError(f"scene has {prob.setup.sim.scene.n} particles, wanted {PARTICLES}")
    return prob


def mem(compiled) -> dict:
    m = compiled.memory_analysis()
    arg, out = m.argument_size_in_bytes, m.output_size_in_bytes
    alias, temp = m.alias_size_in_bytes, m.temp_size_in_bytes
    return {
        "temp_MB": temp / 1e6,
        "argument_MB": arg / 1e6,
        "output_MB": out / 1e6,
        "alias_MB": alias / 1e6,
        "peak_MB": (arg + out + temp - alias) / 1e6,
        "peak_memory_in_bytes": int(getattr(m, "peak_memory_in_bytes", 0) or 0),
    }


def build(steps: int, args) -> dict:
    """variant -> (compiled, argument, record_every, compile_s, memory) for one length."""
    every = sqrt_divisor(steps)
    synth = make(steps, every, True, args)
    d_data = np.asarray(jax.jit(synth.simulate)(jnp.asarray(dem._theta(TRUE))))
    p_ck = make(steps, every, True, args, d_data)
    p_fix = make(steps, args.fixed_every, True, args, d_data)
    p_no = make(steps, every, False, args, d_data)
    theta = jnp.asarray(p_ck.theta_fixed)
    fns = {
        "forward": (p_ck.loss, every),
        "grad, checkpoint": (jax.value_and_grad(p_ck.loss), every),
        "grad, checkpoint, record_every fixed": (jax.value_and_grad(p_fix.loss), args.fixed_every),
        "grad, no checkpoint": (jax.value_and_grad(p_no.loss), every),
        "residuals (forward)": (p_ck.residuals, every),
        "jacfwd": (jax.jacfwd(p_ck.residuals), every),
    }
    out = {}
    for name, (fn, k) in fns.items():
        t0 = time.perf_counter()
        c = jax.jit(fn).lower(theta).compile()
        jax.block_until_ready(c(theta))
        out[name] = (c, theta, k, time.perf_counter() - t0, mem(c))
        print(f"compiled steps={steps:6d} {name:38s} {out[name][3]:6.1f} s", flush=True)
    # the gradients agree (a sanity check that all variants compute the same thing)
    g_ck = np.asarray(out["grad, checkpoint"][0](theta)[1])
    g_no = np.asarray(out["grad, no checkpoint"][0](theta)[1])
    jm = np.asarray(out["jacfwd"][0](theta))
    r = np.asarray(out["residuals (forward)"][0](theta))
    g_jac = 2.0 * jm.T @ r
    scale = np.max(np.abs(g_ck))
    out["_check"] = {
        "grad_ck_vs_no": float(np.max(np.abs(g_ck - g_no)) / scale),
        "grad_vs_jacfwd": float(np.max(np.abs(g_ck - g_jac)) / scale),
        "loss": float(out["forward"][0](theta)),
    }
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, nargs="+", default=[100, 1000, 10000])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--points", type=int, default=20, help="data points (residuals)")
    ap.add_argument("--ramp-fraction", type=float, default=0.2, help="load ramp / rollout time")
    ap.add_argument("--fixed-every", type=int, default=10, help="record_every of the fixed variant")
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument(
        "--engine",
        default=None,
        metavar="REV",
        help="measure dem_jax/ and fitting/ as committed at git REV instead of the working tree",
    )
    args = ap.parse_args(argv)

    load_start = loadavg()
    date = datetime.datetime.now().isoformat(timespec="seconds")
    built = {s: build(s, args) for s in args.steps}
    times = {(s, v): [] for s in args.steps for v in VARIANTS}
    for r in range(args.repeats):
        for s in args.steps:
            for v in VARIANTS:
                c, theta, *_ = built[s][v]
                t0 = time.perf_counter()
                jax.block_until_ready(c(theta))
                times[(s, v)].append(time.perf_counter() - t0)
                print(f"round {r} steps={s:6d} {v:38s} {times[(s, v)][-1]:8.3f} s", flush=True)
    load_end = loadavg()

    rows = []
    for s in args.steps:
        for v in VARIANTS:
            c, theta, k, t_c, m = built[s][v]
            ts = times[(s, v)]
            base = "residuals (forward)" if v == "jacfwd" else "forward"
            bt = times[(s, base)]
            med = statistics.median(ts)
            rows.append(
                {
                    "steps": s,
                    "variant": v,
                    "record_every": k,
                    "records": s // k,
                    "repeats": len(ts),
                    "compile_s": round(t_c, 2),
                    "median_s": round(med, 4),
                    "min_s": round(min(ts), 4),
                    "ratio_to_forward": round(med / statistics.median(bt), 2),
                    "ratio_to_forward_min": round(min(ts) / min(bt), 2),
                    **{kk: (round(vv, 3) if isinstance(vv, float) else vv) for kk, vv in m.items()},
                    "per_step_ms": round(1e3 * med / s, 4),
                }
            )
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "gradient_cost.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=FIELDS)
        w.writeheader()
        w.writerows(rows)
    checks = {s: built[s]["_check"] for s in args.steps}
    write_md(args, rows, checks, date, load_start, load_end)
    print(f"wrote {args.out / 'gradient_cost.csv'} and {args.out / 'gradient_cost.md'}")


def _growth(rows, variant, key):
    sel = sorted((r for r in rows if r["variant"] == variant), key=lambda r: r["steps"])
    if len(sel) < 2 or sel[0][key] <= 0:
        return None
    a, b = sel[0], sel[-1]
    return math.log(b[key] / a[key]) / math.log(b["steps"] / a["steps"])


def _fit_line(xs, ys):
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    sxx = sum((x - mx) ** 2 for x in xs)
    b = sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sxx
    return b, my - b * mx


def memory_model(rows) -> list[str]:
    """temp ~ a + R s_rec + (steps / R) s_step: s_step from the plain gradient (every step
    stored), s_rec from the fixed record_every variant; predicts the sqrt variant."""
    plain = [r for r in rows if r["variant"] == "grad, no checkpoint"]
    fixed = [r for r in rows if r["variant"] == "grad, checkpoint, record_every fixed"]
    sq = [r for r in rows if r["variant"] == "grad, checkpoint"]
    if len(plain) < 2 or len(fixed) < 2 or not sq:
        return []
    s_step, _ = _fit_line([r["steps"] for r in plain], [r["temp_MB"] for r in plain])
    k = fixed[0]["record_every"]
    # fixed: temp = a + R s_rec + k s_step with R = steps / k
    s_rec, a = _fit_line([r["records"] for r in fixed], [r["temp_MB"] for r in fixed])
    a -= k * s_step
    out = [
        "",
        "Memory model of the checkpointed gradient, temp ~ a + R s_rec + (steps / R) s_step "
        "(R records):",
        f"s_step = {1e3 * s_step:.1f} kB per step (slope of the plain gradient's temp), "
        f"s_rec = {1e3 * s_rec:.1f} kB per record",
        f"(slope of the fixed-record_every variant), a = {a:.2f} MB. Predicted vs measured "
        "for record_every ~ sqrt(steps):",
        "",
        "| steps | R | predicted temp MB | measured temp MB |",
        "|---:|---:|---:|---:|",
    ]
    for r in sq:
        pred = a + r["records"] * s_rec + r["record_every"] * s_step
        out.append(f"| {r['steps']} | {r['records']} | {pred:.2f} | {r['temp_MB']:.2f} |")
    r_opt = math.sqrt(s_step / s_rec) if s_rec > 0 else float("nan")
    out += [
        "",
        f"The minimum over R is at R = sqrt(steps s_step / s_rec) = {r_opt:.1f} sqrt(steps), "
        f"temp ~ a + 2 sqrt(steps s_step s_rec): the",
        "sqrt(steps) growth of the table. Records ~ sqrt(steps) is therefore the right shape "
        "(a constant factor off the",
        "optimum costs little: the sum of the two terms is flat near it); a fixed record_every "
        "grows linearly (R s_rec), and",
        "no checkpointing stores every step (steps s_step).",
    ]
    return out


def findings(rows, points: int) -> list[str]:
    by = {(r["steps"], r["variant"]): r for r in rows}
    steps = sorted({r["steps"] for r in rows})
    lo, hi = steps[0], steps[-1]

    def rng(v, key="ratio_to_forward"):
        vals = [by[(s, v)][key] for s in steps]
        return f"{min(vals):.1f}-{max(vals):.1f}"

    ck, no = by[(hi, "grad, checkpoint")], by[(hi, "grad, no checkpoint")]
    jf = by[(hi, "jacfwd")]
    per_tangent = (jf["ratio_to_forward"] - 1) / 6
    p_break = (ck["ratio_to_forward"] - 1) / per_tangent
    n_res = points
    return [
        "",
        "Reading:",
        "",
        f"- Reverse mode with checkpointing costs {rng('grad, checkpoint')}x the forward run "
        "(forward, the re-run of each block, and",
        "  its backward pass); its memory grows like sqrt(steps): "
        f"{by[(lo, 'grad, checkpoint')]['temp_MB']:.2f} MB at {lo} steps, "
        f"{ck['temp_MB']:.2f} MB at {hi}.",
        f"- Without checkpointing it is not cheaper but {rng('grad, no checkpoint')}x: it "
        "saves the re-run but stores and",
        f"  re-reads every step's residuals ({no['temp_MB']:.0f} MB at {hi} steps, linear): "
        "at 36 particles memory traffic, not",
        "  arithmetic, sets the price. Per particle that is "
        f"{1e3 * no['temp_MB'] / hi / PARTICLES:.2f} kB per step: 1000 particles x 1e5 steps would",
        f"  need ~{no['temp_MB'] / hi / PARTICLES * 1000 * 1e5 / 1e3:.0f} GB; checkpointing is the "
        "only workable reverse mode at fit sizes.",
        f"- The forward-mode Jacobian of the residual vector (6 tangents) costs "
        f"{rng('jacfwd')}x one residual evaluation",
        f"  ({jf['ratio_to_forward']:.1f}x at {hi} steps: about "
        f"{per_tangent:.2f} forward per tangent on top of the primal) "
        "and its memory does",
        f"  not depend on the rollout length ({jf['temp_MB']:.2f} MB). One Levenberg–Marquardt "
        "iteration (a Jacobian and",
        "  one or more trial residual evaluations) thus costs about "
        f"{jf['ratio_to_forward'] + 1:.0f} forward runs, vs "
        f"{ck['ratio_to_forward']:.1f} for one reverse-mode gradient",
        "  step of L-BFGS/Adam, which needs many more iterations (fitting/dem.py: 40 L-BFGS "
        "iterations vs a handful",
        "  of LM ones on the lattice test problem).",
        f"- Per gradient, reverse mode ({ck['ratio_to_forward']:.1f}x, whatever the parameter "
        f"count p) beats forward mode (~1 + {per_tangent:.2f} p) once",
        f"  p > ~{p_break:.0f}; but LM needs the Jacobian of all {n_res} residuals, which "
        f"reverse mode would build from {n_res} backward passes.",
        "  With 6 parameters forward mode is the right choice for the default fit; reverse mode "
        "is the tool for many",
        "  parameters and one scalar (per-particle fields: `fitting.dem.sensitivity`).",
    ]


def write_md(args, rows, checks, date, load_start, load_end) -> None:
    info = machine_info()
    cmd = "python " + shlex.join([os.path.relpath(sys.argv[0], ROOT)] + sys.argv[1:])
    peaks = [r["peak_memory_in_bytes"] / 1e3 for r in rows]
    peak_lo, peak_hi = min(peaks), max(peaks)
    md = [
        "# Gradient cost of a DEM rollout (reverse mode, checkpointing, forward-mode Jacobian)",
        "",
        "Scene: `configs/lattice_creep.toml` with `lattice.counts = [3, 3, 4]` (36 spheres in "
        "columns between a fixed wall",
        "and a loaded platen, normal creep contacts with 2 Kelvin units, dt = 2e-5 s, float64), "
        f"load ramp = {args.ramp_fraction} x the",
        f"rollout. Loss: `fitting.dem.make_problem`'s (mean squared relative residual at "
        f"{args.points} data times in [ramp, end]",
        "against a synthetic curve from parameters 10% away), over the 6 log parameters of the "
        "contact law.",
        "Produced by `benchmarks/bench_gradient.py`; see its docstring for the variants.",
        "",
        f"- command: `{cmd}`",
        f"- date: {date}; load average at start {load_start}, at end {load_end}; engine: "
        f"{engine_description()}",
        f"- machine: nproc = {info['nproc']}, CPU: {info['cpu']}; jax {info['jax']} "
        f"({info['backend']}), numpy {info['numpy']}, Python {info['python']}",
        "- times: compiled once, then "
        f"{args.repeats} runs of each program, interleaved; median (min). The machine (2 "
        "cores) was shared",
        "  with other jobs: +-20 % between runs, sometimes 1.8x; the ratios compare runs of one "
        "round.",
        "- memory: `jax.jit(f).lower(theta).compile().memory_analysis()` (jax 0.10: "
        "`CompiledMemoryStats`: `temp_size_in_bytes`,",
        "  `argument_size_in_bytes`, `output_size_in_bytes`, `alias_size_in_bytes`, "
        "`generated_code_size_in_bytes`, `host_*` twins,",
        "  `serialized_buffer_assignment_proto`, `peak_memory_in_bytes`). temp: XLA's scratch "
        "for the whole program, where",
        "  reverse mode keeps its residuals; peak = argument + output + temp - alias. "
        "Arguments and outputs are tiny (6",
        "  parameters, a loss, a gradient; the scene's constants are baked into the program). "
        "`peak_memory_in_bytes` (in the",
        f"  CSV) is not used: on XLA:CPU it stays at {peak_lo:.0f}-{peak_hi:.0f} kB for every "
        "program here, whatever the rollout length.",
        "",
        "| steps | variant | record_every | records | s (median) | s (min) | x forward | "
        "x forward (min) | temp MB | peak MB | compile s |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        md.append(
            f"| {r['steps']} | {r['variant']} | {r['record_every']} | {r['records']} | "
            f"{r['median_s']:.4f} | {r['min_s']:.4f} | {r['ratio_to_forward']:.2f} | "
            f"{r['ratio_to_forward_min']:.2f} | {r['temp_MB']:.3f} | {r['peak_MB']:.3f} | "
            f"{r['compile_s']:.1f} |"
        )
    md += [
        "",
        "`x forward`: time over `forward` (jit of the loss); for `jacfwd`, over `residuals "
        "(forward)` (jit of the residual",
        "vector). `jacfwd` (6 tangents) and `residuals` use the checkpointed rollout; forward "
        "mode ignores `jax.checkpoint`.",
        "",
        "Growth of memory with the rollout length, exponent b of temp ~ steps^b between the "
        "shortest and longest rollout:",
        "",
        "| variant | b (temp) | b (time) |",
        "|---|---:|---:|",
    ]
    for v in VARIANTS:
        bm, bt = _growth(rows, v, "temp_MB"), _growth(rows, v, "median_s")
        if bm is None and bt is None:
            continue
        md.append(
            f"| {v} | {'' if bm is None else f'{bm:.2f}'} | {'' if bt is None else f'{bt:.2f}'} |"
        )
    md += memory_model(rows)
    md += findings(rows, args.points)
    md += ["", "Cross-checks (relative to max |gradient|):", ""]
    for s, c in checks.items():
        md.append(
            f"- steps {s}: loss {c['loss']:.3e}; checkpointed vs plain gradient "
            f"{c['grad_ck_vs_no']:.1e}; gradient vs 2 J^T r from jacfwd {c['grad_vs_jacfwd']:.1e}"
        )
    md.append("")
    (args.out / "gradient_cost.md").write_text("\n".join(md) + "\n")


if __name__ == "__main__":
    main()
