"""Fit modes: a fit config (TOML dict) resolved for its ``[fit] mode`` and run on its curves.

The library side of ``dem-jax fit`` (the command line: :mod:`dem_jax_cli.fit`).
:func:`prepare_fit` resolves a raw config and finds its curves, :func:`run_fit` runs it and
writes the HDF5 file (+ PNG). The config is dispatched on ``[fit] mode``: ``"bulk"``
(closed-form fit of J(t), :mod:`fitting.bulk`) and ``"dem"`` (contact parameters through DEM
simulations of a creep scene, :mod:`fitting.dem_mode`). A new mode registers a :class:`Mode`
(its schema and its runner) in :data:`MODES`. The shipped default is
``configs/fit_bulk_peg1500.toml`` (package data, :func:`dem_jax.config.shipped`).

Paths: ``fit.data`` relative to the config's folder (``base_dir``), or ``builtin:NAME`` for a
shipped curve; ``data`` entries (``--data``) relative to the working directory, a folder
meaning its ``*.csv``; the HDF5 file relative to the working directory, the PNG plot next to it
(same name, ``.png``). Bad input raises :class:`dem_jax.config.ConfigError`,
:class:`fitting.data.CurveError` or :class:`fitting.bulk.FitError`, naming the key or file.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np

from dem_jax.config import ConfigError, Field, resolve
from fitting import progress

BUILTIN_PREFIX = "builtin:"

COMMON_SCHEMA = {
    "mode": Field(str, "bulk", choices=("bulk", "dem"), doc="which fit to run"),
    "data": Field(str, "builtin:peg1500", doc="creep curve CSV or builtin:NAME"),
    "kind": Field(str, "", choices=("", "shear", "compression")),
    "stress_Pa": Field(float, None, positive=True, doc="stress of a time_s,strain curve"),
    "n_kelvin": Field("any", "auto", doc='"auto" or 1..4'),
}

BULK_SCHEMA = {
    "fit": {
        **COMMON_SCHEMA,
        "n_max": Field(int, 4, positive=True),
        "criterion": Field(str, "aicc", choices=("aicc", "bic", "aic")),
        "weighting": Field(str, "relative", choices=("relative", "absolute")),
        "starts": Field(int, 4, positive=True),
        "seed": Field(int, 0, nonneg=True),
        "adam_steps": Field(int, 50, nonneg=True),
        "learning_rate": Field(float, 0.05, positive=True),
        "max_iter": Field(int, 500, positive=True),
        "ftol": Field(float, 1e-10, positive=True),
    },
    "output": {
        "path": Field(str, "fit_bulk.h5"),
        "plot": Field(bool, True),
        "plot_log_time": Field(bool, True),
    },
}


class Mode(NamedTuple):
    """A fit mode: its config schema, ``run(cfg, data_path, out_path, progress) -> dict`` and
    the progress printer its optimiser's callback signature takes (:mod:`fitting.progress`)."""

    schema: dict
    run: Callable
    printer: Callable


#: Modes known but not implemented yet, with the message given to the user.
PLANNED: dict = {}


def _n_kelvin(value, n_max: int):
    if value == "auto":
        return "auto"
    if isinstance(value, int) and not isinstance(value, bool) and 1 <= value <= 4:
        if value > n_max:
            raise ConfigError(f"fit.n_kelvin = {value} is larger than fit.n_max = {n_max}")
        return value
    raise ConfigError(f'fit.n_kelvin must be "auto" or an integer 1..4, got {value!r}')


def resolve_config(raw: dict) -> dict:
    """Validate a raw config (TOML dict) for its ``fit.mode``; fill in defaults.

    Raises :class:`ConfigError` naming the key: unknown keys, wrong types, a planned mode.
    """
    fit = raw.get("fit", {})
    if not isinstance(fit, dict):
        raise ConfigError("fit must be a table")
    mode_schema = {"mode": COMMON_SCHEMA["mode"]}
    mode = resolve({"mode": fit.get("mode", "bulk")}, mode_schema, "fit.")["mode"]
    if mode in PLANNED:
        raise ConfigError(PLANNED[mode])
    schema = MODES[mode].schema if MODES[mode].schema is not None else _dem_schema()
    cfg = resolve(raw, schema)
    cfg["fit"]["n_kelvin"] = _n_kelvin(cfg["fit"]["n_kelvin"], cfg["fit"].get("n_max", 4))
    return cfg


