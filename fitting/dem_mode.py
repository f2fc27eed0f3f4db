"""Fit ``mode = "dem"``: contact parameters through DEM creep simulations (``dem-jax fit``).

Config (TOML, see configs/fit_dem_peg1500.toml):

    [fit]
    mode = "dem"
    data = "builtin:peg1500"        # the creep curve (its kind must match the scene's load)
    scene = "creep_test.toml"       # scene config, relative to this file
    scene_set = ["packing.n_particles=150"]   # --set style overrides of the scene
    n_kelvin = 2                    # Kelvin units ("auto": chosen by the bulk pre-fit)
    shear_ratio = 0.5               # shear law = ratio x normal law (k and c); 0: no tie
    free = ["k_maxwell", "c_maxwell", "k_kelvin", "c_kelvin"]
    calibrate = true                # rescale the first guess (quasi-static: one solve; else a run)
    method = "simulation"           # or "correspondence": fit on the packings' geometry
                                    # factors (quasi-static scenes), one check run per packing
    optimizer = "lm"                # "lm" | "lbfgs" | "adam"
    max_iter = 8
    sensitivity = true              # per-particle d(loss)/d(parameter) into the HDF5
    seeds = [0, 1, 2, 3]            # several packings (packing.seed), one law fitted jointly
    # n_seeds = 4                   # the same as seeds = [0, 1, 2, 3] (not both)
    seed_iter = 3                   # LM iterations of each packing's own fit (the spread)
    sizes = [250, 500, 1000]        # size study: the fit at each packing.n_particles
    size_tolerance = 0.05           # warn when the two largest sizes differ by more

Checks before any work (:func:`fitting.dem.preflight`): ``fit.free``, ``fit.scene_set``, the
scene config it gives (the scene's schema) and the stable explicit step; the step is checked
again at every law the fit simulates (docs/stability.md).

Output: one JSON line with ``normal`` and ``shear`` laws (k_maxwell, c_maxwell, k_kelvin,
c_kelvin, SI), ``normal_se`` (their Gauss–Newton standard errors, :func:`fitting.dem.uncertainty`),
``correlation`` / ``param_names`` (free parameters), ``rms_residual`` (1/Pa) of the bulk curve,
``rms_relative`` (relative; several packings: over every packing's points) and
``rms_relative_mean`` (the packings' mean curve; one packing: = rms_relative),
``geometry_factor`` (m, the packing's bulk / contact compliance: :func:`fitting.dem.
geometry_factor`, ``geometry_factor_source`` "solve" or "run"; ``geometry_factor_run``: the
fitted run's ratio, :func:`fitting.dem.run_factor`),
``method`` (``fit.method``), ``correspondence_error`` (the largest relative difference, over
the fitted points, of the fitted run(s) from the correspondence principle's curve; null
without a solved factor), ``dt`` (s), ``scene_toml`` and ``n_particles``; with several
packings also ``seeds``,
``normal_spread`` (relative standard deviation of the packings' own fits), ``normal_total_se``
(sqrt(normal_se^2 + s^2 / K)), ``seed_fits`` and ``geometry_factor`` as a list per seed; with
``fit.sizes`` ``size_convergence`` ({n_particles, normal, ...} per size), ``size_change`` and a
warning above ``fit.size_tolerance`` (docs/fitting.md); HDF5
(layout in :func:`write_dem_h5`); ``OUT.scene.toml``, the scene as the fit ran it with the
fitted law (``dem-jax run OUT.scene.toml`` re-runs it); a PNG of data vs simulation when
matplotlib is installed.
"""

from __future__ import annotations

import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from dem_jax.config import ConfigError, Field, load_toml
from dem_jax.output import json_safe
from fitting.modes import write_data

