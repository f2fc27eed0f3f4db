"""Command line: ``dem-jax SUBCOMMAND ...`` (run, render, bench, creep-demo, fit)."""

from __future__ import annotations

import argparse
import json
import math
import sys

from fitting.cli import add_parser as add_fit_parser


def _set_dtype(dtype: str) -> None:
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")


def _run(args) -> int:
    _set_dtype(args.dtype)
    if args.sweep or args.ensemble:
        from dem_jax.ensemble import run_from_args

        return run_from_args(args)
    from pathlib import Path

    from dem_jax import scenes
    from dem_jax.driver import run_config

    cfg = scenes.load_config(args.config, args.set)
    out = args.out or Path(args.config).with_suffix(".h5").name
    res = run_config(cfg, out=out)
    summary = {"config": args.config, "out": str(out), "seconds": res["seconds"]}
    if res.get("xdmf"):
        summary["xdmf"] = str(res["xdmf"])
    creep = res["groups"].get("creep")
    if creep is not None:
        # a compliance is undefined off the holds of a load history (NaN): null in the JSON
        def final(name):
            v = float(creep[name][-1])
            return v if math.isfinite(v) else None

        summary["compliance_final_per_Pa"] = final("compliance")
        summary["strain_final"] = final("strain")
        if "analytic_compliance" in creep:
            summary["analytic_compliance_final_per_Pa"] = final("analytic_compliance")
    print(json.dumps(summary))
    return 0


def _render(args) -> int:
    from dem_jax.render import render

    try:
        paths = render(
            args.file,
            color=args.color,
            frames=args.frames,
            slab=args.slab,
            out_dir=args.out,
            axis="xyz".index(args.slab_axis),
            slab_at=args.slab_at,
        )
    except ImportError as e:
        print(f"dem-jax render: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # missing or unreadable run file
        print(f"dem-jax render: error: {args.file}: {e}", file=sys.stderr)
        return 2
    print(json.dumps({"file": args.file, "color": args.color, "png": [str(p) for p in paths]}))
    return 0


def _bench(args) -> int:
    _set_dtype(args.dtype)
    from dem_jax.bench import bench_config, run_bench, run_grad_bench

    cfg = bench_config(args.n, args.steps, args.scheme, args.set)
    rec = run_bench(cfg, args.dtype)
    if args.grad:
        g = run_grad_bench(cfg, args.dtype)
        rec.update({k: g[k] for k in g if k not in rec or k == "steps"})
    print(json.dumps(rec))
    return 0


def _creep_demo(args) -> int:
    import numpy as np

    _set_dtype("float64")
    from dem_jax.creep import CreepParams, compliance, displacement_history

    p = CreepParams(
        k_maxwell=args.k_maxwell,
        c_maxwell=args.c_maxwell,
        k_kelvin=[2e3, 5e3],
        c_kelvin=[20.0, 500.0],
    )
    t = np.linspace(0.0, args.t_end, args.steps + 1)
    dt = float(t[1] - t[0])
    every = max(1, args.steps // 10)
    out = {"time_s": t[::every].tolist()}
    out["analytic_m_per_N"] = np.asarray(compliance(p, t))[::every].tolist()
    for scheme in ("trapezoid", "exponential"):
        u = np.asarray(displacement_history(p, np.ones_like(t), dt, scheme))
        out[f"{scheme}_m_per_N"] = u[::every].tolist()
    print(json.dumps(out))
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="dem-jax", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run a scene config and write HDF5")
    r.add_argument("config", help="scene TOML (see configs/)")
    r.add_argument("--out", default=None, help="output HDF5 file (default: CONFIG name .h5)")
    r.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY.PATH=VALUE",
        help="override a config value (TOML syntax), repeatable",
    )
    r.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    from dem_jax.ensemble import add_run_arguments

    add_run_arguments(r)  # --sweep KEY=V1,V2,... (repeatable), --shard
    r.set_defaults(func=_run)

    p = sub.add_parser("render", help="PNG snapshots of a run's frames (matplotlib)")
    p.add_argument("file", help="run output HDF5 (dem-jax run with output.frames = true)")
    p.add_argument(
        "--color",
        default="speed",
        help="speed (|velocities|, m/s) or any per-particle /frames dataset, e.g. strain, "
        "pressure (vectors by their magnitude); default speed",
    )
    p.add_argument(
        "--frames", default="0,-1", help="records to draw: 'all' or indices like 0,-1 (default)"
    )
    p.add_argument(
        "--slab", type=float, default=None, help="3D: slab width, m (default 2 x mean radius)"
    )
    p.add_argument("--slab-axis", choices=("x", "y", "z"), default="z", help="3D: slab normal")
    p.add_argument(
        "--slab-at",
        type=float,
        default=None,
        metavar="POS",
        help="3D: the slab's mid-plane along --slab-axis, m (default: the middle of the packing)",
    )
    p.add_argument("-o", "--out", default=None, help="folder for the PNGs (default: the file's)")
    p.set_defaults(func=_render)

    b = sub.add_parser("bench", help="benchmark scene throughput (one JSON line)")
    b.add_argument("scene", choices=("lattice",))
    b.add_argument("--n", type=int, default=20, help="n x n x n spheres")
    b.add_argument("--steps", type=int, default=1000)
    b.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    b.add_argument("--scheme", choices=("trapezoid", "exponential"), default="trapezoid")
    b.add_argument("--set", action="append", default=[], metavar="KEY.PATH=VALUE")
    b.add_argument(
        "--grad",
        action="store_true",
        help="also time jax.value_and_grad of the final mean normal force w.r.t. the normal "
        "law (checkpointed) against the forward run: grad_seconds, forward_seconds, "
        "grad_over_forward, grad_fd_rel_err",
    )
    b.set_defaults(func=_bench)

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
    from dem_jax import cache

    cache.enable()
    try:
        return args.func(args)
    except (ValueError, TypeError) as e:  # config / input errors: a clear message, no traceback
        from dem_jax.config import ConfigError

        if isinstance(e, ConfigError) or args.command in ("run", "bench", "render"):
            print(f"dem-jax {args.command}: error: {e}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
