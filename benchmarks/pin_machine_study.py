"""Pin-machine studies (issue 6): does the creep contact bring the stresses down, what does the
shaft torque depend on, and does a field of contact parameters localise the kneading?

Studies on the 2D pin machine (``configs/pin_machine_2d.toml``, the scene
:mod:`dem_jax.scenes.pin_machine`), one command each (``--suffix S`` appends S to the
results' file names, ``--set`` overrides config keys):

    python benchmarks/pin_machine_study.py compare            # (a) ~9 min on a loaded 2-core
    python benchmarks/pin_machine_study.py horizon            # (b) ~10 min
    python benchmarks/pin_machine_study.py gradient --steps 8500 --suffix _long   # (b) ~10 min
    python benchmarks/pin_machine_study.py localise           # (c) ~10 min

Measures: the scene's own (:func:`dem_jax.scenes.pin_machine.make_measure`, built on the pure
functions of :mod:`dem_jax.kneading`), plus the positions: per-particle Love–Weber stress over
the particle and wall contacts (V_i = particle volume / fill fraction), its pressure
(compression positive) and von Mises stress, Pa (2D: of the disc slab); the shear rate of the
least-squares velocity gradient over the neighbours closer than the skin; the drive torque on
the rotor (shaft + rotating pins), N m. Accumulated shear strain per particle: the sum over
records of shear rate x record interval (sampled at the records, not integrated every step).

(a) ``compare``: the same machine with the creep law and with ``scheme = "linear"`` (spring ||
dashpot) of the same stiffness at the machine's loading time: k = 1 / J(t_load), J the creep
law's contact compliance, t_load = 1 / gamma_dot_nominal with gamma_dot_nominal = omega R_s /
(R_b - R_s) (the Couette shear rate of the annulus between shaft R_s and barrel R_b). The
dashpot: c = 2 zeta sqrt(k m_pair), damping ratio zeta (``--zeta``, default 0.2) of a contact
of two mean particles (reduced mass m_pair, masses as scaled in the scene). The dashpot that
would dissipate like the creep law per cycle at the loading rate, Im K*(w) / w with
w = 1 / t_load and K* = 1 / J*(w) the creep law's complex stiffness, is ~100 N s/m for the
shipped laws: its relaxation time m / c ~ 1e-7 s lies far below any explicit step, so it is
only reported (``c_loss``). A third run, ``linear-instant``, takes the instantaneous stiffness
k = 1 / J(0) = k_maxwell (a linear model calibrated on the instantaneous, elastic response)
with its own c. The linear runs use time.dt / m, m the smallest integer
that makes the step stable for them (the linear step stiffness is k + c/dt), and
record_every x m, so the records fall at the same times. Every law of the config (normal,
shear, wall) is converted the same way. Statistics pool the loaded particles (non-zero
stress) over the records of the second half of the run (the machine past its spin-up): mean,
p50, p90, p99, max of pressure and von Mises; mean drive torque and power.
Writes ``benchmarks/results/pin_machine_linear_vs_creep.{csv,md,png}``.

(b) ``gradient``: d(mean drive torque over the second half of a rollout from t = 0)/d(contact
parameters) by reverse mode through the whole rollout, ``make_rollout(..., checkpoint=True)``
(``jax.checkpoint`` on each block of ``record_every`` steps), w.r.t. every leaf of the normal
and shear laws (k_maxwell, c_maxwell, k_kelvin_i, c_kelvin_i), particle and wall laws
separately, as elasticities theta/T dT/dtheta, and central finite differences (relative steps
1e-1, 1e-3, 1e-6) for the particle normal k_maxwell and c_maxwell. ``horizon``: the same
derivative for k_maxwell over horizons of K = 1, 2, 4, 8 records from one state of the running
machine (after ``--start`` s, not differentiated), against central differences (relative
steps ``--fd-steps``): where the reverse-mode (pathwise) derivative agrees with the
differences and where the granular flow's sensitivity to the parameters makes it useless.
Writes ``benchmarks/results/pin_machine_gradient{suffix}.{csv,md}``.

(c) ``localise``: uniform parameters vs a random per-particle field (every creep parameter of
the normal and shear laws times its own exp(s z), z standard normal, s = ``--spread``)
vs a zone field (particles starting in the outer half of the annulus get every parameter
times ``--zone-factor``), each mixed per contact by the harmonic mean
(:class:`dem_jax.simulate.Material`). Per run: accumulated shear strain per particle, its
radial profile, the share of the total strain carried by the 10% most strained particles,
its coefficient of variation, the rank correlation between a particle's stiffness factor and
its strain, the Lacey index of the half-plane tags (x < axis at t = 0). Writes
``benchmarks/results/pin_machine_localisation.{md,png}``.

Every results file records the command line, the CPU model, the load average and the wall
times. The numbers are simulation results of the configured (illustrative) contact
parameters, not measurements of a real margarine.
"""

from __future__ import annotations

import argparse
import copy
import csv
import datetime
import io
import math
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT))

import machine  # noqa: E402

from dem_jax import creep, rollout, scenes, simulate  # noqa: E402
from dem_jax import walls as wl  # noqa: E402
from dem_jax.config import apply_overrides, load_toml  # noqa: E402
from dem_jax.output import atomic_path  # noqa: E402
from dem_jax.scenes import pin_machine  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
DEFAULT_CONFIG = ROOT / "configs" / "pin_machine_2d.toml"
QS = (50.0, 90.0, 99.0)
LAW_TABLES = (("normal",), ("shear",), ("wall", "normal"), ("wall", "shear"))

