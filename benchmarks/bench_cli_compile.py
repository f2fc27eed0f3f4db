"""Cold and warm XLA compile of every shipped config, through the command a user runs.

For each ``configs/*.toml`` (``dem-jax fit`` for a config with a ``[fit]`` table, else
``dem-jax run``) and for ``dem-jax bench lattice`` (forward, and ``--grad``): a new empty cache
folder (``DEM_JAX_CACHE_DIR``, :mod:`dem_jax.cache`), then the command twice, each in a fresh
Python process: cold (compiles, writes the cache) and warm (what a second run of the same scene
sees). The child process calls the CLI's ``main`` in-process with JAX's monitoring listeners
registered, and reports:

* ``compile_s``: the XLA compile time the process paid (the sum of JAX's
  ``/jax/core/compile/backend_compile_duration`` events; a program loaded from the cache is
  not compiled and adds nothing);
* ``compiles``: how many programs XLA compiled; ``hits``: how many came from the cache;
* ``lower_s``: tracing + lowering (paid in every process: the cache key is the lowered
  program); ``wall_s``: the whole command in-process (build, compile, run, output).

``warm / cold`` is the row's compile_s ratio (issue 14's goal: <= 0.3 for every shipped config).
``--thresholds`` runs each command's cold/warm pair under several settings, one after the
other: as shipped; with JAX's own rule of caching only programs that compile for over a given
number of seconds (the setting before dem-jax lowered it to 0); without the packing disk cache
(:func:`dem_jax.packing.make_packing`), switched off in the child only.
Programs whose compile takes under ``jax_persistent_cache_min_compile_time_secs`` (1 s) are not
written to the cache, so a warm process still compiles those small ones.

Run time is bounded with ``--set`` overrides that shorten a run (``SHORT`` below) without
changing what is compiled; each row names its overrides.

Usage:
    python benchmarks/bench_cli_compile.py                  # every shipped config
    python benchmarks/bench_cli_compile.py --only creep_test.toml lattice_bench
    python benchmarks/bench_cli_compile.py --thresholds dem-jax 1 no-packings   # and without

Writes ``benchmarks/results/compile_times_cli.csv`` and ``.md`` (``--out`` for another folder).
"""

from __future__ import annotations

import argparse
import collections
import csv
import datetime
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = Path(__file__).resolve().parent / "results"
sys.path.insert(0, str(Path(__file__).resolve().parent))

# Overrides that shorten a command's run, not its programs' shapes: fewer records of the same
# chunk program, fewer optimizer iterations of the same compiled residual and Jacobian.
SHORT = {
    "creep_test.toml": ["time.duration=0.06"],
    "creep_recovery.toml": ["time.duration=0.12"],
    "pin_machine.toml": ["time.duration=0.05"],
    "pin_machine_2d.toml": ["time.duration=0.05"],
    # the LM fits through the rollout: one iteration, no reverse-mode sensitivity run (that
    # program's compile is then not counted: these rows are the forward and jacfwd programs)
    "fit_dem_peg1500_explicit.toml": ["fit.max_iter=1", "fit.sensitivity=false"],
    "fit_dem_peg1500_qs.toml": ["fit.max_iter=1", "fit.sensitivity=false"],
}
THRESHOLD_ENV = "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"
NO_PACKINGS = "DEM_JAX_BENCH_NO_PACKING_CACHE"  # this script's child only
FIELDS = [
    "command",
    "threshold",
    "cache",
    "compile_s",
    "compiles",
    "hits",
    "lower_s",
    "wall_s",
    "error",
]


def commands() -> list[tuple[str, list[str]]]:
    """(label, argv) of every shipped config's command, then the lattice bench's two."""
    import tomllib

    out = []
    for path in sorted((ROOT / "configs").glob("*.toml")):
        with open(path, "rb") as fh:
            verb = "fit" if "fit" in tomllib.load(fh) else "run"
        argv = [verb, str(path)]
        for item in SHORT.get(path.name, []):
            argv += ["--set", item]
        out.append((path.name, argv))
    bench = ["bench", "lattice", "--n", "10", "--steps", "200"]
    out.append(("lattice bench (forward)", bench))
    out.append(("lattice bench --grad", bench + ["--grad"]))
    return out


def _child(argv: list[str]) -> None:
    """In this fresh process: the CLI command ``argv`` with compile events counted."""
    import jax

    ev = collections.Counter()

    def duration(name, secs, **_):
        ev[name] += secs
        ev["n:" + name] += 1

    def event(name, **_):
        ev["n:" + name] += 1

    jax.monitoring.register_event_duration_secs_listener(duration)
    jax.monitoring.register_event_listener(event)
    if os.environ.get(NO_PACKINGS):  # the setting "no-packings": the packing disk cache off
        from dem_jax import cache

        entry = cache.entry
        cache.entry = lambda kind, key: None if kind == "packings" else entry(kind, key)
    from dem_jax_cli.main import main

    t0 = time.perf_counter()
    error = ""
    try:
        rc = main(argv)
        if rc:
            error = f"exit status {rc}"
    except SystemExit as e:
        error = f"exit status {e.code}" if e.code else ""
    wall = time.perf_counter() - t0
    row = {
        "compile_s": ev["/jax/core/compile/backend_compile_duration"],
        "compiles": ev["n:/jax/core/compile/backend_compile_duration"],
        "hits": ev["n:/jax/compilation_cache/cache_hits"],
        "lower_s": ev["/jax/core/compile/jaxpr_to_mlir_module_duration"]
        + ev["/jax/core/compile/jaxpr_trace_duration"],
        "wall_s": wall,
        "error": error,
    }
    print("RESULT " + json.dumps(row), flush=True)


