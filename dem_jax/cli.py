"""Command line: ``dem-jax SUBCOMMAND ...``."""

from __future__ import annotations

import argparse
import json
import sys

from fitting.cli import add_parser as add_fit_parser


def _creep_demo(args) -> int:
    import numpy as np

    from dem_jax.creep import CreepParams, compliance, displacement_history

    p = CreepParams(
        k_maxwell=args.k_maxwell,
        c_maxwell=args.c_maxwell,
        k_kelvin=[2e3, 5e3],
        c_kelvin=[20.0, 500.0],
    )
    t = np.linspace(0.0, args.t_end, args.steps + 1)
    dt = float(t[1] - t[0])
    out = {"time_s": t[:: max(1, args.steps // 10)].tolist()}
    out["analytic_m_per_N"] = np.asarray(compliance(p, t))[:: max(1, args.steps // 10)].tolist()
    for scheme in ("trapezoid", "exponential"):
        u = np.asarray(displacement_history(p, np.ones_like(t), dt, scheme))
        out[f"{scheme}_m_per_N"] = u[:: max(1, args.steps // 10)].tolist()
    print(json.dumps(out))
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="dem-jax", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)
    d = sub.add_parser("creep-demo", help="creep curve of one contact under a held unit force")
    d.add_argument("--k-maxwell", type=float, default=1e3)
    d.add_argument("--c-maxwell", type=float, default=1e3)
    d.add_argument("--t-end", type=float, default=2.0)
    d.add_argument("--steps", type=int, default=2000)
    d.set_defaults(func=_creep_demo)
    add_fit_parser(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
