"""Config schema shared by every scene, and the pieces that turn it into Scene + Material."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from dem_jax import creep
from dem_jax.capacity import GROWTH, CapacityError
from dem_jax.config import ConfigError, Field, Optional
from dem_jax.load_history import normalized
from dem_jax.simulate import Material, Scene, Simulation, System, make_simulation

INTEGRATORS = ("explicit", "quasistatic")
CREEP_KEYS = ("k_maxwell", "c_maxwell", "k_kelvin", "c_kelvin")
LINEAR_KEYS = ("k", "c")


def _law_schema():
    return {
        "k_maxwell": Field(float, None, positive=True, doc="Maxwell spring, N/m"),
        "c_maxwell": Field(float, None, positive=True, doc="Maxwell dashpot, N s/m"),
        "k_kelvin": Field("floats", None, positive=True, doc="Kelvin springs, N/m"),
        "c_kelvin": Field("floats", None, positive=True, doc="Kelvin dashpots, N s/m"),
        "k": Field(float, None, positive=True, doc="linear spring, N/m (scheme = 'linear')"),
        "c": Field(float, None, positive=True, doc="linear dashpot, N s/m (scheme = 'linear')"),
    }


def base_schema() -> dict:
    """Tables every scene has; scenes add their own."""
    return {
        "scene": {
            "kind": Field(str, doc="scene kind"),
            "dim": Field(int, 3, choices=None),
            "seed": Field(int, 0, nonneg=True),
            "description": Field(str, ""),
            "gravity": Field("floats", None, doc="m/s^2, one entry per axis (absent: none)"),
        },
        "particles": {
            "radius": Field(float, 1e-3, positive=True, doc="m"),
            "density": Field(float, 1000.0, positive=True, doc="kg/m^3"),
            "thickness": Field(float, 0.0, nonneg=True, doc="2D only: disc thickness, m (0: 2R)"),
        },
        "time": {
            "dt": Field(float, positive=True, doc="time step, s"),
            "duration": Field(
                float, 0.0, nonneg=True, doc="s (0: use steps); at least one record_every x dt"
            ),
            "steps": Field(int, 0, nonneg=True),
            "record_every": Field(int, 100, positive=True),
            "mass_scaling": Field(float, 1.0, positive=True),
            "damping": Field(float, 0.0, nonneg=True, doc="background drag rate, 1/s (0: none)"),
            "allow_unstable_dt": Field(bool, False),
            "integrator": Field(
                str,
                "explicit",
                choices=INTEGRATORS,
                doc="explicit (velocity Verlet) or quasistatic (equilibrium per step)",
            ),
            "dt_growth": Field(
                float, 1.0, positive=True, doc="quasistatic: dt factor per step (>= 1)"
            ),
            "dt_max": Field(float, 0.0, nonneg=True, doc="quasistatic: largest dt, s (0: none)"),
            "tolerance": Field(
                float, 1e-6, positive=True, doc="quasistatic: force residual / applied load"
            ),
            "max_newton": Field(int, 20, positive=True, doc="quasistatic: Newton iterations"),
            "max_krylov": Field(int, 1000, positive=True, doc="quasistatic: Krylov per solve"),
            "inertia": Field(
                bool, False, doc="quasistatic: backward-Euler inertia m (v' - v) / dt per step"
            ),
        },
        "contact": {
            "scheme": Field(str, "trapezoid", choices=creep.SCHEMES),
            "rotation": Field(bool, True, doc="particle spin (used only with a shear law)"),
            "friction": Field(float, None, nonneg=True, doc="Coulomb coefficient; absent: no cap"),
            "normal": _law_schema(),
            "shear": Optional(_law_schema()),  # absent: a normal-only scene
            "field": Optional(
                {
                    "spread": Field(float, 0.0, nonneg=True, doc="log-normal sigma per particle"),
                    "seed": Field(int, 0, nonneg=True),
                    "params": Field("any", ["k_maxwell", "c_maxwell", "k_kelvin", "c_kelvin"]),
                }
            ),
            "wall": Optional(
                {
                    "normal": Optional(_law_schema()),
                    "shear": Optional(_law_schema()),
                    "friction": Field(float, None, nonneg=True),
                }
            ),
        },
        "neighbors": {
            "capacity": Field(int, 12, positive=True, doc="slots per particle"),
            "skin": Field(float, 0.1, nonneg=True, doc="Verlet skin as a fraction of the radius"),
            "method": Field(str, "cell", choices=("cell", "all_pairs")),
            "cell_capacity": Field(int, 0, nonneg=True, doc="0: sized from the data"),
            "on_overflow": Field(str, "grow", choices=("grow", "error")),
            "pairs": Field(
                str,
                "auto",
                choices=("auto", "full", "half"),
                doc="half: each pair once, the reaction gathered; auto: half on explicit scenes",
            ),
            "reorder": Field(
                "auto_bool",
                "auto",
                doc="renumber particles in cell order once per record (ids stay stable): "
                'true, false or "auto" (on for flowing explicit scenes)',
            ),
        },
        "output": {
            "chunk_records": Field(int, 100, positive=True),
            "frames": Field(bool, True, doc="write positions/velocities every record"),
        },
        "numerics": {
            "compensated": Field(
                "auto_bool",
                "auto",
                doc='double-float positions: true, false or "auto" (on in float32 only)',
            ),
        },
    }


def compensated_for(setting, dtype=None) -> bool:
    """Resolve ``numerics.compensated`` for a run computing in ``dtype``: True / False as given;
    ``"auto"``: on when the working dtype is float32 (off in float64, where the step is exactly
    the uncompensated one). ``dtype`` None or a requested dtype is canonicalised as JAX will
    (float64 asked with x64 off is float32), so the option follows ``dem-jax run --dtype``.
    The config value is validated by its Field (kind ``"auto_bool"``)."""
    if isinstance(setting, bool):
        return setting
    import jax

    work = jax.dtypes.canonicalize_dtype(np.float64 if dtype is None else dtype)
    return bool(np.dtype(work) == np.float32)


def law_from_cfg(tab: dict, scheme: str, where: str):
    """CreepParams / LinearParams from a ``[contact.*]`` table, naming missing or stray keys."""
    want, other = (LINEAR_KEYS, CREEP_KEYS) if scheme == "linear" else (CREEP_KEYS, LINEAR_KEYS)
    stray = [k for k in other if tab.get(k) is not None]
    if stray:
        raise ConfigError(
            f"{where}.{stray[0]} does not apply to scheme {scheme!r}; that scheme takes "
            f"{', '.join(where + '.' + k for k in want)}"
        )
    missing = [k for k in want if tab.get(k) is None]
    if missing:
        raise ConfigError(f"missing config key {where}.{missing[0]} (scheme {scheme!r})")
    if scheme == "linear":
        return creep.LinearParams(k=tab["k"], c=tab["c"])
    if len(tab["k_kelvin"]) != len(tab["c_kelvin"]):
        raise ConfigError(
            f"{where}.k_kelvin has {len(tab['k_kelvin'])} entries but {where}.c_kelvin has "
            f"{len(tab['c_kelvin'])}; give one (k, c) pair per Kelvin unit"
        )
    return creep.CreepParams(
        k_maxwell=tab["k_maxwell"],
        c_maxwell=tab["c_maxwell"],
        k_kelvin=list(tab["k_kelvin"]),
        c_kelvin=list(tab["c_kelvin"]),
    )


def material_from_cfg(cfg: dict, walls: bool) -> Material:
    """The contact parameters of a resolved config. A scene has shear contacts when it has a
    ``[contact.shear]`` table; wall laws default to the particle laws."""
    c = cfg["contact"]
    scheme = c["scheme"]
    normal = law_from_cfg(c["normal"], scheme, "contact.normal")
    shear = None if c["shear"] is None else law_from_cfg(c["shear"], scheme, "contact.shear")
    mat = Material(normal=normal, shear=shear, mu=c["friction"])
    if walls:
        w = c["wall"] or {"normal": None, "shear": None, "friction": None}
        wn = (
            normal
            if w["normal"] is None
            else law_from_cfg(w["normal"], scheme, "contact.wall.normal")
        )
        ws = None
        if shear is not None:
            ws = (
                shear
                if w["shear"] is None
                else law_from_cfg(w["shear"], scheme, "contact.wall.shear")
            )
        wmu = w["friction"] if w["friction"] is not None else c["friction"]
        mat = mat._replace(wall_normal=wn, wall_shear=ws, wall_mu=wmu)
    return mat


def apply_field(material: Material, cfg: dict, n: int) -> tuple[Material, bool]:
    """Per-particle parameter field from ``[contact.field]`` (absent: uniform contacts).

    Each listed parameter of the normal and shear laws gets, per particle i, the value
    ``value * exp(spread * z_i)`` with z_i standard normal (numpy default_rng(seed)); each
    Kelvin unit its own draw. Contacts mix the two particles' values by the harmonic mean
    (:class:`dem_jax.simulate.Material`). Returns (material, heterogeneous).
    """
    f = cfg["contact"]["field"]
    if f is None:
        return material, False
    allowed = LINEAR_KEYS if cfg["contact"]["scheme"] == "linear" else CREEP_KEYS
    keys = f["params"]
    if not isinstance(keys, list) or not keys or any(k not in allowed for k in keys):
        raise ConfigError(
            f"contact.field.params must be a list drawn from {list(allowed)}, got {keys!r}"
        )
    rng = np.random.default_rng(f["seed"])

    def spread(p):
        if p is None:
            return None
        out = {}
        for name in allowed:
            v = np.asarray(getattr(p, name), float)
            full = np.broadcast_to(v, (n,) + v.shape).copy()
            if name in keys:
                full *= np.exp(f["spread"] * rng.standard_normal(full.shape))
            out[name] = full
        return type(p)(**out)

    return material._replace(normal=spread(material.normal), shear=spread(material.shear)), True


class Bodies(NamedTuple):
    radius: np.ndarray
    mass: np.ndarray
    inertia: np.ndarray
    thickness: float  # 2D disc thickness (m); nan in 3D


def bodies(radius: np.ndarray, cfg: dict) -> Bodies:
    """Masses (scaled by time.mass_scaling) and moments of inertia of spheres / discs.

    3D: m = rho 4/3 pi R^3, I = 2/5 m R^2. 2D: discs of thickness t (particles.thickness, 0
    meaning 2 R_mean), m = rho pi R^2 t, I = 1/2 m R^2; stresses in 2D are force / (length t).
    """
    dim = cfg["scene"]["dim"]
    rho = cfg["particles"]["density"] * cfg["time"]["mass_scaling"]
    if dim == 3:
        m = rho * 4.0 / 3.0 * math.pi * radius**3
        return Bodies(radius, m, 0.4 * m * radius**2, float("nan"))
    t = cfg["particles"]["thickness"] or 2.0 * float(np.mean(radius))
    m = rho * math.pi * radius**2 * t
    return Bodies(radius, m, 0.5 * m * radius**2, t)


def check_dim(cfg: dict) -> int:
    d = cfg["scene"]["dim"]
    if d not in (2, 3):
        raise ConfigError(f"scene.dim must be 2 or 3, got {d}")
    g = cfg["scene"]["gravity"]
    if g is not None and len(g) != d:
        raise ConfigError(f"scene.gravity needs {d} entries for scene.dim = {d}, got {g}")
    return d


def gravity(cfg: dict) -> tuple | None:
    """scene.gravity as a tuple (None: no gravity, nothing compiled for it)."""
    g = cfg["scene"]["gravity"]
    return None if g is None else tuple(float(x) for x in g)


def check_duration(cfg: dict) -> None:
    """Refuse a ``time.duration`` (used when time.steps = 0) shorter than one record interval
    (time.record_every x time.dt): the run would silently be that interval long."""
    t = cfg["time"]
    if t["steps"] or not t["duration"]:
        return
    interval = t["record_every"] * t["dt"]
    if t["duration"] < interval * (1.0 - 1e-9):  # a duration of exactly one record is fine
        raise ConfigError(
            f"time.duration = {t['duration']:g} s is shorter than one record interval, "
            f"time.record_every = {t['record_every']} steps x time.dt = {t['dt']:g} s = "
            f"{interval:g} s (the run would last {interval:g} s); lower time.record_every "
            f"(at most {max(1, math.floor(t['duration'] / t['dt']))}) or raise time.duration"
        )


def n_steps(cfg: dict) -> int:
    """time.steps, or the steps to cover time.duration (time.duration / time.dt; on a growing
    quasi-static grid :func:`dem_jax.quasistatic.steps_to_cover`), rounded up to a multiple of
    time.record_every."""
    t = cfg["time"]
    k = t["record_every"]
    check_duration(cfg)
    if t["integrator"] == "quasistatic" and t["dt_growth"] < 1.0:
        raise ConfigError(f"time.dt_growth must be >= 1, got {t['dt_growth']}")
    if t["integrator"] == "quasistatic" and t["dt_growth"] > 1.0 and not t["steps"]:
        from dem_jax.quasistatic import steps_to_cover

        steps = steps_to_cover(t["duration"], t["dt"], t["dt_growth"], t["dt_max"] or math.inf)
    else:
        steps = t["steps"] or math.ceil(t["duration"] / t["dt"])
    if steps <= 0:
        raise ConfigError("set time.duration (s) or time.steps")
    return int(math.ceil(steps / k) * k)


def scene_from_cfg(
    cfg,
    dim,
    box,
    periodic,
    b,
    walls,
    material,
    heterogeneous=False,
    dtype=None,
    history=None,
    half_list_ok=True,
    flowing=False,
) -> Scene:
    """The static :class:`Scene` of a resolved config: features from the material (shear,
    friction), neighbour settings, time step, damping, gravity, the load ramp, and the
    compensated positions for a run computing in ``dtype`` (:func:`compensated_for`).

    ``history``: the scene's :class:`dem_jax.load_history.LoadHistory` (Pa), its platens' loads
    set at its reference stress. The ``load.stress`` shorthand keeps the smoothstep ``load_ramp`` of
    the step as it was; any other history is handed to the walls normalized.

    ``half_list_ok``: the scene's measures take a half list. ``neighbors.pairs = "auto"`` is
    then half on the explicit integrator; full on the quasi-static one, where the half list
    measured slower (the default DEM fit, warm: 53.0 s against 50.3 s, two runs each:
    benchmarks/results/half_list.md).

    ``flowing``: the scene mixes its particles (the pin machine), so ``neighbors.reorder =
    "auto"`` may renumber them (:func:`reorder_for`)."""
    nb = cfg["neighbors"]
    explicit = cfg["time"]["integrator"] == "explicit"
    half = nb["pairs"] == "half" or (nb["pairs"] == "auto" and half_list_ok and explicit)
    shear = material.shear is not None
    return Scene(
        dim=dim,
        box=tuple(float(x) for x in box),
        periodic=tuple(periodic),
        radius=b.radius,
        mass=b.mass,
        inertia=b.inertia,
        dt=cfg["time"]["dt"],
        scheme=cfg["contact"]["scheme"],
        rotation=bool(cfg["contact"]["rotation"] and shear),
        shear=shear,
        friction=shear and material.mu is not None,
        wall_friction=shear and bool(walls) and material.wall_mu is not None,
        walls=walls,
        load_ramp=cfg.get("load", {}).get("ramp", 0.0),
        load_history=None if history is None or history.shorthand else normalized(history),
        capacity=nb["capacity"],
        skin=nb["skin"] * float(np.mean(b.radius)),
        neighbor_method=nb["method"],
        cell_capacity=nb["cell_capacity"] or None,
        half_list=half,
        reorder=reorder_for(cfg, flowing),
        damping=cfg["time"]["damping"],
        gravity=gravity(cfg),
        heterogeneous=heterogeneous,
        compensated=compensated_for(cfg["numerics"]["compensated"], dtype),
        **integrator_from_cfg(cfg),
    )


def reorder_for(cfg: dict, flowing: bool) -> bool:
    """``neighbors.reorder`` resolved: true / false as given; ``"auto"``: on for a ``flowing``
    scene on the explicit integrator with the cell search. A creep sample strains by ~1e-3 and
    keeps the cell order its packing was generated in (:func:`dem_jax.space.spatial_order`)."""
    nb = cfg["neighbors"]
    if isinstance(nb["reorder"], bool):
        return nb["reorder"]
    return flowing and cfg["time"]["integrator"] == "explicit" and nb["method"] == "cell"


def init_system(
    scene: Scene, material: Material, pos, vel, on_overflow: str
) -> tuple[Simulation, System]:
    """``make_simulation(scene)`` and its initial System at ``pos``, ``vel`` (m, m/s), with
    ``neighbors.on_overflow`` applied at allocation by the drivers' policy
    (:data:`dem_jax.capacity.GROWTH`, with the exact counts of the allocation): ``"grow"``
    raises neighbors.capacity to the largest partner count + 2 (and neighbors.cell_capacity
    when a cell strip is full) and allocates again; ``"error"`` raises a
    :class:`~dem_jax.capacity.CapacityError` (a ConfigError) saying what to set. A capacity
    that suffices is kept as given. Every scene builds its system here; run
    :func:`dem_jax.simulate.check_dt` on the returned ``sim.scene`` (the stable-step bound
    counts the capacity's slots)."""
    grown = 0
    while True:
        sim = make_simulation(scene)
        try:
            return sim, sim.init(pos, vel, material)
        except CapacityError as e:
            over = e.overflow
        cap, ccap = GROWTH.next(over, grown, on_overflow, "at t = 0", exact=True)
        scene = scene.replace(capacity=cap, cell_capacity=ccap or scene.cell_capacity)
        grown += 1


def require_explicit(cfg: dict, why: str) -> None:
    """Refuse ``time.integrator = "quasistatic"`` in a scene whose physics needs inertia."""
    if cfg["time"]["integrator"] != "explicit":
        raise ConfigError(
            f"time.integrator = {cfg['time']['integrator']!r} is not supported by scene "
            f"{cfg['scene']['kind']!r} ({why}); use time.integrator = 'explicit'"
        )


def integrator_from_cfg(cfg: dict) -> dict:
    """The :class:`Scene` fields of ``[time]``'s integrator keys; the explicit integrator sets
    none (its Scene, and so its compiled program, is the one of a config without the keys)."""
    t = cfg["time"]
    if t["integrator"] == "explicit":
        return {}
    if t["dt_max"] and t["dt_max"] < t["dt"]:
        raise ConfigError(f"time.dt_max = {t['dt_max']} s is below time.dt = {t['dt']} s")
    return {
        "integrator": t["integrator"],
        "dt_growth": float(t["dt_growth"]),
        "dt_max": float(t["dt_max"]) if t["dt_max"] else math.inf,
        "tolerance": float(t["tolerance"]),
        "max_newton": int(t["max_newton"]),
        "max_krylov": int(t["max_krylov"]),
        "qs_inertia": bool(t["inertia"]),
    }


# --------------------------------------------------------------------------- fit files, zones


def laws_from_fit(path: str, key: str = "contact.from_fit") -> dict:
    """The contact laws written by a DEM fit (``dem-jax fit`` with ``mode = "dem"``,
    :func:`fitting.dem_mode.write_dem_h5`): ``{"normal": table, "shear": table or None}``, each
    table a ``[contact.*]``-style dict (k_maxwell, c_maxwell N/m, N s/m; k_kelvin, c_kelvin
    lists). Raises ConfigError naming ``key`` when the file is missing, is not HDF5, is a bulk
    fit, or lacks ``/parameters/normal``."""
    import os

    import h5py

    if not os.path.isfile(path):
        raise ConfigError(f"{key} = {path!r}: no such file (give the HDF5 of a DEM fit)")
    try:
        fh = h5py.File(path, "r")
    except OSError as e:
        raise ConfigError(f"{key} = {path!r} is not an HDF5 file: {e}") from None
    with fh:
        mode = fh.attrs.get("mode", "")
        mode = mode.decode() if isinstance(mode, bytes) else str(mode)
        if mode == "bulk":
            raise ConfigError(
                f"{key} = {path!r} is a bulk fit (mode 'bulk'): it holds the bulk element, not "
                "contact parameters; give the output of a DEM fit (dem-jax fit with mode = 'dem')"
            )
        if "parameters/normal" not in fh:
            raise ConfigError(
                f"{key} = {path!r} has no /parameters/normal group (contact parameters of a DEM "
                "fit); give the output of dem-jax fit with mode = 'dem'"
            )
        out = {}
        for name in ("normal", "shear"):
            g = fh.get(f"parameters/{name}")
            if g is None:
                out[name] = None
                continue
            missing = [k for k in CREEP_KEYS if k not in g]
            if missing:
                raise ConfigError(f"{key} = {path!r}: /parameters/{name} lacks {missing[0]}")
            tab = {k: np.asarray(g[k], float) for k in CREEP_KEYS}
            out[name] = {
                "k_maxwell": float(tab["k_maxwell"]),
                "c_maxwell": float(tab["c_maxwell"]),
                "k_kelvin": [float(x) for x in np.atleast_1d(tab["k_kelvin"])],
                "c_kelvin": [float(x) for x in np.atleast_1d(tab["c_kelvin"])],
                "k": None,
                "c": None,
            }
    return out


def apply_zones(
    material: Material, keys: list, factor: np.ndarray, scheme: str, per_particle: bool
) -> Material:
    """Multiply the parameters ``keys`` of the normal and shear laws, per particle, by
    ``factor`` (P,) (e.g. by radial zone); uniform laws (``per_particle`` False) become
    per-particle fields (mixed per contact by the harmonic mean,
    :class:`dem_jax.simulate.Material`). Wall laws unchanged."""
    allowed = LINEAR_KEYS if scheme == "linear" else CREEP_KEYS
    if not isinstance(keys, list) or not keys or any(k not in allowed for k in keys):
        raise ConfigError(f"contact.zones.params must be a list drawn from {list(allowed)}")
    factor = np.asarray(factor, float)
    n = len(factor)

    def scale(p):
        if p is None:
            return None
        out = {}
        for name in allowed:
            v = np.asarray(getattr(p, name), float)
            full = v.copy() if per_particle else np.broadcast_to(v, (n,) + v.shape).copy()
            if name in keys:
                full *= factor.reshape((n,) + (1,) * (full.ndim - 1))
            out[name] = full
        return type(p)(**out)

    return material._replace(normal=scale(material.normal), shear=scale(material.shear))


def warn_unresolved_creep(plate, every: int, size: float, where: str) -> float:
    """Warn when the positions cannot resolve the creep of a run (float32 creep tests).

    plate: (R,) recorded plate position or displacement, m, in the run's float type; every:
    steps per record; size: the largest coordinate of the scene (e.g. the sample height), m.
    The creep over the second half of the run, per step, is compared with the spacing of
    floating-point numbers at ``size`` (``np.spacing``): a particle's position cannot move by
    less than that in one step, so below ~10 spacings the per-step creep increments are rounded
    and the curve is wrong. Measured (benchmarks/results/tradeoff.md): float32 creep test,
    3e-10 m per step against a 1e-9 m spacing -> 14-15 % error in J(t). Returns the ratio
    (per-step creep / spacing); inf when there is nothing to compare. Scenes call it for
    uncompensated runs only: compensated positions (``numerics.compensated``, on by default in
    float32) carry the sub-spacing increments (docs/stability.md).
    """
    x = np.asarray(plate)
    r = x.shape[0]
    if r < 4 or not np.issubdtype(x.dtype, np.floating):
        return math.inf
    spacing = float(np.spacing(np.asarray(size, x.dtype)))
    per_step = abs(float(x[-1]) - float(x[r // 2])) / ((r - 1 - r // 2) * every)
    ratio = per_step / spacing if spacing > 0 else math.inf
    if ratio < 10.0:
        import warnings

        warnings.warn(
            f"{where}: the creep per step ({per_step:.2g} m) is only {ratio:.2g} x the "
            f"{x.dtype} spacing of positions ({spacing:.2g} m at {size:.3g} m): the creep "
            "increments are rounded and the curve is unreliable; set numerics.compensated = "
            'true (or "auto"), run in float64 (--dtype float64) or use a larger time step',
            stacklevel=2,
        )
    return ratio