def data_path(spec: str, base_dir: Path) -> Path:
    """``builtin:NAME`` -> the shipped file; a relative path -> under ``base_dir``."""
    from fitting.data import CurveError, builtin_path

    if spec.startswith(BUILTIN_PREFIX):
        try:
            return builtin_path(spec[len(BUILTIN_PREFIX) :])
        except CurveError as e:
            raise ConfigError(f"fit.data = {spec!r}: {e}") from None
    p = Path(spec).expanduser()
    return p if p.is_absolute() else base_dir / p


# --------------------------------------------------------------------------- bulk mode


def _bulk_options(f: dict) -> dict:
    """The optimiser options of the ``[fit]`` table, as fit_bulk / fit_bulk_many take them."""
    keys = "criterion starts max_iter adam_steps learning_rate seed weighting ftol".split()
    return dict({k: f[k] for k in keys}, n_max=min(f["n_max"], 4))


def run_bulk(cfg: dict, data: Path, out: Path, progress=None) -> dict:
    """Load the curve, fit, write HDF5 (+ PNG); return the JSON summary."""
    from fitting.bulk import fit_bulk
    from fitting.data import load_curve

    f = cfg["fit"]
    curve = load_curve(data, kind=f["kind"] or None, stress_Pa=f["stress_Pa"])
    res = fit_bulk(curve, f["n_kelvin"], **_bulk_options(f), progress=progress)
    write_bulk_h5(out, res, curve, cfg)
    summary = res.summary()
    summary["material"] = curve.label
    summary["out"] = str(out)
    summary["plot"] = None
    if cfg["output"]["plot"]:
        png = out.with_suffix(".png")
        if plot_bulk(png, res, curve, log_time=cfg["output"]["plot_log_time"]):
            summary["plot"] = str(png)
    return summary


def run_bulk_many(cfg: dict, paths: list[Path], out: Path, progress=None) -> dict:
    """Several curves fitted as one batch (:func:`fitting.bulk.fit_bulk_many`, the same options
    for all); one HDF5 with a group per curve, a PNG per curve; the JSON summary lists them."""
    from fitting.bulk import fit_bulk_many
    from fitting.data import load_curve

    f = cfg["fit"]
    curves = [load_curve(p, kind=f["kind"] or None, stress_Pa=f["stress_Pa"]) for p in paths]
    fits = fit_bulk_many(curves, f["n_kelvin"], **_bulk_options(f), progress=progress)
    write_bulk_many_h5(out, fits, curves, cfg)
    rows = []
    for i, (res, curve) in enumerate(zip(fits, curves, strict=True)):
        row = res.summary()
        row["material"], row["data"], row["plot"] = curve.label, str(curve.path), None
        if cfg["output"]["plot"]:
            png = out.with_name(f"{out.stem}_{i}.png")
            if plot_bulk(png, res, curve, log_time=cfg["output"]["plot_log_time"]):
                row["plot"] = str(png)
        rows.append(row)
    return {"mode": "bulk", "n_curves": len(fits), "curves": rows, "out": str(out)}


def write_bulk_many_h5(path: Path, fits, curves, cfg: dict) -> None:
    """attrs: mode = "bulk", n_curves, config; ``curves/<i>/``: the layout of
    :func:`write_bulk_h5` for curve i (attrs and groups data/, fit/, parameters/, selection/,
    element/), in the order given."""
    from dem_jax.output import atomic_h5, write_config

    with atomic_h5(path) as fh:
        write_config(fh, cfg)
        fh.attrs["mode"] = "bulk"
        fh.attrs["n_curves"] = len(fits)
        top = fh.create_group("curves")
        for i, (res, curve) in enumerate(zip(fits, curves, strict=True)):
            _write_bulk(top.create_group(str(i)), res, curve)


def write_bulk_h5(path: Path, res, curve, cfg: dict) -> None:
    """HDF5 layout (SI units in the dataset names):

    attrs: mode, n_kelvin, criterion, rms_residual, rms_relative, converged, kind, data_path,
      config (resolved, JSON)
    data/: time_s, compliance_per_Pa (attrs: kind, metadata and notes as JSON, path); a curve
      under a stress history: strain, stress_Pa instead of compliance_per_Pa
    fit/: compliance_per_Pa, residual_per_Pa, residual_relative (at the data times),
      curve_time_s, curve_compliance_per_Pa (dense: the fitted J(t)), loss_history; under a
      stress history strain, residual_strain and curve_strain (on 400 times, linear over the
      data) instead of compliance_per_Pa and residual_per_Pa
    parameters/: J0, J, tau, eta_N, se_J0, se_J, se_tau, se_eta_N, correlation
      (attr names: its row order), cond
    selection/: n_kelvin, aicc, bic, aic, rss, rms_relative (one entry per tried N)
    element/: the bulk element k_maxwell, c_maxwell, k_kelvin, c_kelvin (fitting.bulk.bulk_element)
    """
    from dem_jax.output import atomic_h5, write_config

    with atomic_h5(path) as fh:
        write_config(fh, cfg)
        _write_bulk(fh, res, curve)