# --------------------------------------------------------------------------- the machine


def geometry(setup) -> dict:
    """Axis, shaft and barrel radii (m), shaft omega (rad/s) of a ``pin_machine`` setup."""
    mach, info = pin_machine.machine_of(setup)
    return {
        "center": np.asarray(mach.center, float),
        "r_shaft": float(mach.region.r_in),
        "r_barrel": float(mach.region.r_out),
        "omega": float(mach.omega),
        "spinup": float(mach.spinup),
        "fill_fraction": float(info["fill"].fraction),
        "interval": float(info["interval"]),
        "thickness": float(info["thickness"]),
    }


def nominal_shear_rate(geo: dict) -> float:
    """Couette estimate of the annulus' shear rate, 1/s: omega R_s / (R_b - R_s)."""
    return abs(geo["omega"]) * geo["r_shaft"] / (geo["r_barrel"] - geo["r_shaft"])


def study_measure(setup):
    """The scene's measure (:func:`dem_jax.scenes.pin_machine.make_measure`: drive torque,
    per-particle pressure, von_mises, shear_rate, ...) plus the positions ``pos`` (P, d) m."""

    def measure(mat, s):
        out = setup.measure(mat, s)
        out["pos"] = s.pos
        return out

    return measure


def pooled_stats(rec: dict, t0: float) -> dict:
    """Mean, p50, p90, p99, max of pressure and von Mises over the (record, particle) pairs
    with t >= t0 and a loaded particle (non-zero stress: at least one contact); mean drive
    torque and power over the same records."""
    sel = rec["time"] >= t0
    out = {
        "records": int(sel.sum()),
        "mean_torque": float(np.mean(rec["torque"][sel])),
        "mean_power": float(np.mean(rec["power"][sel])),
    }
    loaded = (rec["pressure"][sel] != 0) | (rec["von_mises"][sel] != 0)
    if not loaded.any():
        raise RuntimeError("no particle has a contact in the window: is the barrel filled?")
    out["loaded_fraction"] = float(np.mean(loaded))
    for key in ("pressure", "von_mises"):
        x = rec[key][sel][loaded]
        out[f"{key}_mean"] = float(np.mean(x))
        for q, v in zip(QS, np.percentile(x, QS), strict=True):
            out[f"{key}_p{int(q)}"] = float(v)
        out[f"{key}_max"] = float(np.max(x))
    f = rec["contact_force_stats"][sel]  # per record: mean, p50, p90, p99, max (N)
    out["contact_force_mean"] = float(np.mean(f[:, 0]))
    out["contact_force_p99"] = float(np.mean(f[:, 3]))
    return out


def accumulated_strain(rec: dict, interval: float) -> np.ndarray:
    """(P,) sum over records of shear rate x record interval (the scene's sampled estimate,
    :func:`dem_jax.scenes.pin_machine.machine_group`)."""
    return np.sum(rec["shear_rate"], axis=0) * interval


# --------------------------------------------------------------------------- configs


def load_raw(config: str, sets: list[str]) -> dict:
    return apply_overrides(load_toml(config), sets or None)


def build(raw: dict):
    return scenes.build(scenes.resolve_config(copy.deepcopy(raw)))


def build_stable(raw: dict):
    """Build ``raw``; where its time.dt is above the stable step of its laws
    (:func:`dem_jax.simulate.stable_dt`, stiffer linear or field laws), divide time.dt by the
    smallest integer m that makes it stable with a 10% margin and multiply time.record_every
    by m, so the records fall at the same times."""
    trial = copy.deepcopy(raw)
    trial.setdefault("time", {})["allow_unstable_dt"] = True
    setup = build(trial)
    dt0 = setup.sim.scene.dt
    m = 1
    while simulate.stable_dt(setup.sim.scene.replace(dt=dt0 / m), setup.material) < 1.1 * dt0 / m:
        m += 1
    out = copy.deepcopy(raw)
    out["time"]["dt"] = dt0 / m
    out["time"]["record_every"] = setup.record_every * m
    return build(out)


def _get(tab: dict, path: tuple):
    for k in path:
        if not isinstance(tab, dict) or k not in tab:
            return None
        tab = tab[k]
    return tab


def linear_equivalent(
    p: creep.CreepParams, t_load: float, m_pair: float, zeta: float, instant: bool = False
) -> dict:
    """Spring || dashpot for the creep law ``p`` (module docstring): k = 1 / J(t_load)
    (``instant``: 1 / J(0) = k_maxwell), c = 2 zeta sqrt(k m_pair). Also returns, for the
    record, c_loss = Im K*(w) / w at w = 1 / t_load (the dashpot that would dissipate like the
    creep law per cycle; far too stiff for an explicit step)."""
    w = 1.0 / t_load
    kk, ck = np.asarray(p.k_kelvin, float), np.asarray(p.c_kelvin, float)
    j_star = 1.0 / p.k_maxwell + 1.0 / (1j * w * p.c_maxwell) + np.sum(1.0 / (kk + 1j * w * ck))
    k = float(p.k_maxwell) if instant else float(1.0 / creep.compliance(p, t_load))
    return {
        "k": k,
        "c": 2.0 * zeta * math.sqrt(k * m_pair),
        "c_loss": float((1.0 / j_star).imag / w),
    }


