"""Creep contact law throughput: contact updates per second of a jitted scan of vmapped steps.

One "contact update" is one :func:`dem_jax.creep.step` of one contact (normal direction, scalar
force, N Kelvin units). The kernel is ``lax.scan`` over ``--steps`` time steps of
``jax.vmap(creep.step)`` over ``--contacts`` contacts, fed a precomputed displacement-increment
array of shape (steps, contacts) as a DEM force loop would be. Compile time is measured apart and
excluded; each configuration is timed ``--repeats`` times (``block_until_ready``) and the median is
reported.

Configurations: scheme (trapezoid, exponential) x dtype (float32, float64) x coefficients
("shared": one parameter set for every contact, ``in_axes=None``; "per-contact": a parameter set
per contact, as when contact parameters vary through the bed).

Usage:
    python benchmarks/bench_creep.py --contacts 100000 --steps 100 --repeats 5

Writes ``benchmarks/results/creep_throughput.csv`` and ``.md`` (command, machine, table).
"""

from __future__ import annotations

import argparse
import csv
import datetime
import os
import shlex
import statistics
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from machine import machine_info  # noqa: E402  (benchmarks/machine.py)

from dem_jax import creep  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
FIELDS = [
    "scheme",
    "dtype",
    "coeffs",
    "contacts",
    "steps",
    "n_kelvin",
    "compile_s",
    "median_s",
    "min_s",
    "updates_per_s",
]


def make_params(n_contacts: int, n_kelvin: int, per_contact: bool, dtype) -> creep.CreepParams:
    """A margarine-like element (tau_M = 1e-2 s, tau_K = 5e-3 .. 5e-2 s), SI units.

    per_contact: every leaf gets a leading contact axis, values scattered by +-50 %.
    """
    km, cm = 2e5, 2e3
    kk = np.geomspace(1e5, 4e4, n_kelvin)
    ck = kk * np.geomspace(5e-3, 5e-2, n_kelvin)
    if per_contact:
        s = np.random.default_rng(0).uniform(0.5, 1.5, (4, n_contacts))
        km, cm = km * s[0], cm * s[1]
        kk, ck = kk * s[2][:, None], ck * s[3][:, None]
    return creep.CreepParams(*(np.asarray(a, dtype) for a in (km, cm, kk, ck)))


def bench_one(scheme, dtype, per_contact, n_contacts, n_steps, n_kelvin, repeats, dt=1e-4):
    coeffs = creep.coefficients(make_params(n_contacts, n_kelvin, per_contact, dtype), dt, scheme)
    vstep = jax.vmap(creep.step, in_axes=(0 if per_contact else None, 0, 0))

    @jax.jit
    def run(coeffs, state, du):
        def body(s, d):
            s, _ = vstep(coeffs, s, d)
            return s, None

        state, _ = jax.lax.scan(body, state, du)
        return state

    rng = np.random.default_rng(1)
    du = jnp.asarray(1e-7 * rng.uniform(-0.5, 1.0, (n_steps, n_contacts)), dtype)
    state = creep.CreepState(jnp.zeros(n_contacts, dtype), jnp.zeros((n_contacts, n_kelvin), dtype))

    t0 = time.perf_counter()
    compiled = run.lower(coeffs, state, du).compile()
    compile_s = time.perf_counter() - t0

    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = compiled(coeffs, state, du)
        jax.block_until_ready(out)
        times.append(time.perf_counter() - t0)
    f = np.asarray(out.f)
    assert f.dtype == dtype and np.all(np.isfinite(f)), "benchmark kernel produced bad forces"
    med = statistics.median(times)
    return {
        "scheme": scheme,
        "dtype": np.dtype(dtype).name,
        "coeffs": "per-contact" if per_contact else "shared",
        "contacts": n_contacts,
        "steps": n_steps,
        "n_kelvin": n_kelvin,
        "compile_s": round(compile_s, 3),
        "median_s": round(med, 4),
        "min_s": round(min(times), 4),
        "updates_per_s": float(f"{n_contacts * n_steps / med:.4g}"),
    }


def table(rows) -> str:
    head = "| scheme | dtype | coeffs | contact updates/s | median s | min s | compile s |"
    lines = [head, "|---|---|---|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(
            f"| {r['scheme']} | {r['dtype']} | {r['coeffs']} | {r['updates_per_s']:.3g} | "
            f"{r['median_s']:.4f} | {r['min_s']:.4f} | {r['compile_s']:.2f} |"
        )
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--contacts", type=int, default=100_000, help="contacts per step")
    ap.add_argument("--steps", type=int, default=100, help="time steps in one scan")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs per configuration")
    ap.add_argument("--kelvin", type=int, default=2, help="Kelvin units N")
    ap.add_argument("--out", type=Path, default=RESULTS, help="folder for the .csv and .md")
    ap.add_argument("--note", default="", help="free text added to the .md (e.g. machine load)")
    args = ap.parse_args(argv)

    rows = []
    for scheme in ("trapezoid", "exponential"):
        for dtype in (np.float32, np.float64):
            for per_contact in (False, True):
                r = bench_one(
                    scheme, dtype, per_contact, args.contacts, args.steps, args.kelvin, args.repeats
                )
                rows.append(r)
                print(
                    f"{scheme:12s} {r['dtype']:8s} {r['coeffs']:12s} "
                    f"{r['updates_per_s']:10.3g} updates/s  (median {r['median_s']:.4f} s)",
                    flush=True,
                )

    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "creep_throughput.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=FIELDS)
        w.writeheader()
        w.writerows(rows)

    info = machine_info()
    argv_shown, skip = [], False  # the command as run, less the free-text --note
    for a in sys.argv[1:]:
        if skip or a.startswith("--note"):
            skip = a == "--note"
            continue
        argv_shown.append(a)
    cmd = "python " + shlex.join([os.path.relpath(sys.argv[0])] + argv_shown)
    md = [
        "# Creep contact law throughput",
        "",
        "Contact updates per second: one `creep.step` of one contact (normal direction, scalar,",
        f"N = {args.kelvin} Kelvin units), in a jitted `lax.scan` of `jax.vmap(creep.step)` over",
        f"{args.contacts} contacts x {args.steps} steps; compile time excluded; median of",
        f"{args.repeats} runs. Produced by `benchmarks/bench_creep.py`.",
        "",
        f"- command: `{cmd}`",
        f"- date: {datetime.datetime.now().isoformat(timespec='seconds')}",
        f"- machine: nproc = {info['nproc']}, CPU: {info['cpu']}",
        f"- jax {info['jax']} ({info['backend']}: {info['devices']}), "
        f"numpy {info['numpy']}, Python {info['python']}",
        "",
        table(rows),
        "",
        "Notes:",
        "- The machine is shared with other work and noisy: repeats of one configuration can",
        "  differ up to ~2x (compare median and min), and whole runs by as much; compare rows",
        "  of one run, not runs of different days.",
        "- shared: one coefficient set for all contacts (`in_axes=None`); per-contact: one per",
        "  contact (coefficient arrays streamed from memory every step).",
    ]
    if args.note:
        md.append(f"- {args.note}")
    if argv_shown != sys.argv[1:]:
        md.append("- (the command above omits its --note text, which is the note above)")
    (args.out / "creep_throughput.md").write_text("\n".join(md) + "\n")
    print()
    print(table(rows))
    print(f"\nwrote {args.out / 'creep_throughput.csv'} and {args.out / 'creep_throughput.md'}")


if __name__ == "__main__":
    main()