def _write_bulk(fh, res, curve) -> None:
    """One fit into an HDF5 file or group (the layout of :func:`write_bulk_h5`, config aside)."""
    fh.attrs["mode"] = "bulk"
    fh.attrs["n_kelvin"] = res.n_kelvin
    fh.attrs["criterion"] = res.criterion
    fh.attrs["rms_residual"] = res.rms_residual
    fh.attrs["rms_relative"] = res.rms_relative
    fh.attrs["converged"] = res.converged
    fh.attrs["kind"] = curve.kind
    fh.attrs["data_path"] = str(curve.path) if curve.path else ""
    history = res.stress is not None  # a strain curve under a stress history
    d = write_data(fh, curve, history)
    d.attrs["notes"] = json.dumps(list(curve.notes))
    g = fh.create_group("fit")
    if history:
        g["strain"], g["residual_strain"] = res.fitted, res.residual
        g["curve_strain"] = res.strain(_history_grid(curve.time))
    else:
        g["compliance_per_Pa"] = res.fitted
        g["residual_per_Pa"] = res.residual
    g["residual_relative"] = res.residual_relative
    ct, cj = res.curve()
    g["curve_time_s"] = ct
    g["curve_compliance_per_Pa"] = cj
    g["loss_history"] = res.loss_history
    p = fh.create_group("parameters")
    p["J0"] = res.J0
    p["J"] = np.asarray(res.J)
    p["tau"] = np.asarray(res.tau)
    p["eta_N"] = res.eta_N
    p["se_J0"] = res.se_J0
    p["se_J"] = np.asarray(res.se_J)
    p["se_tau"] = np.asarray(res.se_tau)
    p["se_eta_N"] = res.se_eta_N
    p["correlation"] = res.correlation
    p["correlation"].attrs["names"] = json.dumps(list(res.param_names))
    p["cond"] = res.cond
    s = fh.create_group("selection")
    ns = sorted(res.selection)
    s["n_kelvin"] = np.asarray(ns)
    for key in ("aicc", "bic", "aic", "rss", "rms_relative"):
        s[key] = np.asarray([res.selection[n][key] for n in ns])
    e = fh.create_group("element")
    el = res.to_creep_params()
    e.attrs["doc"] = "bulk element: k_M = 1/J0, c_M = eta_N, k_i = 1/J_i, c_i = tau_i/J_i"
    for name in ("k_maxwell", "c_maxwell", "k_kelvin", "c_kelvin"):
        e[name] = np.asarray(getattr(el, name))


def write_data(fh, curve, history: bool):
    """The group ``data/`` of a fit's HDF5 file (both modes): ``time_s`` and the measured
    ``compliance_per_Pa``, or under a stress history ``strain`` and ``stress_Pa``; attrs
    ``kind`` and ``metadata`` (JSON). Returns the group."""
    d = fh.create_group("data")
    d["time_s"] = curve.time
    if history:
        d["strain"], d["stress_Pa"] = curve.strain, curve.stress
    else:
        d["compliance_per_Pa"] = curve.compliance
    d.attrs["kind"] = curve.kind
    d.attrs["metadata"] = json.dumps(curve.metadata, sort_keys=True)
    return d


def _history_grid(t, points: int = 400):
    """Dense linear time grid over a stress-history curve (its fitted strain, the plot)."""
    return np.linspace(t[0], t[-1], points)