def to_linear(raw: dict, t_load: float, m_pair: float, zeta: float, instant: bool = False):
    """(raw config with every creep law replaced by :func:`linear_equivalent`, the laws)."""
    raw = copy.deepcopy(raw)
    contact = raw["contact"]
    contact["scheme"] = "linear"
    laws = {}
    for path in LAW_TABLES:
        tab = _get(contact, path)
        if not tab or "k_maxwell" not in tab:
            continue
        p = creep.CreepParams(
            k_maxwell=float(tab["k_maxwell"]),
            c_maxwell=float(tab["c_maxwell"]),
            k_kelvin=list(tab["k_kelvin"]),
            c_kelvin=list(tab["c_kelvin"]),
        )
        lin = linear_equivalent(p, t_load, m_pair, zeta, instant)
        for k in ("k_maxwell", "c_maxwell", "k_kelvin", "c_kelvin"):
            tab.pop(k, None)
        tab.update(k=lin["k"], c=lin["c"])
        laws[".".join(path)] = lin
    if contact.get("field") or contact.get("zones"):
        raise ValueError("compare: run it on uniform contacts (no [contact.field] / zones)")
    return raw, laws


# --------------------------------------------------------------------------- running


def run(setup, measure, steps: int | None = None):
    steps = steps or setup.steps
    t0 = time.perf_counter()
    system, rec, _ = rollout.run(
        setup.sim, setup.material, setup.system, steps, setup.record_every, measure
    )
    return system, rec, time.perf_counter() - t0


def revision() -> str:
    """git HEAD and the files of dem_jax/ and the config that differ from it."""
    import subprocess

    def git(*a):
        try:
            return subprocess.run(
                ["git", "-C", str(ROOT), *a], capture_output=True, text=True, check=True
            ).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return "unknown"

    files = ["dem_jax", "configs/pin_machine_2d.toml"]
    dirty = git("status", "--short", "--", *files)
    return git("rev-parse", "--short", "HEAD") + (f" (modified: {dirty!r})" if dirty else "")


REVISION = revision()


def header(args_line: str, extra: str = "") -> str:
    return (
        f"- command: `{args_line}`; code at {REVISION} (at the start of the run)\n"
        f"- date: {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC; machine: "
        f"{machine.cpu_model()}, {os.cpu_count()} cores; load average at start "
        f"{extra}; Python {platform.python_version()}, JAX {jax.__version__}, float64\n"
    )


