"""The quasi-static PEG 1500 fit's Jacobian against central differences, per solve tolerance.

The scene of configs/fit_dem_peg1500_qs.toml (120 spheres, spin with time.inertia, dt 0.5 s
growing 5 % per step to 60 s, 3000 s) at a fixed contact law (default: that config's fitted
law, docs/fitting.md), the PEG 1500 data times. For each ``--tolerance`` (time.tolerance) it
computes the forward-mode Jacobian of the simulated curve with respect to the six log
parameters (``jax.jacfwd`` through every step's implicit derivative, what the LM fit uses) and
central differences of the same function at ``--step`` (in log parameter). Per parameter it
prints the largest |jacfwd - central| over the fitted points (t >= 2 s) relative to the largest
|central|, and how far the two central differences of two steps differ from each other (a
noise floor: a difference dominated by the solve's noise changes with the step). One JSON line
per (tolerance, parameter) on stdout:

    python benchmarks/qs_jacobian.py --tolerance 1e-6 1e-9 [--step 1e-3 1e-2] [--n 120]
"""

from __future__ import annotations

import argparse
import json
import time
import tomllib
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
# configs/fit_dem_peg1500_qs.toml's fitted law (docs/fitting.md, 2026-12-21)
LAW = dict(k_maxwell=243.1, c_maxwell=9.455e5, k_kelvin=[150.9, 268.0], c_kelvin=[6.669e4, 1.573e4])
NAMES = ["k_maxwell", "c_maxwell", "k_kelvin_1", "k_kelvin_2", "c_kelvin_1", "c_kelvin_2"]


def problem(tolerance: float, n: int, max_newton: int):
    from dem_jax import creep
    from fitting import data as fd
    from fitting import dem

    fit = tomllib.loads((ROOT / "configs/fit_dem_peg1500_qs.toml").read_text())["fit"]
    raw = tomllib.loads((ROOT / "configs" / fit["scene"]).read_text())
    curve = fd.load_curve(fd.builtin_path("peg1500"))
    over = list(fit["scene_set"]) + [
        f"load.mode={curve.kind}",
        f"packing.n_particles={n}",
        f"time.tolerance={tolerance}",
        f"time.max_newton={max_newton}",
    ]
    law = creep.CreepParams(
        LAW["k_maxwell"], LAW["c_maxwell"], np.asarray(LAW["k_kelvin"]), np.asarray(LAW["c_kelvin"])
    )
    prob = dem.make_problem(
        raw, curve.time, curve.compliance, law, fit["shear_ratio"], overrides=over
    )
    return prob, dem._theta(law)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tolerance", type=float, nargs="+", default=[1e-6, 1e-9])
    ap.add_argument("--step", type=float, nargs=2, default=[1e-3, 1e-2])
    ap.add_argument("--n", type=int, default=120)
    ap.add_argument("--max-newton", type=int, default=40)
    ap.add_argument("--save", help="write the curves and Jacobians to this .npz (per tolerance)")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    from dem_jax import cache
    from dem_jax.output import atomic_path

    cache.enable()
    for tol in args.tolerance:
        prob, theta = problem(tol, args.n, args.max_newton)
        sim = jax.jit(prob.simulate)
        t0 = time.perf_counter()
        d0 = np.asarray(sim(theta))
        t_run = time.perf_counter() - t0
        t0 = time.perf_counter()
        jac = np.asarray(jax.jit(jax.jacfwd(prob.simulate))(theta))
        t_jac = time.perf_counter() - t0
        keep = prob.mask
        fds = []
        for h in args.step:
            cols = []
            for p in range(theta.size):
                e = np.zeros_like(theta)
                e[p] = h
                cols.append((np.asarray(sim(theta + e)) - np.asarray(sim(theta - e))) / (2 * h))
            fds.append(np.stack(cols, axis=1))
        if args.save:  # written whole or not at all (an interrupted run leaves no file)
            with atomic_path(f"{args.save.removesuffix('.npz')}_tol{tol:g}.npz", ".npz") as tmp:
                np.savez(
                    tmp, t=prob.t_data, d=d0, mask=keep, jacfwd=jac, central=np.stack(fds),
                    steps=np.asarray(args.step),
                )  # fmt: skip
        for p, name in enumerate(NAMES):
            scale = np.max(np.abs(fds[0][keep, p]))
            row = {
                "tolerance": tol,
                "parameter": name,
                "step": args.step[0],
                "max_abs_central": float(scale),
                "max_abs_central_rel_to_D": float(scale / np.max(np.abs(d0[keep]))),
                "jacfwd_vs_central": float(np.max(np.abs(jac[keep, p] - fds[0][keep, p])) / scale),
                "central_vs_central": float(
                    np.max(np.abs(fds[1][keep, p] - fds[0][keep, p])) / scale
                ),
                "seconds_first_run": t_run,
                "seconds_jacfwd": t_jac,
            }
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