def plot_bulk(png: Path, res, curve, log_time: bool = True) -> bool:
    """Data vs fit and the relative residual; False (with a note on stderr) without matplotlib.
    A curve under a stress history: strain vs time (linear), the stress on a second axis."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        print(
            "dem-jax fit: note: matplotlib is not installed (extra 'plot'); no plot written",
            file=sys.stderr,
        )
        return False
    fig = Figure(figsize=(6.4, 6.0), layout="constrained")
    FigureCanvasAgg(fig)
    ax, axr = fig.subplots(2, 1, sharex=True, height_ratios=(3, 1))
    t, keep = curve.time, np.ones(len(curve), bool)
    ct, cj = res.curve()
    ckeep = np.ones(ct.size, bool)
    if log_time:
        keep, ckeep = t > 0, ct > 0
    sym = "D(t)" if curve.kind == "compression" else "J(t)"
    label = f"fit, N = {res.n_kelvin} Kelvin + Maxwell"
    if res.stress is not None:  # creep and recovery: strain vs time, linear
        log_time, keep = False, np.ones(len(curve), bool)
        grid = _history_grid(t)
        ax.plot(t, curve.strain, "o", ms=4, mfc="none", label="data")
        ax.plot(grid, res.strain(grid), "-", label=label + " (superposition)")
        ax.set_ylabel("strain")
        axs = ax.twinx()
        axs.plot(t, curve.stress, "--", color="0.5", lw=1.0)
        axs.set_ylabel("stress, Pa (dashed)")
    else:
        ax.plot(t[keep], curve.compliance[keep], "o", ms=4, mfc="none", label="data")
        ax.plot(ct[ckeep], cj[ckeep], "-", label=label)
        ax.set_ylabel(f"{sym}, 1/Pa")
    rel = 100 * res.residual_relative
    ax.set_title(f"{curve.label}: rms relative residual {res.rms_relative:.2g}", fontsize=10)
    ax.legend(loc="upper left")
    axr.plot(t[keep], rel[keep], ".-")
    axr.axhline(0.0, color="0.5", lw=0.8)
    axr.set_ylabel("residual, %")
    axr.set_xlabel("time, s")
    if log_time:
        axr.set_xscale("log")
    png.parent.mkdir(parents=True, exist_ok=True)
    tmp = png.with_name(png.name + ".tmp.png")  # renamed at the end: no half-written PNG
    fig.savefig(tmp, dpi=110)
    tmp.replace(png)
    return True


def _run_dem(cfg: dict, data: Path, out: Path, progress=None) -> dict:
    from fitting.dem_mode import run_dem

    return run_dem(cfg, data, out, progress)


def _dem_schema():
    from fitting.dem_mode import DEM_SCHEMA

    return DEM_SCHEMA


MODES: dict[str, Mode] = {
    "bulk": Mode(BULK_SCHEMA, run_bulk, progress.bulk_printer),
    "dem": Mode(None, _run_dem, progress.dem_printer),
}


# --------------------------------------------------------------------------- one fit


def prepare_fit(raw: dict, base_dir: Path, data=()) -> tuple[dict, Path | list[Path]]:
    """A raw fit config (overrides applied) -> (resolved config, curves).

    ``data``: curve CSVs or folders (``--data``) that replace ``fit.data``. ``curves``: one
    path, or a list of paths for a batch (several ``data`` entries or a folder; bulk mode
    only). ``cfg["_base_dir"]`` records ``base_dir`` (the DEM mode reads its scene file
    relative to it).
    """
    raw = dict(raw)
    if data:
        fit = raw.get("fit", {})
        if not isinstance(fit, dict):
            raise ConfigError("fit must be a table")
        raw["fit"] = dict(fit, data=str(Path(data[0]).expanduser().resolve()))
    cfg = resolve_config(raw)
    cfg["_base_dir"] = str(base_dir)
    first = data_path(cfg["fit"]["data"], base_dir)
    paths = curve_paths([first] if len(data) <= 1 else data)
    if len(paths) == 1 and not first.is_dir():
        return cfg, paths[0]
    if cfg["fit"]["mode"] != "bulk":
        raise ConfigError(
            f"{len(paths)} curves given (several --data or a folder): only fit.mode = "
            "'bulk' fits several curves at once; the DEM fit takes one curve"
        )
    return cfg, paths


def run_fit(cfg: dict, curves: Path | list[Path], out: Path, progress=None) -> dict:
    """Run a resolved fit config on its curves (both from :func:`prepare_fit`), write ``out``
    (HDF5, a PNG beside it); return the summary. One curve: its mode's runner; a list:
    :func:`run_bulk_many`. ``progress``: the optimiser's callback (None: silent)."""
    if isinstance(curves, list):
        return run_bulk_many(cfg, curves, out, progress)
    return MODES[cfg["fit"]["mode"]].run(cfg, curves, out, progress)


def curve_paths(specs) -> list[Path]:
    """Curve files from ``--data`` entries: a file, or a folder (its ``*.csv``, sorted)."""
    out = []
    for spec in specs:
        p = Path(spec).expanduser()
        if p.is_dir():
            found = sorted(p.glob("*.csv"))
            if not found:
                raise ConfigError(f"--data {str(p)!r}: the folder holds no *.csv curve")
            out += found
        else:
            out.append(p)
    return out