def write_text(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_csv(path: Path, rows: list[dict]) -> None:
    buf = io.StringIO()
    keys = list(rows[0])
    for r in rows[1:]:
        keys += [k for k in r if k not in keys]
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    w.writerows(rows)
    write_text(path, buf.getvalue())


def cmd_line() -> str:
    return "python " + " ".join(
        shlex.quote(a) for a in [os.path.relpath(sys.argv[0], ROOT)] + sys.argv[1:]
    )


# --------------------------------------------------------------------------- (a) compare


def study_compare(args) -> None:
    load0 = machine.loadavg()
    raw = load_raw(args.config, args.set)
    creep_setup = build(raw)
    geo = geometry(creep_setup)
    gdot = nominal_shear_rate(geo)
    t_load = 1.0 / gdot
    m_pair = 0.5 * float(np.mean(creep_setup.sim.scene.mass))  # reduced mass of two, scaled
    variants = [("creep", raw, {})]
    lin_raw, lin_laws = to_linear(raw, t_load, m_pair, args.zeta)
    variants.append(("linear", lin_raw, lin_laws))
    inst_raw, inst_laws = to_linear(raw, t_load, m_pair, args.zeta, instant=True)
    variants.append(("linear-instant", inst_raw, inst_laws))
    rows, recs = [], {}
    for name, rw, laws in variants:
        setup = creep_setup if name == "creep" else build_stable(rw)
        _, rec, wall = run(setup, study_measure(setup))
        t_end = float(rec["time"][-1])
        st = pooled_stats(rec, 0.5 * t_end)
        strain = accumulated_strain(rec, geo["interval"])
        row = {"model": name, **st}
        row["mean_accumulated_strain"] = float(np.mean(strain))
        row["lacey_end"] = float(rec["lacey"][-1])
        row["wall_s"] = round(wall, 1)
        row["dt"] = setup.sim.scene.dt
        row["laws"] = "; ".join(
            f"{k}: k={v['k']:.4g} N/m, c={v['c']:.4g} N s/m (c_loss {v['c_loss']:.4g} N s/m)"
            for k, v in laws.items()
        )
        rows.append(row)
        recs[name] = rec
        print(name, {k: v for k, v in row.items() if k != "laws"}, flush=True)
    write_csv(RESULTS / f"pin_machine_linear_vs_creep{args.suffix}.csv", rows)
    n_part = creep_setup.sim.scene.n
    md = ["# Pin machine: contact stresses, linear vs creep contacts\n"]
    md.append(header(cmd_line(), load0))
    md.append(
        f"- scene: `{os.path.relpath(args.config, ROOT)}` {' '.join(args.set or [])}; {n_part} "
        f"particles, {creep_setup.steps} steps of {creep_setup.sim.scene.dt:.3g} s "
        f"({creep_setup.steps * creep_setup.sim.scene.dt:.3g} s), solid fraction "
        f"{geo['fill_fraction']:.3f}\n"
        f"- loading rate: omega = {geo['omega']:.4g} rad/s, gamma_dot_nominal = omega R_s / "
        f"(R_b - R_s) = {gdot:.4g} 1/s, t_load = {t_load:.4g} s\n"
        f"- statistics over the records with t >= half the run, loaded particles (non-zero "
        "stress); "
        f"stresses in Pa (2D: discs of thickness {geo['thickness']:.3g} m), torque N m\n"
        "- load average at the end: " + machine.loadavg() + "\n\n"
    )
    cols = ["mean_torque", "mean_power"] + [
        f"{k}_{s}" for k in ("pressure", "von_mises") for s in ("mean", "p50", "p90", "p99", "max")
    ]
    cols += ["contact_force_mean", "contact_force_p99", "loaded_fraction"]
    cols += ["mean_accumulated_strain", "lacey_end", "wall_s"]
    md.append("| quantity | " + " | ".join(r["model"] for r in rows) + " | linear / creep |\n")
    md.append("|---|" + "---|" * (len(rows) + 1) + "\n")
    for c in cols:
        vals = [r[c] for r in rows]
        ratio = vals[1] / vals[0] if vals[0] else float("nan")
        md.append(f"| {c} | " + " | ".join(f"{v:.4g}" for v in vals) + f" | {ratio:.3g} |\n")
    md.append(
        f"\nLinear laws: k = 1/J(t_load) (linear) resp. 1/J(0) (linear-instant), c = 2 zeta "
        f"sqrt(k m_pair), zeta = {args.zeta:g}, m_pair = {m_pair:.4g} kg (half the mean scaled "
        "particle mass); c_loss = Im K*(w)/w at w = 1/t_load, the dashpot that would dissipate "
        "like the creep law per cycle, for reference only:\n\n"
    )
    for r in rows[1:]:
        md.append(f"- {r['model']}: {r['laws']}\n")
    write_text(RESULTS / f"pin_machine_linear_vs_creep{args.suffix}.md", "".join(md))
    _plot_compare(recs, rows, RESULTS / f"pin_machine_linear_vs_creep{args.suffix}.png")


def _plot_compare(recs: dict, rows: list, path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed (extra 'plot'): no PNG", file=sys.stderr)
        return
    fig, ax = plt.subplots(1, 3, figsize=(14, 4))
    for name, rec in recs.items():
        ax[0].plot(rec["time"], rec["torque"], label=name, lw=1)
        sel = rec["time"] >= 0.5 * rec["time"][-1]
        touch = (rec["pressure"][sel] != 0) | (rec["von_mises"][sel] != 0)
        for k, a in (("pressure", ax[1]), ("von_mises", ax[2])):
            x = np.sort(rec[k][sel][touch])
            x = x[x > 1e-3 * np.median(x)]  # round-off-sized stresses of barely loaded discs
            a.plot(x, 1.0 - np.arange(len(x)) / len(x), label=name)
    ax[0].set(xlabel="time, s", ylabel="drive torque on the rotor, N m")
    for k, a in (("pressure", ax[1]), ("von_mises", ax[2])):
        a.set(
            xscale="log",
            yscale="log",
            xlabel=f"particle {k.replace('_', ' ')}, Pa",
            ylabel="fraction exceeding",
        )
    for a in ax:
        a.legend()
    fig.tight_layout()
    with atomic_path(path, ".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------- (b) gradient


def _as_float_leaves(material):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), material)


def _leaf_names(material) -> list[str]:
    names = []
    for field in ("normal", "shear", "wall_normal", "wall_shear"):
        p = getattr(material, field)
        if p is None:
            continue
        for k in ("k_maxwell", "c_maxwell", "k_kelvin", "c_kelvin"):
            v = np.asarray(getattr(p, k))
            if v.ndim == 0:
                names.append((field, k, None))
            else:
                names += [(field, k, i) for i in range(v.shape[-1])]
    return names


def _get_leaf(material, name):
    field, k, i = name
    v = getattr(getattr(material, field), k)
    return v if i is None else v[i]


def _scaled(material, name, factor):
    field, k, i = name
    p = getattr(material, field)
    v = jnp.asarray(getattr(p, k))
    v = v * factor if i is None else v.at[i].multiply(factor)
    return material._replace(**{field: type(p)(**{**p.__dict__, k: v})})


def _central_difference(f_loss, material, name, h, *args) -> float:
    """d loss / d leaf ``name`` by central differences with relative step h (first output of
    ``f_loss(material, *args)``)."""
    up = float(f_loss(_scaled(material, name, 1 + h), *args)[0])
    dn = float(f_loss(_scaled(material, name, 1 - h), *args)[0])
    return (up - dn) / (2 * h * float(_get_leaf(material, name)))


def study_gradient(args) -> None:
    load0 = machine.loadavg()
    raw = load_raw(args.config, args.set)
    setup = build(raw)
    if setup.sim.scene.scheme == "linear" or setup.sim.scene.heterogeneous:
        raise ValueError("gradient: run it on uniform creep contacts")
    steps = args.steps or setup.steps
    every = setup.record_every
    n_rec = steps // every
    measure = pin_machine.torque_measure(setup)
    roll = rollout.make_rollout(setup.sim, measure, every, n_rec, checkpoint=True)
    mat0 = _as_float_leaves(setup.material)
    t_end = n_rec * every * setup.sim.scene.dt
    t0 = args.window * t_end

    def loss(mat):
        sysf, rec = roll(mat, setup.system)
        # records at t >= t0 (half a record of slack against the rounding of the summed time)
        t_lo = t0 - 0.5 * every * setup.sim.scene.dt
        return pin_machine.mean_torque(rec, t_lo, 2.0 * t_end), sysf.nbrs.overflow

    f_loss = jax.jit(loss)
    tic = time.perf_counter()
    val, overflow = jax.block_until_ready(f_loss(mat0))
    t_fwd_c = time.perf_counter() - tic
    tic = time.perf_counter()
    val, overflow = jax.block_until_ready(f_loss(mat0))
    t_fwd = time.perf_counter() - tic
    val = float(val)
    if bool(overflow):
        raise RuntimeError("gradient: neighbour overflow; raise neighbors.capacity in the config")
    g_fn = jax.jit(jax.grad(lambda m: loss(m)[0]))
    tic = time.perf_counter()
    grad = g_fn(mat0)
    jax.block_until_ready(grad)
    t_grad = time.perf_counter() - tic
    names = _leaf_names(mat0)
    rows = []
    for nm in names:
        theta = float(_get_leaf(mat0, nm))
        g = float(_get_leaf(grad, nm))
        rows.append(
            {
                "law": nm[0],
                "parameter": nm[1] + ("" if nm[2] is None else f"[{nm[2]}]"),
                "value": theta,
                "dT_dtheta": g,
                "elasticity": theta * g / float(val),
            }
        )
    # central finite differences for two leaves of the particle normal law
    fd_rows = []
    tic = time.perf_counter()
    fd_plan = [
        (("normal", "k_maxwell", None), FD_STEPS_K),
        (("normal", "c_maxwell", None), (1e-6,)),
    ]
    for nm, steps_h in fd_plan:
        g_ad = float(_get_leaf(grad, nm))
        for h in steps_h:
            g_fd = _central_difference(f_loss, mat0, nm, h)
            fd_rows.append(
                {
                    "parameter": f"{nm[0]}.{nm[1]}",
                    "rel_step": h,
                    "fd": g_fd,
                    "ad": g_ad,
                    "rel_diff": abs(g_fd - g_ad) / max(abs(g_ad), 1e-300),
                }
            )
    t_fd = time.perf_counter() - tic
    for r in fd_rows:
        print(r, flush=True)
    write_csv(RESULTS / f"pin_machine_gradient{args.suffix}.csv", rows)
    md = ["# Pin machine: gradient of the mean shaft torque w.r.t. the contact parameters\n"]
    md.append(header(cmd_line(), load0))
    md.append(
        f"- scene: `{os.path.relpath(args.config, ROOT)}` {' '.join(args.set or [])}; "
        f"{setup.sim.scene.n} particles, {n_rec * every} steps of {setup.sim.scene.dt:.3g} s "
        f"({t_end:.3g} s), record every {every} steps (= the checkpoint block)\n"
        f"- loss T = mean over the records with t >= {t0:.3g} s of the particles' axial torque "
        f"(the drive torque on the rotor: shaft + rotating pins): T = {val:.6g} N m\n"
        f"- wall times: forward {t_fwd:.1f} s (first call with compile {t_fwd_c:.1f} s); "
        f"reverse-mode gradient with compile {t_grad:.1f} s; {len(fd_rows) * 2} finite-"
        f"difference runs {t_fd:.1f} s; load average at the end {machine.loadavg()}\n\n"
        "| law | parameter | value | dT/dtheta | elasticity theta/T dT/dtheta |\n"
        "|---|---|---|---|---|\n"
    )
    for r in rows:
        md.append(
            f"| {r['law']} | {r['parameter']} | {r['value']:.4g} | {r['dT_dtheta']:.4g} | "
            f"{r['elasticity']:.4g} |\n"
        )
    tied: dict = {}
    for r in rows:
        tied[r["parameter"]] = tied.get(r["parameter"], 0.0) + r["elasticity"]
    md.append(
        "\nElasticity when the parameter of all four laws (particle and wall, normal and shear) "
        "is scaled together (sum of the rows above):\n\n| parameter | elasticity |\n|---|---|\n"
    )
    for k, v in tied.items():
        md.append(f"| {k} | {v:.4g} |\n")
    md.append(
        "\nCentral finite differences (relative step h, theta (1 +- h)) vs reverse mode:\n\n"
        "| parameter | h | finite difference | reverse mode | relative difference |\n"
        "|---|---|---|---|---|\n"
    )
    for r in fd_rows:
        md.append(
            f"| {r['parameter']} | {r['rel_step']:g} | {r['fd']:.6g} | {r['ad']:.6g} | "
            f"{r['rel_diff']:.2e} |\n"
        )
    write_text(RESULTS / f"pin_machine_gradient{args.suffix}.md", "".join(md))


def study_horizon(args) -> None:
    """Reverse mode vs central differences of the mean drive torque over growing horizons
    (``--horizons`` records of ``record_every`` steps) from one state of the running machine
    (after ``--start`` s, reached by a forward run that is not differentiated)."""
    load0 = machine.loadavg()
    raw = load_raw(args.config, args.set)
    setup = build(raw)
    if setup.sim.scene.scheme == "linear" or setup.sim.scene.heterogeneous:
        raise ValueError("gradient: run it on uniform creep contacts")
    every, dt = setup.record_every, setup.sim.scene.dt
    n_start = max(1, round(args.start / (every * dt))) * every
    tic = time.perf_counter()
    sys0, _, sim = rollout.run(
        setup.sim, setup.material, setup.system, n_start, every, pin_machine.torque_measure(setup)
    )
    t_spin = time.perf_counter() - tic
    horizons = sorted(args.horizons)
    n_max = horizons[-1]
    roll = rollout.make_rollout(sim, pin_machine.torque_measure(setup), every, n_max, True)
    mat0 = _as_float_leaves(setup.material)

    def loss(mat, k):
        sysf, rec = roll(mat, sys0)
        w = jnp.arange(n_max) < k  # the first k records: later ones get a zero cotangent
        return jnp.sum(jnp.where(w, rec["torque"], 0.0)) / k, sysf.nbrs.overflow

    f_loss = jax.jit(loss)
    g_loss = jax.jit(jax.grad(lambda m, k: loss(m, k)[0]))
    nm = ("normal", "k_maxwell", None)
    rows = []
    t_ad = t_fd = 0.0
    for k in horizons:
        val, overflow = jax.block_until_ready(f_loss(mat0, k))
        if bool(overflow):
            raise RuntimeError("horizon: neighbour overflow; raise neighbors.capacity")
        tic = time.perf_counter()
        grad = jax.block_until_ready(g_loss(mat0, k))
        t_ad += time.perf_counter() - tic
        g_ad = float(_get_leaf(grad, nm))
        row = {"records": k, "steps": k * every, "horizon_s": k * every * dt, "T": float(val)}
        row["ad"] = g_ad
        tic = time.perf_counter()
        for h in args.fd_steps:
            row[f"fd_{h:g}"] = _central_difference(f_loss, mat0, nm, h, k)
        t_fd += time.perf_counter() - tic
        rows.append(row)
        print(row, flush=True)
    write_csv(RESULTS / f"pin_machine_gradient{args.suffix}.csv", rows)
    md = ["# Pin machine: reverse-mode torque gradient vs finite differences over horizons\n"]
    md.append(header(cmd_line(), load0))
    md.append(
        f"- scene: `{os.path.relpath(args.config, ROOT)}` {' '.join(args.set or [])}; "
        f"{setup.sim.scene.n} particles, dt = {dt:.3g} s; start state: a forward run of "
        f"{n_start} steps ({n_start * dt:.3g} s, spin-up {pin_machine.machine_of(setup)[0].spinup}"
        f" s; {t_spin:.1f} s wall), not differentiated\n"
        f"- loss T(K) = mean drive torque (N m) over the first K records ({every} steps each, "
        "= the jax.checkpoint block) after the start state; d T / d k_maxwell of the particle "
        "normal law (N m per N/m) by reverse mode through the checkpointed rollout and by "
        f"central differences with relative steps {', '.join(f'{h:g}' for h in args.fd_steps)}"
        "\n"
        f"- one compiled rollout of {n_max} records for every K (later records carry zero "
        f"weight); wall: reverse mode {t_ad:.1f} s, finite differences {t_fd:.1f} s (runs "
        f"after compilation); load average at the end {machine.loadavg()}\n\n"
    )
    fd_keys = [f"fd_{h:g}" for h in args.fd_steps]
    md.append(
        "| records K | steps | horizon, s | T, N m | reverse mode | "
        + " | ".join(f"central diff. h={h:g}" for h in args.fd_steps)
        + " |\n|---|---|---|---|---|"
        + "---|" * len(fd_keys)
        + "\n"
    )
    for r in rows:
        md.append(
            f"| {r['records']} | {r['steps']} | {r['horizon_s']:.4g} | {r['T']:.5g} | "
            f"{r['ad']:.4g} | " + " | ".join(f"{r[k]:.4g}" for k in fd_keys) + " |\n"
        )
    write_text(RESULTS / f"pin_machine_gradient{args.suffix}.md", "".join(md))


# --------------------------------------------------------------------------- (c) localise


FD_STEPS_K = (1e-1, 1e-3, 1e-6)


def _spearman(a, b) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


ALL_CREEP = ["k_maxwell", "c_maxwell", "k_kelvin", "c_kelvin"]


def study_localise(args) -> None:
    load0 = machine.loadavg()
    raw = load_raw(args.config, args.set)
    if raw.get("contact", {}).get("field") or raw.get("contact", {}).get("zones"):
        raise ValueError("localise: start from uniform contacts (no [contact.field] / zones)")
    base = build(raw)
    geo = geometry(base)
    r_mid = 0.5 * (geo["r_shaft"] + geo["r_barrel"])
    rnd = copy.deepcopy(raw)
    rnd["contact"]["field"] = {"spread": args.spread, "seed": args.seed, "params": ALL_CREEP}
    zon = copy.deepcopy(raw)
    zon["contact"]["zones"] = {
        "radii": [r_mid],
        "factors": [1.0, args.zone_factor],
        "params": ALL_CREEP,
    }
    variants = {
        "uniform": raw,
        f"random (log-normal s={args.spread:g})": rnd,
        f"zones (outer half x{args.zone_factor:g})": zon,
    }
    k0 = float(base.material.normal.k_maxwell)
    n = base.sim.scene.n
    pos0 = np.asarray(base.system.pos)
    r0 = np.linalg.norm(pos0[:, :2] - geo["center"][:2], axis=1)
    results = {}
    for name, rw in variants.items():
        setup = base if name == "uniform" else build_stable(rw)
        fac = np.broadcast_to(np.asarray(setup.material.normal.k_maxwell, float) / k0, (n,))
        sys_end, rec, wall = run(setup, study_measure(setup))
        strain = accumulated_strain(rec, geo["interval"])
        srt = np.sort(strain)[::-1]
        top = float(np.sum(srt[: max(1, n // 10)]) / np.sum(srt))
        # rank correlation of the parameter factor with the strain relative to the mean strain
        # of the particles that started in the same radial quarter of the gap (the flow itself
        # strains the inner particles more: that part is taken out)
        quarter = np.clip(((r0 - geo["r_shaft"]) / (geo["r_barrel"] - geo["r_shaft"]) * 4), 0, 3)
        quarter = quarter.astype(int)
        q_mean = np.array([np.mean(strain[quarter == q]) for q in range(4)])
        rel = strain / q_mean[quarter]
        varies = any(np.std(fac[quarter == q]) > 0 for q in range(4))
        rho = _spearman(fac, rel) if varies else float("nan")  # nan: no spread within quarters
        outer = r0 > r_mid
        half = rec["time"] >= 0.5 * rec["time"][-1]
        results[name] = {
            "strain": strain,
            "pos": rec["pos"][-1],
            "walls": jax.tree_util.tree_map(np.asarray, sys_end.walls),
            "fac": fac,
            "mean_strain": float(np.mean(strain)),
            "cv_strain": float(np.std(strain) / np.mean(strain)),
            "top10_share": top,
            "spearman_factor_strain": rho,
            "outer_inner_strain": float(np.mean(strain[outer]) / np.mean(strain[~outer])),
            "median_strain": float(np.median(strain)),
            "p90_p50_strain": float(np.percentile(strain, 90) / np.median(strain)),
            "outer_inner_median": float(np.median(strain[outer]) / np.median(strain[~outer])),
            "max_over_mean_strain": float(np.max(strain) / np.mean(strain)),
            "lacey_end": float(rec["lacey"][-1]),
            "mean_torque": float(np.mean(rec["torque"][half])),
            "pressure_p99": float(np.mean(rec["pressure_stats"][half][:, 3])),
            "wall_s": wall,
            "dt": setup.sim.scene.dt,
        }
        print(name, {k: v for k, v in results[name].items() if isinstance(v, float)}, flush=True)
    edges = np.linspace(geo["r_shaft"], geo["r_barrel"], 5)
    md = ["# Pin machine: does a field of contact parameters localise the kneading?\n"]
    md.append(header(cmd_line(), load0))
    md.append(
        f"- scene: `{os.path.relpath(args.config, ROOT)}` {' '.join(args.set or [])}; {n} "
        f"particles, {base.steps} steps of {base.sim.scene.dt:.3g} s "
        f"({base.steps * base.sim.scene.dt:.3g} s). Fields act on every creep parameter "
        "(k_maxwell, c_maxwell, k_kelvin, c_kelvin) of the normal and shear particle laws; wall "
        f"laws uniform. Random: [contact.field] spread {args.spread:g}, seed {args.seed}: every "
        "parameter (and Kelvin unit) of every particle gets its own log-normal factor, so "
        "stiffnesses and time constants vary; zones: [contact.zones] radii = "
        f"[{r_mid:.4g}] m, factors = [1, {args.zone_factor:g}]: one factor for all parameters, "
        "so the time constants stay and only the stiffness scale changes\n"
        "- strain: accumulated shear strain per particle (sum of the shear rate sampled at the "
        "records x record interval); top10_share: fraction of the total strain carried by the "
        "10% most strained particles; cv: std / mean; outer_inner_strain: mean strain of the "
        "particles starting in the outer half of the gap over that of the inner half "
        "(outer_inner_median: the same with medians); p90_p50: 90th percentile over median of "
        "the strain (robust spread); max_over_mean: the largest particle's strain over the mean "
        "(a few outliers dominate mean, cv and top10 when it is large); "
        "spearman: rank correlation of a particle's parameter factor (its k_maxwell over the "
        "uniform one) and its strain relative to the mean of its starting radial quarter; "
        "dt: the run's step (s; a field with stiffer particles needs a smaller one, records at "
        "the same times); pressure_p99: per-record p99 of the "
        "particle pressure (Pa), mean over the second half; mean_torque: drive torque (N m), "
        "second half\n"
        f"- load average at the end {machine.loadavg()}\n\n"
    )
    keys = [
        "median_strain",
        "p90_p50_strain",
        "outer_inner_median",
        "mean_strain",
        "max_over_mean_strain",
        "cv_strain",
        "top10_share",
        "outer_inner_strain",
        "spearman_factor_strain",
        "lacey_end",
        "mean_torque",
        "pressure_p99",
        "dt",
        "wall_s",
    ]
    md.append("| quantity | " + " | ".join(results) + " |\n|---|" + "---|" * len(results) + "\n")
    for k in keys:
        md.append(f"| {k} | " + " | ".join(f"{r[k]:.4g}" for r in results.values()) + " |\n")
    md.append(
        "\nPer-particle strains and factors: `pin_machine_localisation_strain"
        f"{args.suffix}.csv` (columns _0, _1, _2 in the order of the table).\n"
        "\nMedian accumulated strain by starting radius r0 (m):\n\n| r0 | "
        + " | ".join(results)
        + " |\n|---|"
        + "---|" * len(results)
        + "\n"
    )
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        cells = []
        for r in results.values():
            sel = (r0 >= a) & (r0 < b)
            cells.append(f"{np.median(r['strain'][sel]):.4g}" if sel.any() else "-")
        md.append(f"| {a:.4g}-{b:.4g} | " + " | ".join(cells) + " |\n")
    write_text(RESULTS / f"pin_machine_localisation{args.suffix}.md", "".join(md))
    per = [{"particle": i, "r0_m": float(r0[i])} for i in range(n)]
    for j, r in enumerate(results.values()):
        for i in range(n):
            per[i][f"factor_{j}"] = float(r["fac"][i])
            per[i][f"strain_{j}"] = float(r["strain"][i])
    write_csv(RESULTS / f"pin_machine_localisation_strain{args.suffix}.csv", per)
    _plot_localise(results, geo, base, RESULTS / f"pin_machine_localisation{args.suffix}.png")


def _draw_machine(ax, geo: dict, walls, state, scale: float = 1e3) -> None:
    """Shaft, barrel and pins (at the angle of ``state``) in axis coordinates, mm."""
    import matplotlib.pyplot as plt

    c = geo["center"]
    for rr in (geo["r_shaft"], geo["r_barrel"]):
        ax.add_patch(plt.Circle((0, 0), rr * scale, fill=False, color="k", lw=0.8))
    for i, w in enumerate(walls):
        if isinstance(w, wl.Pin):
            a, b = (np.asarray(e) for e in wl.pin_segment(w, state, i))
            for t in np.linspace(0.0, 1.0, 8):
                q = (a + t * (b - a))[:2] - c[:2]
                ax.add_patch(plt.Circle(q * scale, w.radius * scale, color="0.6", lw=0))


def _plot_localise(results: dict, geo: dict, setup, path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.collections import PatchCollection
        from matplotlib.colors import Normalize
    except ImportError:
        print("matplotlib not installed (extra 'plot'): no PNG", file=sys.stderr)
        return
    allv = np.concatenate([r["strain"] for r in results.values()])
    norm = Normalize(vmin=0.0, vmax=np.percentile(allv, 99.5))
    fig, ax = plt.subplots(1, len(results), figsize=(5.2 * len(results), 5.4))
    c = geo["center"]
    rad = np.asarray(setup.sim.scene.radius)
    r_mid = 0.5 * (geo["r_shaft"] + geo["r_barrel"])
    for a, (name, r) in zip(ax, results.items(), strict=True):
        pos = (r["pos"][:, :2] - c[:2]) * 1e3
        discs = [plt.Circle(p, q * 1e3) for p, q in zip(pos, rad, strict=True)]
        pc = PatchCollection(discs, cmap="viridis", norm=norm)
        pc.set_array(np.maximum(r["strain"], norm.vmin))
        a.add_collection(pc)
        _draw_machine(a, geo, setup.sim.scene.walls, r["walls"])
        a.add_patch(
            plt.Circle((0, 0), r_mid * 1e3, fill=False, color="w", lw=0.8, ls="--", zorder=3)
        )
        lim = geo["r_barrel"] * 1e3 * 1.05
        a.set(xlim=(-lim, lim), ylim=(-lim, lim), aspect="equal", xlabel="x, mm", ylabel="y, mm")
        a.set_title(
            f"{name}\nmedian strain {r['median_strain']:.3g}, p90/p50 {r['p90_p50_strain']:.2f}"
            f"\nouter/inner (medians) {r['outer_inner_median']:.2f}",
            fontsize=10,
        )
    fig.colorbar(pc, ax=ax, label="accumulated shear strain", shrink=0.85)
    with atomic_path(path, ".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------- CLI


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("study", choices=("compare", "gradient", "horizon", "localise"))
    ap.add_argument("--config", default=str(DEFAULT_CONFIG))
    ap.add_argument("--set", action="append", default=[], help="config override key=value")
    ap.add_argument("--steps", type=int, default=0, help="gradient: rollout steps (0: config)")
    ap.add_argument("--window", type=float, default=0.5, help="gradient: window start / end")
    ap.add_argument("--spread", type=float, default=0.5, help="localise: log-normal sigma")
    ap.add_argument("--zone-factor", type=float, default=0.3, help="localise: outer-zone factor")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--zeta", type=float, default=0.2, help="compare: linear damping ratio")
    ap.add_argument("--start", type=float, default=0.15, help="horizon: start time, s")
    ap.add_argument("--horizons", type=int, nargs="+", default=[1, 2, 4, 8], help="records")
    ap.add_argument("--fd-steps", type=float, nargs="+", default=[1e-2, 1e-6])
    ap.add_argument("--suffix", default="", help="results file name suffix")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    studies = {
        "compare": study_compare,
        "gradient": study_gradient,
        "horizon": study_horizon,
        "localise": study_localise,
    }
    studies[args.study](args)


if __name__ == "__main__":
    main()