DEM_SCHEMA_FIT = {
    "mode": Field(str, "dem", choices=("bulk", "dem")),
    "data": Field(str, "builtin:peg1500"),
    "kind": Field(str, "", choices=("", "shear", "compression")),
    "stress_Pa": Field(float, None, positive=True),
    "n_kelvin": Field("any", 2),
    "n_max": Field(int, 4, positive=True),
    "scene": Field(str, doc="scene TOML, relative to the fit config"),
    "scene_set": Field("any", []),
    "shear_ratio": Field(float, 0.5, nonneg=True),
    "free": Field("any", ["k_maxwell", "c_maxwell", "k_kelvin", "c_kelvin"]),
    "calibrate": Field(bool, True),
    "method": Field(
        str,
        "simulation",
        choices=("simulation", "correspondence"),
        doc="fit on the scene's rollout, or on its geometry factor (quasi-static scenes)",
    ),
    "optimizer": Field(str, "lm", choices=("lm", "lbfgs", "adam")),
    "max_iter": Field(int, 8, positive=True),
    "learning_rate": Field(float, 0.05, positive=True),
    "clip": Field(float, 1.0, positive=True),
    "bound": Field(float, 10.0, positive=True, doc="parameters stay within this factor"),
    "checkpoint": Field(bool, True),
    "sensitivity": Field(bool, True),
    "starts": Field(int, 1, positive=True, doc="multi-start: refinements from jittered guesses"),
    "start_spread": Field(float, 0.3, positive=True, doc="log spread of the extra starts"),
    "seed": Field(int, 0, nonneg=True, doc="seed of the extra starts"),
    "seeds": Field("any", None, doc="packings: one per packing.seed, fitted jointly"),
    "n_seeds": Field(int, None, positive=True, doc="packings 0 .. K-1 (instead of fit.seeds)"),
    "seed_iter": Field(int, 3, positive=True, doc="LM iterations of each packing's own fit"),
    "sizes": Field("any", None, doc="size study: packing.n_particles values, one fit each"),
    "size_tolerance": Field(float, 0.05, positive=True, doc="warn above this relative change"),
}

DEM_SCHEMA = {
    "fit": DEM_SCHEMA_FIT,
    "output": {
        "path": Field(str, "fit_dem.h5"),
        "plot": Field(bool, True),
        "plot_log_time": Field(bool, True),
    },
}


def seeds_of(f: dict) -> list | None:
    """The packings' seeds from ``fit.seeds`` or ``fit.n_seeds`` (seeds 0 .. K-1); None for
    one packing. ConfigError when both are given or either is malformed."""
    from fitting import dem

    if f["seeds"] is not None and f["n_seeds"] is not None:
        raise ConfigError(
            f"fit.seeds = {f['seeds']!r} and fit.n_seeds = {f['n_seeds']!r} are both set: give "
            "one (fit.seeds lists the packings' seeds, fit.n_seeds = K means seeds 0 .. K-1)"
        )
    if f["n_seeds"] is not None:
        if f["n_seeds"] < 2:
            raise ConfigError(
                f"fit.n_seeds must be at least 2 (several packings), got {f['n_seeds']}; for "
                "one packing leave it out (packing.seed in fit.scene_set picks it)"
            )
        return list(range(f["n_seeds"]))
    return None if f["seeds"] is None else dem.check_seeds(f["seeds"])


def _rms_relative(member, d_mean) -> float:
    """Relative rms residual of the packings' mean curve over the points the fit uses."""
    r = member.relative(d_mean)[member.mask]
    return float(np.sqrt(np.mean(r**2)))


def _law(p):
    from fitting import dem

    return None if p is None else json_safe(dem.law_dict(p))


