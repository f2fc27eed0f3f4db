"""``creep_test``: the parallel-plate creep test on a random dense packing (2D and 3D).

The sample is a packing made by :func:`dem_jax.packing.make_packing` (seeded, deterministic),
periodic along the lateral axes, between a fixed bottom plate (z = 0) and a top plate (z = H0).
A constant stress is applied to the top plate from t = 0, reaching its target over a smoothstep
ramp of ``load.ramp`` s (:func:`dem_jax.load_history.ramp_factor`), and the creep curve is recorded;
or the stress follows a load history (``load.history``, ``load.unload_at`` for creep then
recovery: :mod:`dem_jax.load_history`; in compression the platen cannot pull, a negative stress is a
config error).
Two modes (``load.mode``):

* ``"shear"`` (simple shear between parallel plates, the Shama–Sherman viscoelastometer): the
  top plate is load-controlled along x with the shear stress tau = ``load.stress`` while its
  normal position (and its other lateral component) is held. Shear strain
  gamma(t) = (x(t) - x(0)) / H0; creep compliance J(t) = gamma(t) / tau. Wall contacts carry
  the shear through their shear law with no Coulomb cap (``contact.wall.friction`` absent), so
  the plates grip the particles they touch.
* ``"compression"`` (uniaxial): the top platen is load-controlled along z with the compressive
  stress sigma = ``load.stress`` (its lateral velocity held at zero), the lateral axes are
  periodic. Strain eps(t) = (H0 - H(t)) / H0 (H the plate gap); D(t) = eps(t) / sigma.

``load.strain = "interior"`` (default ``"plates"``): the strain is instead the central slab's
least-squares displacement gradient (:func:`interior_weights`: particles one mean diameter or
more from both plates, rattlers left out; compression -du_z/dz, shear du_x/dz), the strain of a
thick sample without the plates' boundary layers (docs/fitting.md: in the PEG scene those add
14-20 % to the plates' compliance at 250-1000 spheres); ``/creep/plate_strain`` keeps the
plates' strain.

**No stored force at t = 0.** ``packing.overlaps`` chooses how the packing's compression
overlaps are made force-free:

* ``"keep"`` (default): the packing is the relaxed compressed state (overlaps ~
  ``packing.pressure`` d, walls overlapping the particles they touch) and every contact, wall
  contacts included, starts *at rest at its present overlap* (:func:`contacts_at_rest`): its
  overlap at t = 0 is its force-free reference, so the whole contact network exists at t = 0
  and carries no force; the plates grip from the start. This is the per-contact equivalent of
  the uniform shrink, and the response is linear at small strain (tested): in the shipped
  config (400 spheres) 50 -> 100 Pa changes the compression compliance by 0.4%, 25 -> 50 Pa
  the shear compliance by 0.3% (50 -> 100 Pa: 18%, contacts in extension open once the shear
  strain nears the reference overlap / diameter, ~3e-3). The
  reference overlaps are geometry, not load (``/creep/reference_overlap``); what the load adds
  is recorded in ``/creep/max_relative_overlap`` minus it.
* ``"remove"``: radii shrunk, no overlaps (:func:`dem_jax.packing.make_packing`): no contact
  exists at t = 0. In compression the load first closes gaps and builds the contact network (a
  granular packing at zero stress): the response stiffens with the stress (the compliance at
  50 Pa is ~50% above that at 200 Pa in the shipped config). Shear is refused: a plane wall can
  only grip particles it overlaps, so the plate would slide off a stress-free sample.

Stress: force on the plate / area, the area being the product of the lateral sides (3D) or the
lateral side times the disc thickness (2D, ``particles.thickness``, 0 meaning the mean
diameter; see :func:`dem_jax.scenes.common.bodies`).

Records (``/frames``) and derived outputs (``/creep``): ``time`` s; ``strain`` (``load.strain``);
``plate_strain`` (the plates'); ``stress`` (the
applied stress, Pa, ramp included: the load history); ``compliance`` (strain / target stress,
1/Pa; under a history strain / stress where the stress is held and non-zero, NaN elsewhere);
``measured_stress`` (the particles' force on the top plate along the load / area, Pa; equals
``stress`` once the inertial transient has passed); ``normal_stress`` (Pa, the particles' normal
push on the top plate; in shear it measures the dilatancy at a held gap);
``kinetic_to_elastic`` (kinetic energy of the particles and the plate over the elastic energy
stored in the contacts: small for a quasi-static run, the check on the mass scaling and the
ramp); ``max_relative_overlap`` (largest particle overlap / mean radius); ``mode``
(``b"shear"`` / ``b"compression"``); the scalars ``height`` (H0, m), ``area`` (m^2),
``packing_fraction`` and ``reference_overlap``.

:func:`make_runner` turns a :class:`Setup` into ``run(material) -> /creep dict``, compiled once
per setup (the material is an array leaf: new parameters do not recompile).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dem_jax import load_history as ld
from dem_jax import packing as pk
from dem_jax import quasistatic
from dem_jax.capacity import CapacityError, Overflow
from dem_jax.config import ConfigError, Field
from dem_jax.geometry import pair_geometry, slot_partners, wall_geometry
from dem_jax.neighbors import slot_sum
from dem_jax.rollout import make_rollout
from dem_jax.scenes.common import (
    base_schema,
    bodies,
    check_dim,
    init_system,
    material_from_cfg,
    n_steps,
    scene_from_cfg,
    warn_unresolved_creep,
)
from dem_jax.scenes.setup import Setup
from dem_jax.simulate import (
    Scene,
    System,
    check_dt,
    check_material,
    energies,
    positions,
)
from dem_jax.space import displacement_fn
from dem_jax.walls import PlaneWall

MODES = ("compression", "shear")
STRAINS = ("plates", "interior")
# load.strain = "interior": the fewest particles in the central slab that define its strain
MIN_INTERIOR = 8
# default packing pressures (relative overlaps): the 2D packing, nearer isostatic, needs a
# larger reference overlap for a linear shear response (25 -> 50 Pa: 2% at 5e-3, 8% at 3e-3)
PRESSURE = {2: 5e-3, 3: 3e-3}


def schema() -> dict:
    s = base_schema()
    s["particles"]["polydispersity"] = Field(
        float, 0.2, nonneg=True, doc="relative radius spread (r_max - r_min) / r, uniform"
    )
    s["packing"] = {
        "n_particles": Field(int, 400, positive=True),
        "seed": Field(int, 0, nonneg=True, doc="seed of the random insertion"),
        "aspect": Field(float, 1.0, positive=True, doc="plate gap / lateral side, about"),
        "insert_fraction": Field(
            float, 0.0, nonneg=True, doc="solid fraction of the insertion (0: 0.30 3D, 0.45 2D)"
        ),
        "pressure": Field(
            float,
            0.0,
            nonneg=True,
            doc="compression load P d^(dim-2)/k, a relative overlap (0: 3e-3 in 3D, 5e-3 in 2D)",
        ),
        "final_pressure": Field(
            float, 1e-5, positive=True, doc="overlaps = 'remove': unloaded to this pressure"
        ),
        "overlaps": Field(
            str, "keep", choices=("keep", "remove"), doc="force-free reference: see the module"
        ),
        "max_steps": Field(int, 60000, positive=True, doc="cap on the packing's engine steps"),
        "equilibrium": Field(
            bool, False, doc="hold at the pressure until static (else until calm: see packing)"
        ),
    }
    s["load"] = {
        "mode": Field(str, "shear", choices=MODES),
        **ld.schema("applied stress, Pa (shear or compressive)", 0.05),
        "platen_mass": Field(float, 0.0, nonneg=True, doc="kg (0: the mass of one layer)"),
        "strain": Field(
            str,
            "plates",
            choices=STRAINS,
            doc="plates: from the plate gap; interior: the central slab's displacement gradient",
        ),
    }
    return s


def packing_from_cfg(cfg: dict) -> pk.Packing:
    """The packing of a resolved config (cached per process, and on disk where the persistent
    cache is on: :func:`dem_jax.packing.make_packing`). Always made in float64
    (``jax.enable_x64`` around the packing only), whatever the run's dtype, so that a float32
    run creeps the same sample as a float64 one (made in float32, the random compression ends
    in another packing: 15 % stiffer in the trade study, benchmarks/results/
    compensated_positions.md)."""
    p = cfg["packing"]
    try:
        with jax.enable_x64(True):
            return pk.make_packing(
                dim=cfg["scene"]["dim"],
                n_particles=p["n_particles"],
                radius=cfg["particles"]["radius"],
                polydispersity=cfg["particles"]["polydispersity"],
                seed=p["seed"],
                aspect=p["aspect"],
                insert_fraction=p["insert_fraction"] or None,
                pressure=p["pressure"] or PRESSURE[cfg["scene"]["dim"]],
                final_pressure=p["final_pressure"],
                overlaps=p["overlaps"],
                max_steps=p["max_steps"],
                equilibrium=p["equilibrium"],
            )
    except ValueError as e:
        raise ConfigError(f"packing: {e}") from None


def contacts_at_rest(sim, material, system: System) -> System:
    """Every contact of ``system`` (particle and wall) at rest at its present overlap.

    The engine starts a contact that exists at t = 0 from a zero previous overlap, so its first
    step would load it by the whole overlap. Here the previous overlap (``ContactState.delta``)
    of every contact is set to its present one, all other history staying zero (no force, no
    Kelvin displacement, no shear history): the first step sees du = 0, the overlap at t = 0 is
    the contact's force-free reference. The overlaps are those the step computes, from the same
    functions (:func:`dem_jax.geometry.pair_geometry` and :func:`~dem_jax.geometry.
    wall_geometry`, in the system's dtype and the contacts' slot-major layout).
    """
    del material  # the geometry does not depend on it
    scene = sim.scene
    rad = system.particles.radius
    pos_t = system.pos.T
    lo_t = None if system.pos_lo is None else system.pos_lo.T
    j, valid = slot_partners(system.nbrs.idx, scene.n)
    g = pair_geometry(pos_t, j, valid, rad, scene.box, scene.periodic, lo_t=lo_t)
    delta = jnp.where(g.active, g.overlap, 0.0)
    out = system._replace(contacts=system.contacts._replace(delta=delta))
    if scene.walls:
        vel_t = system.vel.T
        ov = wall_geometry(scene.walls, system.walls, pos_t, vel_t, rad, lo_t=lo_t).overlap
        wall_delta = jnp.where(ov > 0, ov, 0.0)
        out = out._replace(wall_contacts=system.wall_contacts._replace(delta=wall_delta))
    return out


def build(cfg: dict, dtype=np.float64, packing: pk.Packing | None = None) -> Setup:
    """The creep test of a resolved config. ``packing``: a packing to use instead of making the
    config's (:func:`packing_from_cfg`, made in float64 whatever ``dtype``), e.g. one made
    elsewhere or edited."""
    dim = check_dim(cfg)
    load = cfg["load"]
    mode = load["mode"]
    history = ld.from_cfg(load, can_pull=mode == "shear")  # a platen cannot pull on spheres
    sigma = history.reference
    if cfg["contact"]["shear"] is None and mode == "shear":
        raise ConfigError("load.mode = 'shear' needs a [contact.shear] law (the plates grip)")
    if mode == "shear" and cfg["packing"]["overlaps"] == "remove":
        raise ConfigError(
            "load.mode = 'shear' needs packing.overlaps = 'keep': a stress-free packing without "
            "overlaps has no contact with the plates, which could not grip it"
        )
    pack = packing_from_cfg(cfg) if packing is None else packing
    b = bodies(pack.radius, cfg)
    h0 = pack.height
    lateral = pack.box[:-1]
    area = float(np.prod(lateral)) if dim == 3 else float(lateral[0]) * b.thickness
    r_mean = float(np.mean(pack.radius))
    platen_mass = load["platen_mass"] or float(np.sum(b.mass)) * 2.0 * r_mean / h0
    ez, ex = np.eye(dim)[-1], np.eye(dim)[0]
    axis = ez if mode == "compression" else ex
    top = PlaneWall(
        normal=tuple(-ez),
        origin=tuple(h0 * ez),
        controlled=tuple(bool(v) for v in axis),
        load=tuple((-sigma if mode == "compression" else sigma) * area * axis),
        mass=platen_mass,
    )
    walls = (PlaneWall(normal=tuple(ez), origin=(0.0,) * dim), top)
    material = material_from_cfg(cfg, walls=True)
    box = tuple(float(x) for x in lateral) + (float(h0),)
    per = (True,) * (dim - 1) + (False,)
    scene = scene_from_cfg(cfg, dim, box, per, b, walls, material, dtype=dtype, history=history)
    check_material(scene, material)
    pos0 = jnp.asarray(pack.pos, dtype)
    sim, system = init_system(
        scene, material, pos0, jnp.zeros_like(pos0), cfg["neighbors"]["on_overflow"]
    )
    scene = sim.scene  # the capacity the allocation needed
    check_dt(scene, material, cfg["time"]["allow_unstable_dt"])
    if pack.overlaps == "keep":
        system = contacts_at_rest(sim, material, system)
    ref_overlap = float(jnp.max(system.contacts.delta)) / r_mean

    def post(rec):
        if not scene.compensated:  # compensated positions resolve sub-spacing creep
            warn_unresolved_creep(rec["plate_displacement"], every, h0, "creep_test")
        group = creep_group(rec, mode, history, area, h0, pack, ref_overlap)
        return {"creep": {**group, **quasistatic.creep_records(rec, every)}}

    interior = None
    if load["strain"] == "interior":  # rattlers out: particles with no contact at t = 0
        held = None if pack.overlaps == "remove" else held_particles(system)
        interior = (interior_weights(pack, h0, held), pos0)
    measure = make_measure(scene, mode, h0, interior)
    every = cfg["time"]["record_every"]

    def compliance(rec):  # traceable: what fitting.dem differentiates (strain / reference stress)
        return strain_of(rec, h0) / sigma

    return Setup(sim, material, system, n_steps(cfg), every, measure, post, cfg, compliance)


def interior_weights(pack: pk.Packing, h0: float, held=None) -> np.ndarray:
    """(P,) weights c_i, sum c_i = 0, whose sum c_i u_i over the particles' displacements u_i
    along one axis is the least-squares slope du/dz of the particles of the central slab (z0
    at least one mean diameter from both plates; c_i = 0 outside it) at the packing's z0:
    the strain of the sample's interior, free of the plates' boundary layers (``load.strain =
    "interior"``). ``held`` (P,) bool: the particles that take part (default all); the scene
    leaves out the rattlers, whose position no contact sets (measured: one drifted 13x the
    plate displacement in a 3000 s quasi-static creep, moving the slab's slope by 25 %).
    ConfigError when the slab holds fewer than MIN_INTERIOR particles."""
    z0 = np.asarray(pack.pos, float)[:, -1]
    d = 2.0 * float(np.mean(pack.radius))
    inside = (z0 >= d) & (z0 <= h0 - d)
    if held is not None:
        inside &= np.asarray(held, bool)
    if inside.sum() < MIN_INTERIOR:
        raise ConfigError(
            f"load.strain = 'interior': only {int(inside.sum())} particles (with a contact) lie "
            f"one mean diameter or more from both plates (plate gap {h0 / d:.3g} diameters; at "
            f"least {MIN_INTERIOR} needed); raise packing.n_particles or use load.strain = "
            "'plates'"
        )
    zc = np.where(inside, z0 - z0[inside].mean(), 0.0)
    return zc / np.sum(zc**2)


def held_particles(system: System) -> np.ndarray:
    """(P,) bool: the particles with at least one contact (another particle or a wall)."""
    touch = system.contacts.delta > 0
    n = np.asarray(slot_sum(touch.astype(jnp.int32), system.nbrs))
    if system.wall_contacts is not None:
        n = n + np.sum(np.asarray(system.wall_contacts.delta) > 0, axis=0)
    return n > 0


def strain_of(rec, h0: float):
    """The recorded strain (traceable): ``interior_strain`` when the scene measures it
    (``load.strain = "interior"``), else the plate displacement over the gap H0."""
    return rec["interior_strain"] if "interior_strain" in rec else rec["plate_displacement"] / h0


def make_measure(scene: Scene, mode: str, h0: float, interior=None):
    """``measure(material, system)``: time, plate displacement and forces, energies, overlap;
    with ``interior = (weights, pos0)`` (:func:`interior_weights`, the positions at t = 0
    (P, dim) m) also ``interior_strain``: the central slab's displacement gradient from pos0
    (compression: -du_z/dz, positive when compressed, as the plate strain; shear: du_x/dz)."""
    axis = 0 if mode == "shear" else scene.dim - 1
    m_w = scene.walls[1].mass
    offset = displacement_fn(scene.box, scene.periodic)  # lateral axes: minimum image
    sign = 1.0 if mode == "shear" else -1.0

    def measure(mat, s):
        r_mean = jnp.mean(s.particles.radius)
        e = energies(scene, mat, s)
        ke_plate = 0.5 * m_w * jnp.sum(s.walls.velocity[1] ** 2)
        o, lo = s.walls.origin, s.walls.origin_lo
        if mode == "shear":  # the plate starts at x = 0; the particles resist its motion
            disp, force = o[1, 0], -s.wall_force[1, axis]
            if lo is not None:
                disp = disp + lo[1, 0]
        else:  # the particles push the platen up
            # compensated: the high parts' gap from H0 first (exact), then the low parts
            disp = h0 - (o[1, -1] - o[0, -1])
            if lo is not None:
                disp = disp - (lo[1, -1] - lo[0, -1])
            force = s.wall_force[1, axis]
        out = {
            "time": s.time,
            "plate_displacement": disp,
            "plate_force": force,
            "plate_normal_force": s.wall_force[1, -1],
            "kinetic_energy": e["kinetic"] + ke_plate,
            "elastic_energy": e["elastic"],
            "max_overlap": jnp.max(s.contacts.delta) / r_mean,
        }
        if s.solver is not None:
            out.update(quasistatic.measure(s))
        if interior is not None:
            weights, pos0 = interior
            u = offset(jnp.asarray(pos0, s.pos.dtype), positions(s))[:, axis]
            out["interior_strain"] = sign * jnp.sum(jnp.asarray(weights, u.dtype) * u)
        return out

    return measure


def creep_group(rec, mode, history, area, height, pack, ref_overlap) -> dict:
    """The ``/creep`` group from the records (NumPy); ``history``: the applied
    :class:`dem_jax.load_history.LoadHistory` (Pa)."""
    t = np.asarray(rec["time"])
    strain = np.asarray(strain_of(rec, height))
    stress = np.asarray(ld.stress_at(history, t))
    ke, pe = np.asarray(rec["kinetic_energy"]), np.asarray(rec["elastic_energy"])
    ratio = np.divide(ke, pe, out=np.full_like(ke, np.inf), where=pe > 0)
    return {
        "time": t,
        "strain": strain,
        "stress": stress,
        "compliance": ld.compliance(history, t, strain),
        "plate_strain": np.asarray(rec["plate_displacement"]) / height,
        "measured_stress": np.asarray(rec["plate_force"]) / area,
        "normal_stress": np.asarray(rec["plate_normal_force"]) / area,
        "kinetic_to_elastic": ratio,
        "max_relative_overlap": np.asarray(rec["max_overlap"]),
        "mode": np.bytes_(mode),
        "height": np.float64(height),
        "area": np.float64(area),
        "packing_fraction": np.float64(pack.fraction),
        "reference_overlap": np.float64(ref_overlap),
    }


_BLOCKS: dict = {}


def _block(sim, measure, record_every: int):
    """``block(material, system) -> (system, one record)``, jitted once per simulation (kept
    for the last few simulations of the process)."""
    key = id(sim)
    hit = _BLOCKS.get(key)
    if hit is None or hit[0] is not sim or hit[1] is not measure or hit[2] != record_every:
        if len(_BLOCKS) >= 8:
            _BLOCKS.pop(next(iter(_BLOCKS)))
        hit = (sim, measure, record_every, jax.jit(make_rollout(sim, measure, record_every, 1)))
        _BLOCKS[key] = hit
    return hit[3]


def make_runner(setup: Setup):
    """``run(material=None) -> /creep dict`` for ``setup`` (a ``creep_test`` build).

    Runs ``setup.steps`` steps from ``setup.system`` one record at a time through a block
    compiled once per setup, so a new material does not recompile, and applies
    ``setup.post``. Raises :class:`dem_jax.capacity.CapacityError` (a RuntimeError) if the
    neighbour buffer overflowed, naming the key to raise (the block is not re-compiled to
    grow). Not differentiable (a host loop); for gradients use
    :func:`dem_jax.rollout.make_rollout` with ``setup.measure``.
    """
    block = _block(setup.sim, setup.measure, setup.record_every)
    n_rec = setup.steps // setup.record_every

    def run(material=None):
        mat = setup.material if material is None else material
        system, out = setup.system, []
        for _ in range(n_rec):
            system, rec = block(mat, system)
            out.append(rec)
        if bool(system.nbrs.overflow):  # a fixed program: no growth here, the one error
            over = Overflow.of(system.nbrs, setup.sim.scene.capacity)
            raise CapacityError(f"neighbour buffer overflow in the creep run: {over.need()}", over)
        quasistatic.check(system)
        return setup.post(jax.tree_util.tree_map(lambda *x: np.concatenate(x), *out))["creep"]

    return run
