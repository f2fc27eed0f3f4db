"""Explicit vs quasi-static creep test (issue 13): J(t), rollout time, solver iterations.

The compression creep test of configs/creep_test.toml's law (no mass scaling), 0.3 s, for each
sphere count: explicit at the shipped dt (8e-6 s) and quasi-static at 1 ms. Reports per N the
J(t) relative rms difference over t >= 2 ramps, the rollout times (first call: compile
included; second call: compile excluded), their ratio, and the quasi-static solver's mean
Krylov iterations and Newton systems per step (or the error that stopped it). One JSON line per
(N, integrator) on stdout. Both runs without particle spin unless ``--rotation`` (with spin the
quasi-static run needs ``--inertia``: docs/quasistatic.md, limitations):

    python benchmarks/bench_quasistatic.py --n 100 400 [--tolerance 1e-6 1e-4] [--duration 0.3]

Several tolerances give one quasi-static run each (``quasistatic@TOL`` in the J(t) lines).

``--mass-scaling S [S ...]`` adds one run per S: explicit with ``time.mass_scaling = S`` at
the step that grows with it (8e-6 s x sqrt(S), rounded down so that the records stay 1 ms
apart), the cheapest explicit setting of a given accuracy (docs/tradeoff.md: x10 gave 0.46 %);
its J(t) is compared with the unscaled explicit run's, as the quasi-static one's.

Timing: every run is called once (``seconds_first``: compile, or the persistent cache's load,
plus the run), then ``--repeat`` rounds call every run of that N once more, interleaved (the
machine is noisy: the ratios come from the same rounds); ``seconds_run`` is the best of them
(compile excluded). The persistent compilation cache (dem_jax.cache) is on as in the CLI:
``DEM_JAX_CACHE_DIR=off`` pays every compile; a second process with the same folder shows
the warm (cache-loaded) first call.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import jax
import numpy as np

DT_EXPLICIT = 8e-6  # s: configs/creep_test.toml's step (no mass scaling)


def config(n, integrator, duration, tolerance, max_newton, rotation, inertia=False, scaling=1.0):
    from dem_jax import scenes

    over = [
        f"contact.rotation={str(rotation).lower()}",
        "load.mode=compression",
        f"packing.n_particles={n}",
        f"time.duration={duration}",
        "output.frames=false",
    ]
    if integrator == "quasistatic":
        over += [
            "time.integrator=quasistatic",
            "time.dt=1e-3",
            "time.record_every=1",
            f"time.tolerance={tolerance}",
            f"time.max_newton={max_newton}",
            f"time.inertia={str(inertia).lower()}",
        ]
    elif integrator == "explicit-scaled":  # the stable step grows as sqrt(mass)
        per_record = math.ceil(1e-3 / (DT_EXPLICIT * math.sqrt(scaling)))
        over += [
            f"time.mass_scaling={scaling}",
            f"time.dt={1e-3 / per_record!r}",
            f"time.record_every={per_record}",
        ]
    return scenes.load_config("configs/creep_test.toml", over)


def call(setup):
    """One rollout of the whole run in one compiled chunk: (seconds, /creep records)."""
    from dem_jax import rollout

    t0 = time.perf_counter()
    system, rec, _ = rollout.run(
        setup.sim,
        setup.material,
        setup.system,
        setup.steps,
        setup.record_every,
        setup.measure,
        chunk_records=setup.steps // setup.record_every,
        progress=False,
    )  # fmt: skip  (one chunk: one compilation)
    jax.block_until_ready(system.pos)
    return time.perf_counter() - t0, rec


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[100, 400, 1000])
    ap.add_argument("--duration", type=float, default=0.3)
    ap.add_argument("--tolerance", type=float, nargs="+", default=[1e-6])
    ap.add_argument("--max-newton", type=int, default=20)
    ap.add_argument(
        "--repeat", type=int, default=3, help="interleaved timed rounds after the first"
    )
    ap.add_argument("--skip-explicit", action="store_true")
    ap.add_argument(
        "--rotation",
        action="store_true",
        help="particle spin in both runs (the quasi-static one then needs --inertia)",
    )
    ap.add_argument("--inertia", action="store_true", help="quasi-static: time.inertia = true")
    ap.add_argument(
        "--mass-scaling",
        type=float,
        nargs="+",
        default=[],
        help="also run explicit with each time.mass_scaling (and the larger stable step)",
    )
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    from dem_jax import cache, scenes
    from dem_jax.quasistatic import ConvergenceError

    print(json.dumps({"cache_dir": str(cache.enable())}), flush=True)
    for n in args.n:
        runs = [("quasistatic", tol, 1.0) for tol in args.tolerance]
        runs += [] if args.skip_explicit else [("explicit", None, 1.0)]
        runs += [("explicit-scaled", None, s) for s in args.mass_scaling]
        rows, setups, curves = [], [], {}
        for integ, tol, scaling in runs:
            cfg = config(
                n, integ, args.duration, tol, args.max_newton, args.rotation, args.inertia,
                scaling,
            )  # fmt: skip
            setup = scenes.build(cfg)
            row = {"n": n, "integrator": integ, "steps": setup.steps, "dt": cfg["time"]["dt"]}
            if tol is not None:
                row["tolerance"] = tol
            if integ == "explicit-scaled":
                row["mass_scaling"] = scaling
            try:
                first, rec = call(setup)
            except ConvergenceError as e:
                row["error"] = str(e)
                print(json.dumps(row), flush=True)
                continue
            c = setup.post(rec)["creep"]
            row.update(seconds_first=first, seconds_run=math.inf)
            if integ == "quasistatic":
                row["krylov_per_step"] = float(np.mean(c["solver_iterations"]))
                row["newton_per_step"] = float(np.mean(c["newton_iterations"]))
                row["max_residual"] = float(np.max(c["residual"]))
            label = integ
            if integ == "quasistatic":
                label = f"quasistatic@{tol:g}"
            elif integ == "explicit-scaled":
                label = f"explicit-scaled@{scaling:g}"
            row["label"] = label
            curves[label] = (np.asarray(c["time"]), np.asarray(c["compliance"]))
            rows.append(row)
            setups.append(setup)
        for _ in range(args.repeat):  # interleaved: every run once per round
            for row, setup in zip(rows, setups, strict=True):
                row["seconds_run"] = min(row["seconds_run"], call(setup)[0])
        ref = next((r for r in rows if r["integrator"] == "explicit"), None)
        for row in rows:
            if "explicit" in curves and row["label"] != "explicit":
                te, je = curves["explicit"]
                tq, jq = curves[row["label"]]
                keep = tq >= 2 * cfg["load"]["ramp"] - 1e-12
                j_ref = np.interp(tq[keep], te, je)
                row["J_rel_rms_t_ge_2_ramps"] = float(np.sqrt(np.mean((jq[keep] / j_ref - 1) ** 2)))
            if ref is not None and row is not ref:
                row["speedup_run"] = ref["seconds_run"] / row["seconds_run"]
                row["speedup_first"] = ref["seconds_first"] / row["seconds_first"]
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
