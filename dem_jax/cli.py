"""Command line: ``dem-jax SUBCOMMAND ...`` (run, render, bench, creep-demo, fit)."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import sys
import threading
import time
import warnings

from fitting.cli import add_parser as add_fit_parser


def _set_dtype(dtype: str) -> None:
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")


def _run(args) -> int:
    from pathlib import Path

    from dem_jax.output import check_output_path

    args.out = args.out or Path(args.config).with_suffix(".h5").name
    check_output_path(args.out)
    _set_dtype(args.dtype)
    if args.sweep or args.ensemble:
        from dem_jax.ensemble import run_from_args

        return run_from_args(args)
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
            v = float(creep[name][-1])
            return v if math.isfinite(v) else None

        summary["compliance_final_per_Pa"] = final("compliance")
        summary["strain_final"] = final("strain")
        if "analytic_compliance" in creep:
            summary["analytic_compliance_final_per_Pa"] = final("analytic_compliance")
    print(json.dumps(summary))
    return 0


def _render(args) -> int:
    from pathlib import Path

    from dem_jax.output import check_output_path
    from dem_jax.render import is_png

    out = args.out or str(Path(args.file).parent)
    check_output_path(out, "--out", folder=not is_png(out))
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
    r.add_argument("-o", "--out", default=None, help="output HDF5 file (default: CONFIG name .h5)")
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
    p.add_argument(
        "-o",
        "--out",
        default=None,
        help="a folder for the PNGs (default: the file's; STEM_COLOR_RRRRR.png, RRRRR the "
        "record) or a path ending in .png: that file for one --frames record, PIC_RRRRR.png "
        "beside it for several",
    )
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


# After SIGINT / SIGTERM the main thread gets GRACE_S seconds to unwind (removing its temporary
# file, atomic_path) before the watcher thread does the same cleanup and exits. A Python handler
# runs only when the main thread is back in the interpreter; the XLA compiles tried here return
# at once (a SIGINT during jit(rollout)'s compile was handled within 0.2 s), the watcher is for C++
# code that does not.
GRACE_S = 1.0
_EXIT_LOCK = threading.Lock()


def _finish(command: str, signum: int) -> None:
    """The interrupt exit: remove open temporary files, one line on stderr, ``os._exit(128 +
    signum)`` (130 SIGINT, 143 SIGTERM). ``os._exit``: no interpreter shutdown, which can crash
    in XLA after an interrupted compile. The first caller (main or watcher thread) wins."""
    from dem_jax.output import STATE

    _EXIT_LOCK.acquire()  # never released: whoever gets here second waits for the exit
    for tmp in list(STATE["temps"]):
        with contextlib.suppress(OSError):
            os.unlink(tmp)
    out = STATE["out"]
    if out is None:
        what = "no output written"
    elif out in STATE["written"]:
        what = f"{out} was written before the interrupt"
    else:
        what = f"no output written to {out}"
    name = signal.Signals(signum).name
    with contextlib.suppress(Exception):
        sys.stdout.flush()
    lead = "\n" if sys.stderr.isatty() else ""  # past a progress bar's line
    os.write(2, f"{lead}dem-jax {command}: interrupted ({name}), {what}\n".encode())
    os._exit(128 + signum)


@contextlib.contextmanager
def _interrupts(command: str):
    """SIGINT / SIGTERM raise :class:`dem_jax.output.Interrupted` in the main thread and wake a
    watcher thread (``signal.set_wakeup_fd``: written by the C-level handler at once) that calls
    :func:`_finish` if the main thread has not within :data:`GRACE_S`. Previous handlers are
    restored on exit (``main`` also runs inside the test process). No-op off the main thread."""
    from dem_jax.output import STATE, Interrupted

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        if STATE["signal"] is not None:
            return  # a second Ctrl-C while unwinding: already leaving
        STATE["signal"] = signum
        raise Interrupted(signum)

    rfd, wfd = os.pipe()
    os.set_blocking(wfd, False)

    def watch():
        # owns rfd: closing it here, not in main, keeps a reused fd number from being read
        with os.fdopen(rfd, "rb", buffering=0) as pipe:
            while data := pipe.read(1):  # b"": main() returned and closed the write end
                if data[0] in (signal.SIGINT, signal.SIGTERM):
                    time.sleep(GRACE_S)
                    _finish(command, data[0])

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    old_fd = signal.set_wakeup_fd(wfd, warn_on_full_buffer=False)
    threading.Thread(target=watch, name="dem-jax-interrupt", daemon=True).start()
    try:
        yield
    finally:
        signal.set_wakeup_fd(old_fd)
        for s, h in old.items():
            signal.signal(s, h)
        os.close(wfd)  # the watcher reads EOF, closes its end and ends


def _note_warning(command: str):
    """``warnings.showwarning`` for the CLI: ``dem-jax CMD: warning: MESSAGE``, one line, like
    the CLI's other notes (no category, no source line)."""

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"dem-jax {command}: warning: {message}", file=file or sys.stderr)

    return show


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from dem_jax import cache
    from dem_jax.output import STATE, Interrupted

    cache.enable()

    STATE.update(signal=None, out=None, written=[])
    with _interrupts(args.command), warnings.catch_warnings():
        warnings.showwarning = _note_warning(args.command)
        try:
            rc = args.func(args)
            if STATE["signal"] is not None:  # its exception was swallowed (a finalizer)
                raise Interrupted(STATE["signal"])
            return rc
        except Interrupted as e:
            _finish(args.command, e.signum)
        except (ValueError, TypeError) as e:  # config / input errors: a message, no traceback
            from dem_jax.config import ConfigError

            if isinstance(e, ConfigError) or args.command in ("run", "bench", "render"):
                print(f"dem-jax {args.command}: error: {e}", file=sys.stderr)
                return 2
            raise


if __name__ == "__main__":
    sys.exit(main())
