"""``dem-jax run | render | bench | creep-demo``: each subcommand's arguments and its handler
(``handler(args) -> exit status``; one JSON line on stdout). Bad input raises the libraries'
user-error types, which :func:`dem_jax_cli.main.main` reports in one line, exit status 2."""

from __future__ import annotations

import json
import sys
from pathlib import Path


def _set_dtype(dtype: str) -> None:
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")


# --------------------------------------------------------------------------- run


def add_run(sub) -> None:
    r = sub.add_parser("run", help="run a scene config and write HDF5")
    r.add_argument("config", help="scene TOML (see configs/)")
    r.add_argument("-o", "--out", default=None, help="output HDF5 file (default: CONFIG name .h5)")
    r.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY.PATH=VALUE",
        help="override a config value (TOML syntax), repeatable",
    )
    r.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    add_ensemble_arguments(r)
    r.set_defaults(func=run)


def add_ensemble_arguments(parser) -> None:
    """``--sweep``, ``--ensemble``, ``--shard`` and ``--distributed`` of ``dem-jax run``
    (docs/ensembles.md)."""
    parser.add_argument(
        "--sweep",
        action="append",
        default=[],
        metavar="KEY.PATH=V1,V2,...",
        help="run an ensemble over contact parameters or seeds (repeatable: Cartesian "
        "product); one HDF5 with a leading ensemble axis",
    )
    parser.add_argument(
        "--ensemble",
        default=None,
        metavar="FILE.csv",
        help="run an ensemble given as a CSV: a header of config keys, one row per member",
    )
    parser.add_argument(
        "--shard",
        action="store_true",
        help="with --sweep / --ensemble: shard the ensemble axis over all JAX devices",
    )
    parser.add_argument(
        "--distributed",
        action="store_true",
        help="with --sweep / --ensemble: call jax.distributed.initialize() first (several "
        "processes / hosts; settings from JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, "
        "JAX_PROCESS_ID or detected under SLURM / Open MPI); process 0 writes the output",
    )


def run(args) -> int:
    from dem_jax.output import check_output_path, json_safe

    args.out = args.out or Path(args.config).with_suffix(".h5").name
    check_output_path(args.out)
    _set_dtype(args.dtype)
    if args.sweep or args.ensemble:
        return run_ensemble(args)
    from dem_jax import scenes
    from dem_jax.driver import run_config

    cfg = scenes.load_config(args.config, args.set)
    out = args.out
    res = run_config(cfg, out=out)
    summary = {"config": args.config, "out": str(out), "seconds": res["seconds"]}
    if res.get("xdmf"):
        summary["xdmf"] = str(res["xdmf"])
    creep = res["groups"].get("creep")
    if creep is not None:
        # a compliance is undefined off the holds of a load history (NaN): null in the JSON
        def final(name):
            return json_safe(float(creep[name][-1]))

        summary["compliance_final_per_Pa"] = final("compliance")
        summary["strain_final"] = final("strain")
        if "analytic_compliance" in creep:
            summary["analytic_compliance_final_per_Pa"] = final("analytic_compliance")
    print(json.dumps(summary))
    return 0


def run_ensemble(args) -> int:
    """``dem-jax run CONFIG --sweep ... | --ensemble FILE.csv``: run the ensemble
    (:func:`dem_jax.ensemble.run_ensemble`), print a JSON summary line (process 0 only).
    ``args``: the ``run`` namespace (out checked, dtype applied)."""
    import jax

    from dem_jax.config import apply_overrides, load_toml
    from dem_jax.ensemble import run_ensemble as run_members
    from dem_jax.output import json_safe

    if args.distributed:
        jax.distributed.initialize()  # before any computation; arguments from the environment
    raw = apply_overrides(load_toml(args.config), args.set)
    res = run_members(
        raw, args.sweep, out=args.out, shard_over=bool(args.shard), ensemble_csv=args.ensemble
    )
    summary = {
        "config": args.config,
        "out": str(args.out),
        "ensemble_size": len(res["configs"]),
        "batches": len(res["info"]["batches"]),
        "devices": jax.device_count() if args.shard else 1,
        "processes": jax.process_count(),
        "seconds": res["seconds"],
        "overflows": res["info"]["overflows"],
    }
    if res["info"].get("xdmf"):
        summary["xdmf"] = res["info"]["xdmf"]
    creep = res["groups"].get("creep")
    if creep is not None:
        # NaN off the holds of a load history: null, as in the single run's summary
        finals = [float(x) for x in creep["compliance"][:, -1]]
        summary["compliance_final_per_Pa"] = json_safe(finals)
    if jax.process_index() == 0:
        print(json.dumps(summary))
    return 0


# --------------------------------------------------------------------------- render


def add_render(sub) -> None:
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
    p.add_argument(
        "-o",
        "--out",
        default=None,
        help="a folder for the PNGs (default: the file's; STEM_COLOR_RRRRR.png, RRRRR the "
        "record) or a path ending in .png: that file for one --frames record, PIC_RRRRR.png "
        "beside it for several",
    )
    p.set_defaults(func=render)


def render(args) -> int:
    from dem_jax.output import check_output_path
    from dem_jax.render import is_png
    from dem_jax.render import render as draw

    out = args.out or str(Path(args.file).parent)
    check_output_path(out, "--out", folder=not is_png(out))
    try:
        paths = draw(
            args.file,
            color=args.color,
            frames=args.frames,
            slab=args.slab,
            out_dir=args.out,
            axis="xyz".index(args.slab_axis),
            slab_at=args.slab_at,
        )
    except ImportError as e:  # no matplotlib (extra "plot")
        print(f"dem-jax render: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # missing or unreadable run file
        print(f"dem-jax render: error: {args.file}: {e}", file=sys.stderr)
        return 2
    print(json.dumps({"file": args.file, "color": args.color, "png": [str(p) for p in paths]}))
    return 0


# --------------------------------------------------------------------------- bench


def add_bench(sub) -> None:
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
    b.set_defaults(func=bench)


def bench(args) -> int:
    _set_dtype(args.dtype)
    from dem_jax.bench import bench_config, run_bench, run_grad_bench

    cfg = bench_config(args.n, args.steps, args.scheme, args.set)
    rec = run_bench(cfg, args.dtype)
    if args.grad:
        g = run_grad_bench(cfg, args.dtype)
        rec.update({k: g[k] for k in g if k not in rec or k == "steps"})
    print(json.dumps(rec))
    return 0


# --------------------------------------------------------------------------- creep-demo


def add_creep_demo(sub) -> None:
    d = sub.add_parser("creep-demo", help="creep curve of one contact under a held unit force")
    d.add_argument("--k-maxwell", type=float, default=1e3)
    d.add_argument("--c-maxwell", type=float, default=1e3)
    d.add_argument("--t-end", type=float, default=2.0)
    d.add_argument("--steps", type=int, default=2000)
    d.set_defaults(func=creep_demo)


def creep_demo(args) -> int:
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
