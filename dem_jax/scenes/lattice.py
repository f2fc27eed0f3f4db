"""Simple-cubic (square in 2D) lattice scenes.

``lattice_creep``: columns of spheres between a fixed bottom wall and a top platen carrying a
prescribed stress, periodic sideways, no lateral contacts (lateral gap). Every column is
``n_z + 1`` contacts in series — two wall contacts and ``n_z - 1`` particle contacts — carrying
the column force F_c = sigma A_c (A_c = a^2 in 3D, a t in 2D, a the lateral spacing). For a
quasi-static load history F_c r(t) (r ramps 0 -> 1 over ``load.ramp`` s, a smoothstep), linear
viscoelasticity (Boltzmann superposition) gives the platen displacement

    w(t) = F_c [ (n_z - 1) U_c(t) + 2 U_w(t) ],   U(t) = int_0^t J(t - s) r'(s) ds,

with J the single-contact compliance (:func:`dem_jax.creep.compliance`), so the bulk creep
compliance of the lattice (strain / final stress; strain = w / H0, H0 = 2 R n_z) is

    D(t) = A_c [ (n_z - 1) U_c(t) + 2 U_w(t) ] / H0,

which tends to A_c [ (n_z - 1) J_c(t - t_r/2) + 2 J_w(t - t_r/2) ] / H0 once t >> t_r. It is
stored as ``/creep/analytic_compliance``. The particles' inertia makes the simulated curve
oscillate about it during and shortly after the ramp (the "initial transient").

Any other load history sigma(t) (``load.history``, ``load.unload_at``: :mod:`dem_jax.load_history`)
superposes the same way: the strain is A_c [ (n_z - 1) u_c(t) + 2 u_w(t) ] / H0 with u the
contact response to the force history A_c sigma(t) per unit area
(:func:`dem_jax.creep.history_response`), stored as ``/creep/analytic_strain`` (always) and,
divided by the stress where it is held and non-zero (NaN elsewhere), as
``/creep/analytic_compliance``.

``lattice_bench``: the benchmark scene (n^3 spheres, spacing 0.99 * 2R, periodic, random
initial velocities, normal and shear creep, Coulomb friction).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from dem_jax import creep, quasistatic
from dem_jax import load_history as ld
from dem_jax.config import ConfigError, Field
from dem_jax.scenes.common import (
    apply_field,
    base_schema,
    bodies,
    check_dim,
    init_system,
    material_from_cfg,
    n_steps,
    require_explicit,
    scene_from_cfg,
    warn_unresolved_creep,
)
from dem_jax.scenes.setup import Setup
from dem_jax.simulate import check_dt, check_material, energies
from dem_jax.walls import PlaneWall


def creep_schema() -> dict:
    s = base_schema()
    s["lattice"] = {
        "counts": Field("ints", positive=True, doc="particles per axis, the last is the column"),
        "gap": Field(float, 0.01, positive=True, doc="lateral gap, fraction of the diameter"),
    }
    s["load"] = {
        **ld.schema("applied compressive stress, Pa", 0.02),
        "platen_mass": Field(float, 0.0, nonneg=True, doc="kg (0: the mass of one layer)"),
    }
    return s


def bench_schema() -> dict:
    s = base_schema()
    s["lattice"] = {
        "n": Field(int, 20, positive=True, doc="n x n x n spheres"),
        "spacing": Field(float, 0.99, positive=True, doc="lattice spacing / diameter"),
        "velocity": Field(float, 1e-3, nonneg=True, doc="initial velocity components in +-v, m/s"),
    }
    return s


def analytic_strain(material, n_z, area, height, t, history: ld.LoadHistory):
    """Closed-form strain of the lattice column under ``history`` (Pa), by superposition
    (module docstring; :func:`dem_jax.creep.history_response`). t: (T,) s."""
    args = (history.times, history.stresses, np.asarray(t, float), history.smooth)
    uc = np.asarray(creep.history_response(material.normal, *args))
    uw = np.asarray(creep.history_response(material.wall_normal, *args))
    return area * ((n_z - 1) * uc + 2.0 * uw) / height


def closed_form(material, n_z, area, height, t, history: ld.LoadHistory) -> dict:
    """``/creep/analytic_strain`` and ``/creep/analytic_compliance`` under ``history`` (Pa):
    the compliance is D(t) per target stress for the ``load.stress`` shorthand, otherwise the
    strain / stress where the stress is held and non-zero (NaN elsewhere)."""
    sigma = history.reference
    unit = analytic_strain(material, n_z, area, height, t, ld.normalized(history))
    strain = unit * sigma
    return {
        "analytic_strain": strain,
        "analytic_compliance": unit if history.shorthand else ld.compliance(history, t, strain),
    }


def analytic_compliance(material, n_z, area, height, t, ramp):
    """D(t) of the lattice column under the ``load.stress`` smoothstep of ``ramp`` s, 1/Pa:
    the strain per unit of the target stress (module docstring)."""
    unit = ld.from_cfg({"history": None, "stress": 1.0, "ramp": ramp, "unload_at": None}, False)
    return analytic_strain(material, n_z, area, height, t, unit)


def build_creep(cfg: dict) -> Setup:
    dim = check_dim(cfg)
    counts = cfg["lattice"]["counts"]
    if len(counts) != dim:
        raise ConfigError(f"lattice.counts needs {dim} entries for scene.dim = {dim}, got {counts}")
    r = cfg["particles"]["radius"]
    a = 2.0 * r * (1.0 + cfg["lattice"]["gap"])
    n_z = counts[-1]
    grids = [(np.arange(c) + 0.5) * a for c in counts[:-1]] + [r + 2.0 * r * np.arange(n_z)]
    pos = np.stack([g.ravel() for g in np.meshgrid(*grids, indexing="ij")], axis=-1)
    radius = np.full(len(pos), r)
    b = bodies(radius, cfg)
    height = 2.0 * r * n_z
    lateral = [c * a for c in counts[:-1]]
    box = tuple(lateral) + (height * 1.5 + 4 * r,)
    area_col = a ** (dim - 1) if dim == 3 else a * b.thickness
    area = area_col * int(np.prod(counts[:-1]))
    history = ld.from_cfg(cfg["load"], can_pull=False)  # a platen cannot pull on spheres
    sigma = history.reference
    ez = np.eye(dim)[-1]
    platen_mass = cfg["load"]["platen_mass"] or float(np.sum(b.mass) / n_z)
    walls = (
        PlaneWall(normal=tuple(ez), origin=(0.0,) * dim),
        PlaneWall(
            normal=tuple(-ez),
            origin=tuple(height * ez),
            controlled=tuple(bool(v) for v in ez),
            load=tuple(-sigma * area * ez),
            mass=platen_mass,
        ),
    )
    material, het = apply_field(material_from_cfg(cfg, walls=True), cfg, len(pos))
    per = (True,) * (dim - 1) + (False,)
    scene = scene_from_cfg(cfg, dim, box, per, b, walls, material, het, history=history)
    check_material(scene, material)
    sim, system = init_system(
        scene, material, pos, np.zeros_like(pos), cfg["neighbors"]["on_overflow"]
    )
    scene = sim.scene  # the capacity the allocation needed
    check_dt(scene, material, cfg["time"]["allow_unstable_dt"])

    def measure(mat, s):
        e = energies(scene, mat, s)
        gap = s.walls.origin[1, -1] - s.walls.origin[0, -1]
        if s.walls.origin_lo is not None:  # compensated: the high parts' gap, then the low parts
            gap = gap + (s.walls.origin_lo[1, -1] - s.walls.origin_lo[0, -1])
        out = {
            "time": s.time,
            "height": gap,
            "platen_force": s.wall_force[1, -1],
            "kinetic_energy": e["kinetic"],
            "elastic_energy": e["elastic"],
        }
        if s.solver is not None:
            out.update(quasistatic.measure(s))
        return out

    def post(rec):
        if not scene.compensated:  # compensated positions resolve sub-spacing creep
            every = cfg["time"]["record_every"]
            warn_unresolved_creep(rec["height"], every, height, "lattice_creep")
        t = rec["time"]
        strain = (height - rec["height"]) / height
        return {
            "creep": {
                "time": t,
                "strain": strain,
                "stress": np.asarray(ld.stress_at(history, t)),
                "compliance": ld.compliance(history, t, strain),
                **closed_form(material, n_z, area_col, height, t, history),
                "measured_stress": rec["platen_force"] / area,
                **quasistatic.creep_records(rec, cfg["time"]["record_every"]),
            }
        }

    def compliance(rec):
        return (height - rec["height"]) / height / sigma

    return Setup(
        sim,
        material,
        system,
        n_steps(cfg),
        cfg["time"]["record_every"],
        measure,
        post,
        cfg,
        compliance,
    )


def member_groups(cfg: dict, material, groups: dict) -> dict:
    """The registry's ``member_groups`` hook (:class:`dem_jax.scenes.Kind`): the closed-form
    ``/creep/analytic_strain`` and ``analytic_compliance`` of an ensemble member computed with
    its own contact law and load history (the shared built scene's ``post`` used its own)."""
    if "creep" not in groups:
        return groups
    dim, r = cfg["scene"]["dim"], cfg["particles"]["radius"]
    a = 2.0 * r * (1.0 + cfg["lattice"]["gap"])
    n_z = cfg["lattice"]["counts"][-1]
    thick = cfg["particles"]["thickness"] or 2.0 * r
    area_col = a ** (dim - 1) if dim == 3 else a * thick
    history = ld.from_cfg(cfg["load"], can_pull=False)
    creep = groups["creep"]
    exact = closed_form(material, n_z, area_col, 2.0 * r * n_z, creep["time"], history)
    return {**groups, "creep": {**creep, **exact}}


def build_bench(cfg: dict, dtype=np.float64) -> Setup:
    if cfg["scene"]["dim"] != 3:
        raise ConfigError("lattice_bench is a 3D scene (scene.dim = 3)")
    require_explicit(cfg, "a free lattice moving from random velocities: inertia is its physics")
    n = cfg["lattice"]["n"]
    r = cfg["particles"]["radius"]
    s = cfg["lattice"]["spacing"] * 2.0 * r
    g = (np.arange(n) + 0.5) * s
    pos = np.stack([x.ravel() for x in np.meshgrid(g, g, g, indexing="ij")], axis=-1)
    v0 = cfg["lattice"]["velocity"]
    vel = np.random.default_rng(cfg["scene"]["seed"]).uniform(-v0, v0, size=pos.shape)
    b = bodies(np.full(len(pos), r), cfg)
    material, het = apply_field(material_from_cfg(cfg, walls=False), cfg, len(pos))
    scene = scene_from_cfg(cfg, 3, (n * s,) * 3, (True,) * 3, b, (), material, het, dtype)
    check_material(scene, material)
    on_overflow = cfg["neighbors"]["on_overflow"]
    sim, system = init_system(scene, material, pos.astype(dtype), vel.astype(dtype), on_overflow)
    check_dt(sim.scene, material, cfg["time"]["allow_unstable_dt"])

    sides = 2 if sim.scene.half_list else 1  # a half list holds each pair in one slot

    def measure(mat, st):
        act = st.contacts.delta > 0
        f_n = jnp.where(act, jnp.maximum(st.contacts.normal.f, 0.0), 0.0)
        return {
            "time": st.time,
            "mean_normal_force": jnp.sum(f_n) / jnp.maximum(jnp.sum(act), 1),
            "contacts": sides * jnp.sum(act),
        }

    return Setup(
        sim,
        material,
        system,
        n_steps(cfg),
        cfg["time"]["record_every"],
        measure,
        lambda rec: {},
        cfg,
    )