def run_dem(cfg: dict, data: Path, out: Path, progress=None) -> dict:
    """Bulk pre-fit, first guess, calibration, refinement, sensitivity; HDF5 + PNG."""
    import jax

    jax.config.update("jax_enable_x64", True)  # the fit runs in float64 (an application choice)
    from fitting import dem
    from fitting.data import load_curve

    f = cfg["fit"]
    t_start = time.perf_counter()
    sets = f["scene_set"]
    if not isinstance(sets, list) or not all(isinstance(s, str) for s in sets):
        raise ConfigError(f"fit.scene_set must be a list of 'key=value' strings, got {sets!r}")
    sets = list(sets)
    dem.check_free(f["free"])
    seeds = seeds_of(f)
    sizes = None if f["sizes"] is None else dem.check_sizes(f["sizes"])
    curve = load_curve(data, kind=f["kind"] or None, stress_Pa=f["stress_Pa"])
    scene_path = Path(cfg.get("_base_dir", ".")) / f["scene"]
    raw = load_toml(scene_path)
    scene_kind = raw.get("scene", {}).get("kind")
    if scene_kind == "creep_test":
        sets.append(f"load.mode={curve.kind}")  # the scene runs the test the data came from
    elif curve.kind != "compression":
        raise ConfigError(
            f"the data is a {curve.kind} creep curve but scene kind {scene_kind!r} only loads in "
            "compression; use a creep_test scene"
        )
    ratio = f["shear_ratio"] or None
    free = f["free"]
    history = getattr(curve, "stress", None)  # a HistoryCurve: strain under a stress history
    kw = dict(
        n_kelvin=f["n_kelvin"],
        shear_ratio=ratio,
        free=free,
        calibrate_first=f["calibrate"],
        optimizer=f["optimizer"],
        max_iter=f["max_iter"],
        checkpoint=f["checkpoint"],
        progress=progress,
        starts=f["starts"],
        start_spread=f["start_spread"],
        seed=f["seed"],
        stress=history,
        seeds=seeds,
        seed_iter=f["seed_iter"],
        method=f["method"],
        **(
            {"bound": f["bound"]}
            if f["optimizer"] == "lm"
            else {"learning_rate": f["learning_rate"], "clip": f["clip"]}
        ),
    )
    y = curve.compliance if history is None else curve.strain
    if sizes is None:
        fit, by_size = dem.fit_dem(raw, curve.time, y, overrides=sets, **kw), None
    else:  # the size study: one (joint) fit per size; the largest is the reported fit
        by_size = dem.fit_sizes(raw, curve.time, y, sizes, overrides=sets, **kw)
        fit = by_size[-1]
    prob, res = fit.problem, fit.refine
    joint = bool(fit.seeds)
    # a joint fit: the packings' curves at the joint law (K, n); their mean stands for the fit
    curves = prob.curves(fit.d_fit) if joint else fit.d_fit[None, :]
    d_fit = curves.mean(axis=0)
    held = [e for e in res.events if e["event"].startswith(dem.HELD)]
    if held:
        print(
            f"dem-jax fit: note: the fit was {dem.HELD} (time.dt = {prob.dt:.4g} s) from "
            f"iteration {held[0]['iter']}: its law may be softer than the best fit; lower "
            "time.dt in fit.scene_set to let it stiffen",
            file=sys.stderr,
        )
    scene_cfg = dem.fitted_scene_config(prob, res.theta)
    scene_cfg["scene"]["description"] = f"DEM fit of {curve.label}: the fitted contact law"
    # a joint fit: the first packing's field (each packing has its own particles)
    sens_prob = prob.members[0] if joint else prob
    sens = dem.sensitivity(sens_prob, res.theta) if f["sensitivity"] else None
    summary = {
        "normal": dem.law_dict(fit.normal),
        "shear": dem.law_dict(fit.shear) if fit.shear is not None else None,
        "normal_se": json_safe(dem.law_dict(fit.normal_se)),
        "correlation": json_safe(np.asarray(fit.correlation).tolist()),
        "param_names": fit.param_names,
        "rms_residual": fit.rms_residual,
        "rms_relative": fit.rms_relative,
        # several packings: the mean curve's (fit/compliance_per_Pa); rms_relative is over every
        # packing's points, their spread included
        "rms_relative_mean": _rms_relative(prob.members[0], d_fit) if joint else fit.rms_relative,
        "n_kelvin": prob.n_kelvin,
        "calibration_factor": fit.calibration_factor,
        "geometry_factor": json_safe(fit.geometry_factor),
        "geometry_factor_source": fit.geometry_factor_source,
        "geometry_factor_run": json_safe(fit.geometry_factor_run),
        "method": fit.method,
        "correspondence_error": json_safe(fit.correspondence_error),
        "iterations": len(res.grad_norm_history),
        "particles": prob.setup.sim.scene.n,
        "n_particles": int(prob.setup.sim.scene.n),
        "seeds": fit.seeds if joint else None,
        "normal_spread": _law(fit.normal_spread),
        "normal_total_se": _law(fit.normal_total_se),
        "seed_fits": [
            {"seed": s, "normal": _law(law), "geometry_factor": json_safe(g)}
            for s, law, g in zip(fit.seeds, fit.seed_normals, fit.geometry_factor, strict=True)
        ]
        if joint
        else None,
        "steps_per_simulation": prob.setup.steps,
        "events": res.events,
        "starts": len(fit.starts),
        "best_start": fit.best_start,
        # null for a start that ended non-finite or was skipped (JSON has no Infinity)
        "start_losses": json_safe([float(s["loss"]) for s in fit.starts]),
        "material": curve.label,
        "out": str(out),
        "scene_toml": str(scene_toml_path(out)),
        "dt": prob.dt,
    }
    if by_size is not None:
        summary["size_convergence"] = dem.size_convergence(by_size)
        change = dem.size_change(by_size)
        summary["size_change"] = json_safe(change)
        summary["size_tolerance"] = f["size_tolerance"]
        worst = max(change, key=change.get)
        if change[worst] > f["size_tolerance"]:
            n_a, n_b = (r["n_particles"] for r in summary["size_convergence"][-2:])
            warnings.warn(
                f"fit.sizes: the fitted {worst} changes by {100 * change[worst]:.3g} % between "
                f"{n_a} and {n_b} particles, above fit.size_tolerance = "
                f"{f['size_tolerance']:g}: the law is not converged in the sample size; add a "
                "larger size (docs/fitting.md: choosing the sample size)",
                stacklevel=2,
            )
    info = {
        "bulk": fit.bulk.summary(),
        "guess": dem.law_dict(fit.guess),
        "seconds_refine": res.seconds,
        "seconds_fit": fit.seconds,
        "seconds_total": time.perf_counter() - t_start,
        "starts": fit.starts,
        "best_start": fit.best_start,
        "seed_thetas": [r.theta.tolist() for r in fit.seed_fits],
    }
    used = prob.members[0].mask if joint else prob.mask
    write_dem_h5(out, cfg, curve, prob, res, d_fit, summary, info, sens, scene_cfg, curves, used)
    write_scene_toml(scene_toml_path(out), scene_cfg, out)
    summary["plot"] = None
    if cfg["output"]["plot"]:
        png = out.with_suffix(".png")
        band = curves if joint else None
        if plot_dem(png, curve, d_fit, used, cfg["output"]["plot_log_time"], band, fit.seeds):
            summary["plot"] = str(png)
    return summary


