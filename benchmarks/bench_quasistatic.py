"""Explicit vs quasi-static creep test (issue 13): J(t), rollout time, solver iterations.

The compression creep test of configs/creep_test.toml's law (no mass scaling), 0.3 s, for each
sphere count: explicit at the shipped dt (8e-6 s) and quasi-static at 1 ms. Reports per N the
J(t) relative rms difference over t >= 2 ramps, the rollout times (first call: compile
included; second call: compile excluded), their ratio, and the quasi-static solver's mean
Krylov iterations and Newton systems per step (or the error that stopped it). One JSON line per
(N, integrator) on stdout. Both runs without particle spin unless ``--rotation`` (with spin the
quasi-static run needs ``--inertia``: docs/quasistatic.md, limitations):

    python benchmarks/bench_quasistatic.py --n 100 400 [--tolerance 1e-6] [--duration 0.3]

``--mass-scaling S`` adds a third run: explicit with ``time.mass_scaling = S`` at the step
that grows with it (8e-6 s x sqrt(S), rounded down so that the records stay 1 ms apart), the
cheapest explicit setting of a given accuracy (docs/tradeoff.md: x10 gave 0.46 %); its J(t)
is compared with the unscaled explicit run's, as the quasi-static one's.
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


def timed_run(setup):
    from dem_jax import rollout

    out = []
    for _ in range(2):  # first: compile + run; second: run (the compiled chunks are cached)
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
        out.append(time.perf_counter() - t0)
    return out, setup.post(rec)["creep"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[100, 400, 1000])
    ap.add_argument("--duration", type=float, default=0.3)
    ap.add_argument("--tolerance", type=float, default=1e-6)
    ap.add_argument("--max-newton", type=int, default=20)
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
        default=None,
        help="also run explicit with this time.mass_scaling (and the larger stable step)",
    )
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    from dem_jax import scenes
    from dem_jax.quasistatic import ConvergenceError

    for n in args.n:
        curves = {}
        integs = ("quasistatic",) + (() if args.skip_explicit else ("explicit",))
        if args.mass_scaling is not None:
            integs += ("explicit-scaled",)
        for integ in integs:
            cfg = config(
                n, integ, args.duration, args.tolerance, args.max_newton, args.rotation,
                args.inertia, args.mass_scaling or 1.0,
            )  # fmt: skip
            setup = scenes.build(cfg)
            row = {"n": n, "integrator": integ, "steps": setup.steps, "dt": cfg["time"]["dt"]}
            if integ == "explicit-scaled":
                row["mass_scaling"] = args.mass_scaling
            try:
                (first, second), c = timed_run(setup)
            except ConvergenceError as e:
                row["error"] = str(e)
                print(json.dumps(row), flush=True)
                continue
            row.update(seconds_first=first, seconds_second=second)
            if integ == "quasistatic":
                row["krylov_per_step"] = float(np.mean(c["solver_iterations"]))
                row["newton_per_step"] = float(np.mean(c["newton_iterations"]))
                row["max_residual"] = float(np.max(c["residual"]))
            curves[integ] = (np.asarray(c["time"]), np.asarray(c["compliance"]))
            print(json.dumps(row), flush=True)
        if "explicit" in curves:  # each other run's J(t) against the unscaled explicit one
            te, je = curves["explicit"]
            ramp = cfg["load"]["ramp"]
            for integ, (tq, jq) in curves.items():
                if integ == "explicit":
                    continue
                keep = tq >= 2 * ramp - 1e-12
                j_ref = np.interp(tq[keep], te, je)
                rms = float(np.sqrt(np.mean((jq[keep] / j_ref - 1.0) ** 2)))
                key = "J_rel_rms_t_ge_2_ramps"
                print(json.dumps({"n": n, "integrator": integ, key: rms}), flush=True)


if __name__ == "__main__":
    main()
