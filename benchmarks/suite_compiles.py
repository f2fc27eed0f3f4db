"""Where the test suite's time goes: every XLA compile of a pytest run, by test and program.

A pytest plugin and its report. The plugin wraps JAX's backend compile (a private function,
``jax._src.compiler.backend_compile_and_load``: the script stops with a message if a JAX
release renames it) in every worker process and records, per compile, the program's name
(``jit_rollout``, ``jit_build``, ``jit_broadcast_in_dim``, ...), its seconds, the test that ran
it and, for compiles of ``BIG`` seconds or more, a hash of the program text; for the smaller ones
(eager operations and small helpers), the innermost ``dem_jax``/``fitting`` frame that asked for
it. Persistent-cache hits skip the backend compile, so what is recorded is what was compiled.
Compiles in the subprocesses some tests start are not seen.

Usage (from the repository root, venv active):
    SUITE_COMPILES_OUT=/tmp/sc PYTHONPATH=benchmarks python -m pytest -p suite_compiles
    python benchmarks/suite_compiles.py /tmp/sc

The report: compile seconds summed over the workers against the run's CPU time (give it with
``--cpu-s``, e.g. from ``/usr/bin/time``), split into programs of ``BIG`` s or more and the rest;
the programs compiled more than once (the same text: a persistent-cache miss, in the same
worker or in the other one); the test files and the call sites that compile the most.
"""

from __future__ import annotations

import argparse
import collections
import glob
import hashlib
import json
import os
import sys
import time
import traceback

BIG = 0.3  # s: compiles at least this long are hashed and counted as programs
_records: list = []
_test = ["(collection)"]


def _site() -> str:
    """The innermost frame of the package (or else of a test) on the stack."""
    frames = [f for f in traceback.extract_stack() if "/site-packages/" not in f.filename]
    ours = [f for f in frames if "/dem_jax/" in f.filename or "/fitting/" in f.filename]
    tests = [f for f in frames if "/tests/" in f.filename]
    f = (ours or tests or frames or [None])[-1]
    return "?" if f is None else f"{os.path.basename(f.filename)}:{f.lineno} {f.name}"


def _install():
    import pytest
    from jax._src import compiler

    try:
        original = compiler.backend_compile_and_load
    except AttributeError:
        raise pytest.UsageError(
            "suite_compiles: this jax has no compiler.backend_compile_and_load to wrap"
        ) from None

    def timed(backend, module, *args, **kwargs):
        t0 = time.perf_counter()
        out = original(backend, module, *args, **kwargs)
        dt = time.perf_counter() - t0
        try:
            name = module.operation.attributes["sym_name"].value
        except (KeyError, AttributeError):
            name = "?"
        if dt >= BIG:
            text = module.operation.get_asm(enable_debug_info=False)
            where = hashlib.sha1(text.encode()).hexdigest()[:16]
        else:
            where = _site()
        _records.append((name, dt, _test[0], where, time.time()))
        return out

    compiler.backend_compile_and_load = timed


def pytest_configure(config):
    if not os.environ.get("SUITE_COMPILES_OUT"):
        import pytest

        raise pytest.UsageError("suite_compiles: set SUITE_COMPILES_OUT to a folder for records")
    _install()


def pytest_runtest_setup(item):
    _test[0] = item.nodeid


def pytest_sessionfinish(session):
    out = os.environ["SUITE_COMPILES_OUT"]
    os.makedirs(out, exist_ok=True)
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    path = os.path.join(out, f"compiles_{worker}.json")
    with open(path + ".tmp", "w") as fh:
        json.dump(_records, fh)
    os.replace(path + ".tmp", path)


def report(folder: str, cpu_s: float | None, top: int) -> None:
    rows = []
    paths = sorted(glob.glob(os.path.join(folder, "compiles_*.json")))
    if not paths:
        sys.exit(f"suite_compiles: no compiles_*.json in {folder}")
    for path in paths:
        worker = os.path.basename(path)[len("compiles_") : -len(".json")]
        with open(path) as fh:
            rows += [(worker, *r) for r in json.load(fh)]
    if not rows:
        sys.exit(f"suite_compiles: the run in {folder} compiled nothing")
    big = [r for r in rows if r[2] >= BIG]
    small = [r for r in rows if r[2] < BIG]
    total = sum(r[2] for r in rows)
    share = f" ({100 * total / cpu_s:.0f} % of {cpu_s:.0f} CPU s)" if cpu_s else ""
    print(f"compiles: {len(rows)}, {total:.0f} s summed over the workers{share}")
    print(f"  programs >= {BIG} s: {len(big)}, {sum(r[2] for r in big):.0f} s")
    print(f"  smaller: {len(small)}, {sum(r[2] for r in small):.0f} s")
    by_text = collections.defaultdict(list)
    for r in big:
        by_text[r[4]].append(r)
    again_same = again_other = 0.0
    for runs in by_text.values():
        runs.sort(key=lambda r: r[5])
        for r in runs[1:]:
            if r[0] == runs[0][0]:
                again_same += r[2]
            else:
                again_other += r[2]
    print(
        f"  the same program compiled again: {again_same:.0f} s in the same worker, "
        f"{again_other:.0f} s in another"
    )
    for title, key, pool in (
        ("test files", lambda r: r[3].split("::")[0], rows),
        ("programs >= BIG s by name", lambda r: r[1], big),
        ("smaller compiles by call site", lambda r: r[4], small),
    ):
        seconds, count = collections.Counter(), collections.Counter()
        for r in pool:
            seconds[key(r)] += r[2]
            count[key(r)] += 1
        print(f"\n| {title} | compile s | compiles |\n|---|---:|---:|")
        for k, s in seconds.most_common(top):
            print(f"| {k} | {s:.1f} | {count[k]} |")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", help="the SUITE_COMPILES_OUT of the run")
    ap.add_argument("--cpu-s", type=float, help="the run's CPU time (user), for the share")
    ap.add_argument("--top", type=int, default=15)
    args = ap.parse_args(argv)
    report(args.folder, args.cpu_s, args.top)


if __name__ == "__main__":
    main()