def scene_toml_path(out: Path) -> Path:
    """Where the fitted scene goes: ``fit_dem.h5`` -> ``fit_dem.scene.toml``."""
    return out.with_suffix(".scene.toml")


def write_scene_toml(path: Path, scene_cfg: dict, out: Path) -> None:
    """The scene the fit simulated, with the fitted contact law, as a config for ``dem-jax run``
    (written atomically, like the HDF5)."""
    from dem_jax.config import dumps_toml
    from dem_jax.output import atomic_path

    head = (
        f"# The scene of the DEM fit {out.name} with its fitted contact law and the settings the "
        "fit ran\n# (dt, mass scaling, duration, ...). Re-run the fitted law:\n"
        f"#   dem-jax run {path.name} --out rerun.h5\n\n"
    )
    with atomic_path(path) as tmp:
        tmp.write_text(head + dumps_toml(scene_cfg), encoding="utf-8")


def write_dem_h5(
    path, cfg, curve, prob, res, d_fit, summary, info, sens, scene_cfg, curves=None, used=None
) -> None:
    """HDF5 layout:

    attrs: mode="dem", config (JSON), scene_config (the resolved scene with the fitted contact
      law and the fit's settings, JSON: the ``.scene.toml`` written beside), summary (JSON), info
    data/: time_s, compliance_per_Pa (attrs kind, metadata); data under a stress history:
      strain, stress_Pa instead of compliance_per_Pa
    fit/: compliance_per_Pa (simulated, at the data times shifted by ramp/2; several packings:
      the mean of the packings' curves at the joint law), residual_per_Pa (a stress history:
      strain, residual_strain, simulated at the data times unshifted), used (bool: points in
      the loss), loss_history, grad_norm_history, theta (log parameters), events (JSON attr),
      geometry_factor (m: bulk / contact compliance of the packing, attr source "solve" (the
      one-solve calibration) or "run" (the fitted run's ratio); several packings: one per
      seed, (K,)), n_particles (the packing's particle count), attrs method (fit.method) and
      correspondence_error (NaN: no factor solved); several packings (fit.seeds /
      fit.n_seeds) also: attr seeds (K,), normal_spread/ and normal_total_se/ (k_maxwell,
      c_maxwell, k_kelvin, c_kelvin: relative standard deviation over the packings' own fits,
      and the combined standard error, SI), seeds/<seed>/ per packing: compliance_per_Pa (its
      curve at the joint law; a history: strain), theta (log parameters of its own fit),
      normal/ (its own fitted law), geometry_factor
    fit/size_convergence/ (only with fit.sizes): n_particles (S,), normal/ (k_maxwell,
      c_maxwell (S,), k_kelvin, c_kelvin (S, N)), attrs size_change (JSON: relative change
      of each free parameter between the two largest sizes) and size_tolerance
    starts/ (only with fit.starts > 1): theta0, theta (starts, p) log parameters before and
      after each start's refinement, loss (starts,) final loss (inf: non-finite); attr best
    parameters/normal/, parameters/shear/: k_maxwell, c_maxwell, k_kelvin, c_kelvin (SI)
    parameters/normal_se/: their standard errors (0: held fixed; NaN: undetermined);
    parameters/correlation: (f, f) over the free parameters, attr param_names (JSON list)
    sensitivity/: per particle, d loss / d parameter (k_maxwell (P,), c_maxwell (P,),
      k_kelvin (P, N), c_kelvin (P, N)) and *_log (times the parameter: d loss / d log p);
      positions (P, dim) of the particles at t = 0 for mapping
    """
    from dem_jax.output import atomic_h5, write_config

    with atomic_h5(path) as fh:
        write_config(fh, cfg)
        fh.attrs["mode"] = "dem"
        fh.attrs["scene_config"] = json.dumps(scene_cfg, sort_keys=True)
        fh.attrs["summary"] = json.dumps(summary, sort_keys=True)
        fh.attrs["info"] = json.dumps(info, sort_keys=True)
        history = prob.stress is not None
        write_data(fh, curve, history)
        g = fh.create_group("fit")
        if history:
            g["strain"], g["residual_strain"] = d_fit, d_fit - curve.strain
        else:
            g["compliance_per_Pa"] = d_fit
            g["residual_per_Pa"] = d_fit - curve.compliance
        g["used"] = prob.mask if used is None else used
        g["loss_history"] = np.asarray(res.loss_history)
        g["grad_norm_history"] = np.asarray(res.grad_norm_history)
        g["theta"] = res.theta
        gf = summary["geometry_factor"]
        g["geometry_factor"] = np.asarray(np.nan if gf is None else gf, float)
        g["geometry_factor"].attrs["source"] = summary["geometry_factor_source"]
        g["n_particles"] = summary["n_particles"]
        g.attrs["method"] = summary["method"]
        ce = summary["correspondence_error"]
        g.attrs["correspondence_error"] = np.nan if ce is None else ce
        if summary.get("seeds"):  # several packings: the spread and every packing's curve
            g.attrs["seeds"] = np.asarray(summary["seeds"])
            for name in ("normal_spread", "normal_total_se"):
                _write_law(g.create_group(name), summary[name])
            gs = g.create_group("seeds")
            key = "strain" if history else "compliance_per_Pa"
            for k, row in enumerate(summary["seed_fits"]):
                s = gs.create_group(str(row["seed"]))
                s[key] = np.asarray(curves[k])
                s["theta"] = np.asarray(info["seed_thetas"][k])
                s["geometry_factor"] = (
                    np.nan if row["geometry_factor"] is None else row["geometry_factor"]
                )
                _write_law(s.create_group("normal"), row["normal"])
        if "size_convergence" in summary:
            table = summary["size_convergence"]
            sc = g.create_group("size_convergence")
            sc["n_particles"] = np.asarray([r["n_particles"] for r in table])
            law = sc.create_group("normal")
            for k in table[0]["normal"]:
                law[k] = np.asarray([r["normal"][k] for r in table], float)
            sc.attrs["size_change"] = json.dumps(summary["size_change"])
            sc.attrs["size_tolerance"] = summary["size_tolerance"]
        g.attrs["events"] = json.dumps(res.events)
        if len(info.get("starts", [])) > 1:  # multi-start: every start's guess, result and loss
            st = fh.create_group("starts")
            st["theta0"] = np.asarray([s["theta0"] for s in info["starts"]])
            st["theta"] = np.asarray([s["theta"] for s in info["starts"]])
            st["loss"] = np.asarray([s["loss"] for s in info["starts"]])
            st.attrs["best"] = info["best_start"]
        p = fh.create_group("parameters")
        for name in ("normal", "shear", "normal_se"):
            if summary[name] is not None:
                _write_law(p.create_group(name), summary[name])
        corr = p.create_dataset("correlation", data=np.asarray(summary["correlation"], float))
        corr.attrs["param_names"] = json.dumps(summary["param_names"])
        if sens is not None:
            s = fh.create_group("sensitivity")
            for k, v in sens.items():
                s[k] = v
            s["positions"] = np.asarray(prob.setup.system.pos)