def run_child(argv: list[str], cache_dir: str, cwd: str, threshold: str) -> dict:
    env = {**os.environ, "DEM_JAX_CACHE_DIR": cache_dir, "MPLBACKEND": "Agg"}
    env.pop(THRESHOLD_ENV, None)
    env.pop(NO_PACKINGS, None)
    if threshold == "no-packings":
        env[NO_PACKINGS] = "1"
    elif threshold != "dem-jax":
        env[THRESHOLD_ENV] = threshold
    p = subprocess.run(
        [sys.executable, __file__, "--child", "--", *argv],
        capture_output=True,
        text=True,
        env=env,
        cwd=cwd,
    )
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
    if not lines:
        tail = (p.stderr or p.stdout).strip().splitlines()[-1:] or ["no output"]
        return {"error": tail[0]}
    return json.loads(lines[-1][len("RESULT ") :])


def main(args=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="*", default=None, help="labels (or their start) to run")
    ap.add_argument("--out", type=Path, default=RESULTS, help="folder for the results files")
    ap.add_argument(
        "--thresholds",
        nargs="+",
        default=["dem-jax"],
        help="settings, a cold/warm pair each: 'dem-jax' (as shipped: every program cached, "
        "packings on disk), seconds (JAX's minimum compile time for caching; its default: 1), "
        "'no-packings' (as shipped but the packing disk cache off)",
    )
    ap.add_argument("--note", default="", help="a line on the machine's load, for the record")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("argv", nargs="*", help=argparse.SUPPRESS)
    a = ap.parse_args(args)
    if a.child:
        return _child(a.argv)
    from machine import loadavg, machine_info

    start, load0 = datetime.datetime.now(datetime.UTC), loadavg()
    rows = []
    for label, argv in commands():
        if a.only and not any(label.startswith(o) for o in a.only):
            continue
        for threshold in a.thresholds:  # interleaved per command: the load drifts
            with tempfile.TemporaryDirectory(prefix="dem-jax-cc-") as tmp:
                cache_dir = str(Path(tmp) / "xla")
                for kind in ("cold", "warm"):
                    got = run_child(argv, cache_dir, tmp, threshold)
                    cmd = "dem-jax " + shlex.join(argv).replace(str(ROOT) + "/", "")
                    rows.append({"command": cmd, "threshold": threshold, "cache": kind, **got})
                    print(json.dumps(rows[-1]), flush=True)
    info = machine_info()
    write(rows, a, start, load0, loadavg(), info)


def write(rows, a, start, load0, load1, info) -> None:
    a.out.mkdir(parents=True, exist_ok=True)
    with open(a.out / "compile_times_cli.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, FIELDS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)

    def f(v, fmt="{:.2f}"):
        return fmt.format(v) if isinstance(v, float) else str(v if v is not None else "")

    lines = [
        "# Cold and warm compile per shipped config, through the CLI",
        "",
        "Produced by `benchmarks/bench_cli_compile.py` (its docstring says what each column "
        "counts). Real measurements, one cold and one warm process per command.",
        "",
        f"- command: `python benchmarks/bench_cli_compile.py {shlex.join(sys.argv[1:])}`",
        f"- date: {start.isoformat(timespec='seconds')}; load average at start {load0}, "
        f"at end {load1}",
        f"- machine: nproc = {info['nproc']}, CPU: {info['cpu']}; jax {info['jax']} "
        f"({info['backend']})",
    ]
    if a.note:
        lines.append(f"- {a.note}")
    lines += [
        "",
        "| command | setting | cache | XLA compile s | programs compiled | cache hits "
        "| trace + lower s | wall s | warm / cold compile | error |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    cold = {}
    for r in rows:
        ratio = ""
        key = (r["command"], r["threshold"])
        if r["cache"] == "cold":
            cold[key] = r.get("compile_s")
        elif isinstance(cold.get(key), float) and isinstance(r.get("compile_s"), float):
            ratio = f"{r['compile_s'] / max(cold[key], 1e-9):.3f}"
        t = {"dem-jax": "as shipped", "no-packings": "no packing cache"}.get(
            r["threshold"], f"programs over {r['threshold']} s (JAX's threshold)"
        )
        lines.append(
            f"| `{r['command']}` | {t} | {r['cache']} | {f(r.get('compile_s'))} | "
            f"{f(r.get('compiles'))} | {f(r.get('hits'))} | {f(r.get('lower_s'))} | "
            f"{f(r.get('wall_s'))} | {ratio} | {r.get('error', '')} |"
        )
    from dem_jax.output import atomic_path

    with atomic_path(a.out / "compile_times_cli.md") as tmp:
        Path(tmp).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
