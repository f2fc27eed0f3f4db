"""``dem-jax fit``: fit creep-element parameters to a creep curve, from a TOML config.

    dem-jax fit [CONFIG.toml] [--data CURVE.csv] [--out FILE.h5] [--set key=value ...]
    dem-jax fit [CONFIG.toml] --data A.csv --data B.csv | --data FOLDER/   (bulk: many curves)

Without CONFIG the shipped ``configs/fit_bulk_peg1500.toml`` (package data) fits the shipped
PEG 1500 curve. The fit itself: :mod:`fitting.modes` (modes, paths, outputs). Output: one JSON
line on stdout (J0, J, tau, eta_N, rms_residual, n_kelvin, ...); progress on stderr only when
stderr is a terminal; errors as ``dem-jax fit: error: ...`` on stderr, exit 2.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

DEFAULT_CONFIG = "fit_bulk_peg1500"  # configs/NAME.toml: the fit of plain `dem-jax fit`


def add_parser(subparsers) -> None:
    """Register ``fit`` on an ``argparse`` sub-parser collection."""
    p = subparsers.add_parser(
        "fit",
        help="fit creep-element parameters to a creep curve (default: shipped PEG 1500 curve)",
        description=(
            "Fit creep-element parameters to a creep curve from a TOML config (default: the "
            "closed-form bulk fit of the shipped PEG 1500 curve). Prints one JSON line; writes "
            "HDF5 and a PNG plot."
        ),
    )
    p.add_argument(
        "config", nargs="?", help=f"fit config TOML (default: the shipped {DEFAULT_CONFIG}.toml)"
    )
    p.add_argument(
        "--data",
        action="append",
        default=[],
        help="creep curve CSV (overrides fit.data; relative to the cwd), or a folder of CSVs; "
        "repeatable: several curves are fitted as one batch (mode bulk)",
    )
    p.add_argument("-o", "--out", help="HDF5 output file (overrides output.path)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value, e.g. --set fit.n_kelvin=2 (repeatable)",
    )
    p.set_defaults(func=fit)


def fit(args) -> int:
    from dem_jax.config import apply_overrides, load_toml, shipped
    from dem_jax.output import check_output_path
    from fitting import modes, progress

    t0 = time.perf_counter()
    if args.config:
        raw, base = load_toml(args.config), Path(args.config).resolve().parent
    else:  # the shipped default reads builtin data: paths in it are relative to the cwd
        raw, base = shipped(DEFAULT_CONFIG), Path.cwd()
    cfg, curves = modes.prepare_fit(apply_overrides(raw, args.set), base, args.data)
    out = Path(args.out) if args.out else Path(cfg["output"]["path"])
    check_output_path(out, "--out" if args.out else "output.path")  # before any work
    show = progress.for_terminal(modes.MODES[cfg["fit"]["mode"]].printer)
    summary = modes.run_fit(cfg, curves, out, show)
    summary["wall_s"] = round(time.perf_counter() - t0, 3)
    print(json.dumps(summary))
    return 0