def _write_law(group, law: dict) -> None:
    """A law's fields (k_maxwell, c_maxwell, k_kelvin, c_kelvin) as datasets; null: NaN."""
    for k, v in law.items():
        group[k] = np.asarray(np.nan if v is None else v, float)


def plot_dem(png: Path, curve, d_fit, used, log_time: bool, curves=None, seeds=()) -> bool:
    """Data and the fitted simulation; several packings (``curves`` (K, n), ``seeds``): each
    packing's curve at the joint law, their band (min .. max) shaded, and their mean."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        print("dem-jax fit: note: matplotlib is not installed; no plot written", file=sys.stderr)
        return False
    fig = Figure(figsize=(6.4, 4.2))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(111)
    t = curve.time
    history = getattr(curve, "stress", None)
    if history is not None:  # creep and recovery: strain vs time, linear, with the stress
        log_time = False
    keep = t > 0 if log_time else np.ones_like(t, bool)
    y = curve.compliance if history is None else curve.strain
    ax.plot(t[keep], y[keep], "o", ms=3, label=f"data ({curve.label})")
    on = keep & used
    if curves is not None:
        ax.fill_between(
            t[on], curves[:, on].min(axis=0), curves[:, on].max(axis=0), color="C1", alpha=0.2,
            lw=0, label=f"{len(curves)} packings: min .. max",
        )  # fmt: skip
        each = "each packing (seeds " + ", ".join(map(str, seeds)) + ")"
        for k, c in enumerate(curves):
            ax.plot(
                t[on], c[on], "-", color="C1", lw=0.7, alpha=0.8, label=each if k == 0 else None
            )
    label = "DEM, fitted contacts" if curves is None else "DEM, mean over the packings"
    ax.plot(t[on], d_fit[on], "-", color="C1" if curves is None else "k", label=label)
    if log_time:
        ax.set_xscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("compliance (1/Pa)" if history is None else "strain")
    if history is not None:
        axs = ax.twinx()
        axs.plot(t, history, "--", color="0.5", lw=1.0)
        axs.set_ylabel("stress, Pa (dashed)")
    ax.legend()
    fig.tight_layout()
    tmp = png.with_name(png.name + ".tmp.png")
    fig.savefig(tmp, dpi=120)
    tmp.replace(png)
    return True
