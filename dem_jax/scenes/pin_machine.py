"""``pin_machine``: the margarine pin machine (kneading scene of the source paper), 2D and 3D.

Geometry (``[machine]``, SI): a barrel (cylinder of radius ``barrel_radius``, particles
inside) on the z axis, a shaft (``shaft_radius``) on the same axis turning at ``rpm``
revolutions per minute (counter-clockwise about +z; negative: clockwise), reaching it over a
smoothstep ``spinup`` (s, :mod:`dem_jax.walls`). The shaft carries rows of ``rotor_pins``
radial pins (capsules of radius ``pin_radius`` whose axis runs from the shaft surface to
``shaft_radius + rotor_reach - pin_radius``: the tip lies ``rotor_reach`` from the shaft
surface); the barrel carries rows of ``stator_pins`` fixed pins reaching ``stator_reach``
inward, the first of them ``stator_phase`` degrees ahead of the first rotating pin.

* 3D: periodic along z with period ``length``; rotating rows at ``rotor_rows_z``, fixed rows
  at ``stator_rows_z`` (m). Pins are not wrapped across the periodic boundary: each row must
  lie a pin radius + a particle diameter + the skin inside (0, length).
* 2D: the cross-section, discs of thickness ``particles.thickness``; one row of each, in the
  plane (capsules in the plane), so the rotating tips must pass the fixed tips with at least a
  particle diameter of clearance. Forces, torques and stresses are those of the disc slab.

Walls, in this order: the shaft, the rotating pins, the fixed pins, the barrel
(``/machine/rotor_walls`` marks the rotor's). Wall contacts use ``[contact.wall]`` laws (default:
the particle laws) and keep their creep history like particle contacts.

Filling (``[machine] fill_fraction``, ``[filling]``): :func:`dem_jax.filling.fill_annulus` —
free volume, polydisperse radii summing exactly to the fill fraction of it, random sequential
addition of shrunk particles, inflation with overlap relaxation; seeded and deterministic.
Contacts present at t = 0 (overlaps below ``filling.tolerance`` of a radius) start from zero
previous overlap, as the engine does.

Material: ``[contact.normal]`` / ``[contact.shear]`` as in every scene, or ``contact.from_fit
= "fit.h5"`` (the HDF5 of a DEM fit: its ``/parameters/normal`` and, if present,
``/parameters/shear``; then no law keys may be given). ``contact.scheme = "linear"`` takes
``k``, ``c`` laws. Per-particle fields: ``[contact.field]`` (log-normal spread, as in every
scene) and ``[contact.zones]``: radial zones at initial radii ``radii`` (m, increasing, inside
the gap), a factor per zone (``factors``, len(radii) + 1, inner zone first) applied to the
listed ``params`` of the normal and shear laws (after the random field).

Mixing: particles tagged at t = 0 by ``mixing.split``: ``"x"`` (x < axis), ``"y"``,
``"radial"`` (nearer the shaft than mid-gap) or ``"z"`` (3D, z < length / 2); the Lacey index
over ``mixing.n_r`` x ``mixing.n_theta`` (x ``mixing.n_z``) polar cells of the gap.

Records (``/frames``, every ``time.record_every`` steps) and ``/machine`` (:func:`machine_group`,
units there). Shear strain is integrated from the records (sampled, documented there): the
System has no per-particle accumulator. :func:`torque` / :func:`mean_torque` read the drive
torque from records (traceable), :func:`torque_measure` is a lean measure for gradient studies.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from dem_jax import kneading as kn
from dem_jax import walls as wl
from dem_jax.config import ConfigError, Field, Optional
from dem_jax.filling import Annulus, fill_annulus
from dem_jax.geometry import pair_geometry, slot_partners
from dem_jax.scenes.common import (
    apply_field,
    apply_zones,
    base_schema,
    bodies,
    check_dim,
    init_system,
    laws_from_fit,
    material_from_cfg,
    n_steps,
    require_explicit,
    scene_from_cfg,
)
from dem_jax.scenes.setup import Setup
from dem_jax.simulate import Scene, check_dt, check_material, energies

SPLITS = ("x", "y", "radial", "z")
MAX_FILL = 0.9
STATS = ("mean", "p50", "p90", "p99", "max")


def schema() -> dict:
    s = base_schema()
    s["particles"]["polydispersity"] = Field(
        float, 0.2, nonneg=True, doc="relative radius spread (r_max - r_min) / r, uniform"
    )
    s["machine"] = {
        "barrel_radius": Field(float, positive=True, doc="m, inner radius of the barrel"),
        "shaft_radius": Field(float, positive=True, doc="m"),
        "length": Field(float, 0.0, nonneg=True, doc="3D: axial period, m (2D: unused)"),
        "pin_radius": Field(float, positive=True, doc="m, radius of every pin (capsule)"),
        "rotor_pins": Field(int, 4, nonneg=True, doc="rotating pins per row"),
        "rotor_reach": Field(float, positive=True, doc="m, shaft surface to rotating pin tip"),
        "rotor_rows_z": Field("floats", None, nonneg=True, doc="3D: z of each rotating row, m"),
        "stator_pins": Field(int, 4, nonneg=True, doc="fixed pins per row"),
        "stator_reach": Field(float, positive=True, doc="m, barrel wall to fixed pin tip"),
        "stator_rows_z": Field("floats", None, nonneg=True, doc="3D: z of each fixed row, m"),
        "stator_phase": Field(float, 45.0, doc="deg, first fixed pin ahead of the first rotor pin"),
        "rpm": Field(float, doc="shaft speed, rev/min, counter-clockwise about +z"),
        "spinup": Field(float, 0.0, nonneg=True, doc="s, smoothstep ramp of the shaft speed"),
        "fill_fraction": Field(float, positive=True, doc="solid fraction of the free volume"),
    }
    s["filling"] = {
        "seed": Field(int, 0, nonneg=True),
        "rsa_fraction": Field(float, 0.0, nonneg=True, doc="0: 0.3 (2D), 0.2 (3D)"),
        "stages": Field(int, 12, positive=True, doc="inflation steps"),
        "sweeps": Field(int, 400, positive=True, doc="relaxation sweeps per inflation step"),
        "tolerance": Field(float, 1e-3, positive=True, doc="largest overlap left / radius"),
    }
    s["contact"]["from_fit"] = Field(str, "", doc="HDF5 of a DEM fit: its contact laws")
    s["contact"]["zones"] = Optional(
        {
            "radii": Field("floats", positive=True, doc="m, zone boundaries (initial radius)"),
            "factors": Field("floats", positive=True, doc="one per zone, inner first"),
            "params": Field("any", ["k_maxwell", "c_maxwell", "k_kelvin", "c_kelvin"]),
        }
    )
    s["mixing"] = {
        "split": Field(str, "x", choices=SPLITS, doc="how particles are tagged at t = 0"),
        "n_r": Field(int, 3, positive=True),
        "n_theta": Field(int, 12, positive=True),
        "n_z": Field(int, 1, positive=True, doc="3D: axial cells"),
        "min_count": Field(int, 3, positive=True, doc="cells with fewer particles are ignored"),
    }
    s["fields"] = {
        "n_r": Field(int, 6, positive=True, doc="radial bins of the velocity / shear-rate grid"),
        "n_theta": Field(int, 24, positive=True, doc="angular bins"),
    }
    return s


# --------------------------------------------------------------------------- geometry


class Machine:
    """The resolved geometry: walls (shaft, rotor pins, stator pins, barrel), rotor mask (W,),
    axis centre (dim,), box (dim,), periodicity, the annulus to fill, omega (rad/s)."""

    def __init__(self, walls, rotor, center, box, periodic, region, omega, spinup):
        self.walls, self.rotor, self.center = walls, rotor, center
        self.box, self.periodic, self.region = box, periodic, region
        self.omega, self.spinup = omega, spinup


def _err(msg):
    raise ConfigError(msg)


def build_machine(cfg: dict, dim: int) -> Machine:
    """Walls and box of ``[machine]``, with the checks that name the offending key."""
    m = cfg["machine"]
    r = cfg["particles"]["radius"]
    r_max = r * (1.0 + 0.5 * cfg["particles"]["polydispersity"])
    skin = cfg["neighbors"]["skin"] * r
    rb, rs, rp = m["barrel_radius"], m["shaft_radius"], m["pin_radius"]
    gap = rb - rs
    if not rs < rb:
        _err(f"machine.shaft_radius = {rs} m must be < machine.barrel_radius = {rb} m")
    if gap < 4.0 * r_max:
        _err(
            f"the gap machine.barrel_radius - machine.shaft_radius = {gap:.4g} m is narrower than "
            f"two particle diameters (particles.radius = {r} m); widen it"
        )
    for name in ("rotor", "stator"):
        reach = m[f"{name}_reach"]
        if not reach > rp:
            _err(
                f"machine.{name}_reach = {reach} m must exceed machine.pin_radius = {rp} m (the "
                "tip of the capsule pin lies at the reach)"
            )
        if reach > gap - 2.0 * r_max:
            _err(
                f"machine.{name}_reach = {reach} m: the pins are longer than the gap "
                f"({gap:.4g} m) minus a particle diameter ({2 * r_max:.3g} m); shorten them"
            )
    f = m["fill_fraction"]
    if f > MAX_FILL:
        _err(
            f"machine.fill_fraction = {f} is above {MAX_FILL}: no packing of "
            f"{'discs' if dim == 2 else 'spheres'} fills that much (random dense packings: ~0.82 "
            "discs, ~0.64 spheres); lower it"
        )
    if dim == 2 and m["rotor_reach"] + m["stator_reach"] > gap - 2.0 * r_max:
        _err(
            f"in 2D the rotating and fixed pins share the plane: machine.rotor_reach + "
            f"machine.stator_reach = {m['rotor_reach'] + m['stator_reach']:.4g} m must leave a "
            f"particle diameter of the gap {gap:.4g} m free, so the tips pass each other"
        )
    for name, radius in (("rotor", rs), ("stator", rb)):
        n = m[f"{name}_pins"]
        if n > 1 and 2.0 * radius * math.sin(math.pi / n) <= 2.0 * rp:
            _err(f"machine.{name}_pins = {n}: neighbouring pins of a row overlap at their root")
    margin = 2.0 * r_max
    c = [rb + margin, rb + margin]
    omega = 2.0 * math.pi * m["rpm"] / 60.0
    if dim == 3:
        length = m["length"]
        if length < 2.0 * (2.0 * r_max + skin):
            _err(
                f"machine.length = {length} m is too short for a periodic axis: it must be at "
                f"least 2 (2 r_max + skin) = {2 * (2 * r_max + skin):.3g} m"
            )
        rows = {}
        for name in ("rotor", "stator"):
            zs = m[f"{name}_rows_z"]
            if zs is None:
                _err(f"missing config key machine.{name}_rows_z (3D: z of each row of pins, m)")
            lo, hi = rp + 2.0 * r_max + skin, length - (rp + 2.0 * r_max + skin)
            for i, z in enumerate(zs):
                if not lo - 1e-12 <= z <= hi + 1e-12:
                    _err(
                        f"machine.{name}_rows_z[{i}] = {z} m: pins are not wrapped across the "
                        f"periodic ends z = 0 and z = machine.length; place the row within "
                        f"[{lo:.4g}, {hi:.4g}] m"
                    )
            rows[name] = zs
        overlap_radially = rs + m["rotor_reach"] > rb - m["stator_reach"] - 2.0 * r_max
        for i, zr in enumerate(rows["rotor"]):
            for j, zs_ in enumerate(rows["stator"]):
                dz = abs(zr - zs_)
                dz = min(dz, length - dz)
                if overlap_radially and dz < 2.0 * rp + 2.0 * r_max:
                    _err(
                        f"machine.rotor_rows_z[{i}] = {zr} m and machine.stator_rows_z[{j}] = "
                        f"{zs_} m: the rotating pins would hit the fixed ones; separate the rows "
                        f"by at least 2 pin radii + a particle diameter ({2 * rp + 2 * r_max:.3g}"
                        " m)"
                    )
        c.append(0.0)
    else:
        rows = {"rotor": [None], "stator": [None]}
        length = None
    center = tuple(c)

    def point(rho, theta, z):
        xy = [c[0] + rho * math.cos(theta), c[1] + rho * math.sin(theta)]
        return tuple(xy if z is None else xy + [z])

    spinup = m["spinup"]
    walls = [wl.Cylinder(radius=rs, center=center, inside=False, omega=omega, spinup=spinup)]
    phase = math.radians(m["stator_phase"])
    for z in rows["rotor"]:
        for k in range(m["rotor_pins"]):
            th = 2.0 * math.pi * k / m["rotor_pins"]
            a, b = point(rs, th, z), point(rs + m["rotor_reach"] - rp, th, z)
            walls.append(wl.Pin(a=a, b=b, radius=rp, omega=omega, center=center, spinup=spinup))
    n_rotor = len(walls)
    for z in rows["stator"]:
        for k in range(m["stator_pins"]):
            th = phase + 2.0 * math.pi * k / max(m["stator_pins"], 1)
            a, b = point(rb, th, z), point(rb - m["stator_reach"] + rp, th, z)
            walls.append(wl.Pin(a=a, b=b, radius=rp, center=center))
    walls.append(wl.Cylinder(radius=rb, center=center))
    rotor = np.zeros(len(walls), bool)
    rotor[:n_rotor] = True
    side = 2.0 * (rb + margin)
    box = (side, side) if dim == 2 else (side, side, length)
    periodic = (False, False) if dim == 2 else (False, False, True)
    region = Annulus(center, rs, rb, length)
    return Machine(tuple(walls), rotor, center, box, periodic, region, omega, spinup)


# --------------------------------------------------------------------------- material


def _with_fit_laws(cfg: dict) -> dict:
    """cfg with ``[contact.normal]`` / ``[contact.shear]`` taken from ``contact.from_fit``."""
    c = cfg["contact"]
    path = c["from_fit"]
    if not path:
        return cfg
    if c["scheme"] == "linear":
        _err("contact.from_fit gives creep laws; it cannot be used with contact.scheme = 'linear'")
    given = [k for k, v in c["normal"].items() if v is not None]
    if given or c["shear"] is not None:
        where = f"contact.normal.{given[0]}" if given else "[contact.shear]"
        _err(f"contact.from_fit is set: remove {where} (the laws come from the fit file)")
    laws = laws_from_fit(path)
    out = dict(cfg)
    out["contact"] = dict(c, normal=laws["normal"], shear=laws["shear"])
    return out


def _zone_index(cfg, pos, machine) -> tuple[np.ndarray, np.ndarray | None]:
    """Zone of each particle (P,) by initial radius and the factor per particle (None: no
    ``[contact.zones]``)."""
    rho = np.hypot(pos[:, 0] - machine.center[0], pos[:, 1] - machine.center[1])
    z = cfg["contact"]["zones"]
    if z is None:
        return np.zeros(len(pos), np.int32), None
    radii, factors = list(z["radii"]), list(z["factors"])
    rs, rb = machine.region.r_in, machine.region.r_out
    if any(b <= a for a, b in zip(radii, radii[1:], strict=False)):
        _err(f"contact.zones.radii must increase, got {radii}")
    if not all(rs < x < rb for x in radii):
        _err(f"contact.zones.radii must lie inside the gap ({rs}, {rb}) m, got {radii}")
    if len(factors) != len(radii) + 1:
        _err(
            f"contact.zones.factors needs len(contact.zones.radii) + 1 = {len(radii) + 1} "
            f"entries (inner zone first), got {len(factors)}"
        )
    idx = np.searchsorted(np.asarray(radii), rho).astype(np.int32)
    return idx, np.asarray(factors)[idx]


def _tags(split, pos, machine) -> np.ndarray:
    c = machine.center
    if split == "x":
        return pos[:, 0] < c[0]
    if split == "y":
        return pos[:, 1] < c[1]
    if split == "radial":
        rho = np.hypot(pos[:, 0] - c[0], pos[:, 1] - c[1])
        return rho < 0.5 * (machine.region.r_in + machine.region.r_out)
    if pos.shape[1] != 3:
        _err("mixing.split = 'z' needs scene.dim = 3")
    return pos[:, 2] < 0.5 * machine.region.length


# --------------------------------------------------------------------------- build


def build(cfg: dict, dtype=np.float64) -> Setup:
    dim = check_dim(cfg)
    require_explicit(cfg, "the kneading flow is driven by the rotor's inertia and large strain")
    if cfg["neighbors"]["pairs"] == "half":
        raise ConfigError(
            "neighbors.pairs = 'half' is not supported by scene 'pin_machine' (its stress and "
            "shear-rate fields read every particle's own contacts); use neighbors.pairs = "
            "'full' or 'auto'"
        )
    cfg_laws = _with_fit_laws(cfg)
    machine = build_machine(cfg, dim)
    fl = cfg["filling"]
    try:
        fill = fill_annulus(
            machine.region,
            machine.walls,
            cfg["machine"]["fill_fraction"],
            cfg["particles"]["radius"],
            cfg["particles"]["polydispersity"],
            fl["seed"],
            rsa_fraction=fl["rsa_fraction"] or (0.3 if dim == 2 else 0.2),
            stages=fl["stages"],
            sweeps=fl["sweeps"],
            tolerance=fl["tolerance"],
        )
    except (ValueError, RuntimeError) as e:
        raise ConfigError(f"machine.fill_fraction / [filling]: {e}") from None
    pos = fill.pos
    b = bodies(fill.radius, cfg)
    material = material_from_cfg(cfg_laws, walls=True)
    material, hetero = apply_field(material, cfg_laws, len(pos))
    zone, factor = _zone_index(cfg, pos, machine)
    if factor is not None:
        keys = cfg["contact"]["zones"]["params"]
        material = apply_zones(material, keys, factor, cfg["contact"]["scheme"], hetero)
        hetero = True
    scene = scene_from_cfg(
        cfg_laws,
        dim,
        machine.box,
        machine.periodic,
        b,
        machine.walls,
        material,
        hetero,
        dtype,
        half_list_ok=False,  # the stress and shear-rate fields read each particle's contacts
        flowing=True,  # the pins mix the particles: neighbors.reorder = "auto" renumbers them
    )
    r_mean = float(np.mean(fill.radius))
    check_material(scene, material)
    pos0 = jnp.asarray(pos, dtype)
    sim, system = init_system(
        scene, material, pos0, jnp.zeros_like(pos0), cfg["neighbors"]["on_overflow"]
    )
    scene = sim.scene  # the capacity the allocation needed
    check_dt(scene, material, cfg["time"]["allow_unstable_dt"])
    tags = _tags(cfg["mixing"]["split"], pos, machine)
    every = cfg["time"]["record_every"]
    # Love-Weber volume of a particle: its own volume over the fill fraction
    if dim == 3:
        vol = 4.0 / 3.0 * math.pi * fill.radius**3 / fill.fraction
    else:
        vol = math.pi * fill.radius**2 * b.thickness / fill.fraction
    measure = make_measure(scene, machine, cfg, tags, vol)
    info = {
        "fill": fill,
        "zone": zone,
        "tags": tags,
        "r_mean": r_mean,
        "thickness": b.thickness,
        "interval": every * scene.dt,
    }

    def post(rec):
        return {"machine": machine_group(rec, machine, cfg, info, scene)}

    setup = Setup(sim, material, system, n_steps(cfg), every, measure, post, cfg)
    if len(_MACHINES) >= 32:
        _MACHINES.pop(next(iter(_MACHINES)))
    _MACHINES[id(sim)] = (sim, machine, info)
    return setup


_MACHINES: dict = {}  # id(sim) -> (sim, machine, info) of the last builds


def machine_of(setup: Setup) -> tuple[Machine, dict]:
    """The :class:`Machine` (walls, rotor mask, centre, omega...) and the build info (``fill``:
    :class:`dem_jax.filling.Filling`, ``tags``, ``zone``, ``r_mean``, ``thickness``,
    ``interval``) of a ``pin_machine`` setup (one of the last 32 built in this process)."""
    hit = _MACHINES.get(id(setup.sim))
    if hit is None or hit[0] is not setup.sim:
        raise KeyError("machine_of: not a pin_machine setup built in this process")
    return hit[1], hit[2]


# --------------------------------------------------------------------------- measures


def _contact_geometry(scene: Scene, s):
    """Per slot (d, S, P): x_j - x_i (minimum image, with the low parts of compensated
    positions, as the step measures it), unit normal, distance (S, P), partner index (S, P),
    the filled-slot mask and the partners' centre-velocity difference v_j - v_i (d, S, P)."""
    j, valid = slot_partners(s.nbrs.idx, scene.n)
    rad = s.particles.radius
    lo_t = None if s.pos_lo is None else s.pos_lo.T
    g = pair_geometry(s.pos.T, j, valid, rad, scene.box, scene.periodic, lo_t=lo_t, vel_t=s.vel.T)
    return jnp.stack(g.d), g.normal, g.distance, j, g.ok, g.v_rel


def _forces(scene: Scene, walls, s):
    """Arms (d, S + W, P) m, forces on the particles (d, S + W, P) N, contact mask (S + W, P),
    and the particle contacts' applied normal force (S, P) N with its mask."""
    rad = s.particles.radius
    dx, n, dist, j, ok, dv = _contact_geometry(scene, s)
    cs = s.contacts
    act = ok & (cs.delta > 0)
    fn = jnp.where(act, jnp.maximum(cs.normal.f, 0.0), 0.0)
    force = -fn * n
    if scene.shear:
        force = force + jnp.where(act, cs.shear.f, 0.0)
    arm = (rad[None, :] - 0.5 * cs.delta) * n
    lo_t = None if s.pos_lo is None else s.pos_lo.T
    ov, nw, _ = wl.geometry(walls, s.walls, s.pos.T, rad, lo_t)
    wc = s.wall_contacts
    wact = wc.delta > 0
    fw = jnp.where(wact, jnp.maximum(wc.normal.f, 0.0), 0.0)
    force_w = -fw * nw
    if scene.shear:
        force_w = force_w + jnp.where(wact, wc.shear.f, 0.0)
    arm_w = (rad[None, :] - 0.5 * wc.delta) * nw
    arms = jnp.concatenate([arm, arm_w], axis=1)
    forces = jnp.concatenate([force, force_w], axis=1)
    mask = jnp.concatenate([act, wact], axis=0)
    return arms, forces, mask, fn, act, (dx, dist, j, ok, dv)


def _stats(x, mask):
    pct = kn.masked_percentiles(x, mask, (50.0, 90.0, 99.0))
    count = jnp.sum(mask)
    mean = jnp.sum(jnp.where(mask, x, 0.0)) / jnp.maximum(count, 1)
    mx = jnp.max(jnp.where(mask, x, -jnp.inf))
    return jnp.stack([mean, pct[0], pct[1], pct[2], jnp.where(count > 0, mx, 0.0)])


def drive(walls, rotor, s):
    """(drive torque N m, drive power W, shaft angular velocity rad/s) from a system: the
    torque the drive applies to the rotor (shaft + rotating pins) to hold its speed, minus the
    particles' axial torque on them; power = sum of :func:`dem_jax.walls.drive_power`."""
    tq = s.walls.torque
    rot = jnp.asarray(rotor)
    torque = -jnp.sum(jnp.where(rot, tq, 0.0))
    power = jnp.sum(wl.drive_power(walls, s.walls))
    om = s.walls.omega[0] if s.walls.omega is not None else jnp.asarray(walls[0].omega)
    return torque, power, om


def torque_measure(setup: Setup):
    """A lean ``measure(material, system)`` for gradient studies: ``time`` s, ``torque`` N m
    (drive torque on the rotor), ``power`` W."""
    machine, _ = machine_of(setup)

    def measure(mat, s):
        torque, power, _ = drive(machine.walls, machine.rotor, s)
        return {"time": s.time, "torque": torque, "power": power}

    return measure


def torque(records):
    """Drive torque on the rotor (R,) N m from the records of either measure (traceable)."""
    return records["torque"]


def mean_torque(records, t0: float, t1: float):
    """Mean drive torque (N m) over the records with t0 <= time <= t1 (traceable in the
    records; t0, t1 concrete)."""
    t = records["time"]
    w = (t >= t0) & (t <= t1)
    return jnp.sum(jnp.where(w, records["torque"], 0.0)) / jnp.maximum(jnp.sum(w), 1)


def make_measure(scene: Scene, machine: Machine, cfg: dict, tags, volume):
    """``measure(material, system)``: what /frames and /machine record (see
    :func:`machine_group`)."""
    walls, rotor = machine.walls, machine.rotor
    center = jnp.asarray(machine.center)
    rs, rb = machine.region.r_in, machine.region.r_out
    mx, fd = cfg["mixing"], cfg["fields"]
    z_edges = None
    if scene.dim == 3 and mx["n_z"] > 1:
        z_edges = np.linspace(0.0, machine.region.length, mx["n_z"] + 1)
    n_mix = mx["n_r"] * mx["n_theta"] * (mx["n_z"] if z_edges is not None else 1)
    n_field = fd["n_r"] * fd["n_theta"]
    tags = jnp.asarray(tags)
    volume = jnp.asarray(volume)
    skin = scene.skin

    def measure(mat, s):
        dtype = s.pos.dtype
        rad = s.particles.radius
        arms, forces, mask, fn, act, (dx, dist, j, ok, dv) = _forces(scene, walls, s)
        sigma = kn.particle_stress(arms, forces, mask, volume.astype(dtype))
        pressure, von_mises = kn.stress_invariants(sigma)
        loaded = jnp.any(mask, axis=0)
        # velocity gradient over the neighbours closer than the skin (gap < skin)
        near = ok & (dist < rad[None, :] + rad[j] + skin)
        gdot = kn.shear_rate(kn.velocity_gradient(dx, dv, near))
        # with dim neighbours the fit is exact but ill-conditioned (rates of 1e5 1/s seen for
        # nearly collinear pairs): a rate needs dim + 1 neighbours, else it is 0
        resolved = jnp.sum(near, axis=0) >= scene.dim + 1
        gdot = jnp.where(resolved, gdot, 0.0)
        torque_, power, om = drive(walls, rotor, s)
        fixed = jnp.sum(jnp.where(jnp.asarray(rotor), 0.0, s.walls.torque))
        cell = kn.cylinder_cells(s.pos, center, rs, rb, mx["n_r"], mx["n_theta"], z_edges)
        lacey = kn.lacey_index(tags, cell, n_mix, mx["min_count"])
        rel = s.pos[:, :2] - center[:2]
        rho = jnp.sqrt(jnp.sum(rel * rel, axis=1))
        e = rel * jnp.where(rho > 0, 1.0 / jnp.where(rho > 0, rho, 1.0), 0.0)[:, None]
        v_r = jnp.sum(s.vel[:, :2] * e, axis=1)
        v_t = e[:, 0] * s.vel[:, 1] - e[:, 1] * s.vel[:, 0]
        comps = [v_r, v_t] + ([s.vel[:, 2]] if scene.dim == 3 else []) + [gdot]
        fcell = kn.cylinder_cells(s.pos, center, rs, rb, fd["n_r"], fd["n_theta"])
        means, counts = kn.bin_mean(jnp.stack(comps, axis=1), fcell, n_field)
        e_ = energies(scene, mat, s)
        return {
            "time": s.time,
            "angle": s.walls.angle[0],
            "omega": om,
            "torque": torque_,
            "power": power,
            "torque_fixed": fixed,
            "lacey": lacey,
            "pressure_stats": _stats(pressure, loaded),
            "von_mises_stats": _stats(von_mises, loaded),
            "contact_force_stats": _stats(fn.ravel(), act.ravel()),
            "n_contacts": jnp.sum(act) // 2 + jnp.sum(s.wall_contacts.delta > 0),
            "rate_resolved": jnp.mean(resolved.astype(dtype)),
            "field_means": means,
            "field_counts": counts,
            "kinetic_energy": e_["kinetic"],
            "elastic_energy": e_["elastic"],
            "pressure": pressure,
            "von_mises": von_mises,
            "shear_rate": gdot,
        }

    return measure


def machine_group(rec, machine: Machine, cfg: dict, info: dict, scene: Scene) -> dict:
    """The ``/machine`` group (NumPy) from the records; R records, P particles.

    time (R,) s; angle (R,) rad, the shaft's angle (wrapped to [0, 2 pi)); omega (R,) rad/s,
    the shaft's angular velocity (spin-up included); torque (R,) N m, the drive torque on the
    rotor (shaft + rotating pins) = minus the particles' axial torque on it; power (R,) W =
    torque * omega; torque_fixed (R,) N m, the particles' axial torque on the barrel and fixed
    pins; lacey (R,) Lacey index of the tagged particles (0 segregated, 1 random); pressure_*,
    von_mises_* (R,) Pa, mean / p50 / p90 / p99 / max over the particles with contacts of the
    Love–Weber particle stress (pressure compression positive; V_i = particle volume / fill
    fraction); contact_force_* (R,) N, the same statistics of the particle–particle normal
    contact forces; n_contacts (R,); strain (R, P), accumulated shear strain (see below);
    strain_mean (R,); shear_rate_mean (R,) 1/s; kinetic_energy, elastic_energy (R,) J.
    Fields on the polar grid of the gap (``[fields]``): r_edges (n_r + 1,) m, theta_edges
    (n_theta + 1,) rad (atan2 about the axis, from -pi), field_velocity (R, n_r, n_theta, dim)
    m/s, the cell means of (v_r, v_theta[, v_z]); field_shear_rate (R, n_r, n_theta) 1/s;
    field_count (R, n_r, n_theta) particles. Per particle: tag (P,) bool, zone (P,) int,
    radius (P,) m. Scalars: fill_fraction, free_volume (m^3; m^2 in 2D), thickness (2D, m),
    n_particles, rotor_walls (W,) bool, barrel_radius, shaft_radius, center (dim,) m.

    Accumulated shear strain, sampled: strain_i(t_k) = sum_{m <= k} gdot_i(t_m) Dt, Dt the record
    interval (record_every dt), gdot_i the shear rate sqrt(2 D':D') of the least-squares velocity
    gradient of particle i over its neighbours (gap below the Verlet skin) at the record, 0
    for a particle with fewer than dim + 1 such neighbours (rate_resolved (R,): the fraction
    with enough; with exactly dim the fit is exact but ill-conditioned). It
    is the right Riemann sum of the instantaneous rate: it converges as the record interval
    shrinks against the time a pin takes to pass a particle, and it counts velocity noise as
    strain. The driver writes it to /frames/strain too (added to the records here).
    """
    t = np.asarray(rec["time"])
    gdot = np.asarray(rec["shear_rate"])
    strain = np.cumsum(gdot, axis=0) * info["interval"]
    rec["strain"] = strain  # /frames/strain beside /frames/pressure (colour by strain)
    fd = cfg["fields"]
    dim = scene.dim
    means = np.asarray(rec["field_means"]).reshape(len(t), fd["n_r"], fd["n_theta"], dim + 1)
    out = {
        "time": t,
        "angle": np.asarray(rec["angle"]),
        "omega": np.asarray(rec["omega"]),
        "torque": np.asarray(rec["torque"]),
        "power": np.asarray(rec["power"]),
        "torque_fixed": np.asarray(rec["torque_fixed"]),
        "lacey": np.asarray(rec["lacey"]),
        "n_contacts": np.asarray(rec["n_contacts"]),
        "rate_resolved": np.asarray(rec["rate_resolved"]),
        "strain": strain,
        "strain_mean": strain.mean(axis=1),
        "shear_rate_mean": gdot.mean(axis=1),
        "kinetic_energy": np.asarray(rec["kinetic_energy"]),
        "elastic_energy": np.asarray(rec["elastic_energy"]),
        "r_edges": np.linspace(machine.region.r_in, machine.region.r_out, fd["n_r"] + 1),
        "theta_edges": np.linspace(-np.pi, np.pi, fd["n_theta"] + 1),
        "field_velocity": means[..., :dim],
        "field_shear_rate": means[..., dim],
        "field_count": np.asarray(rec["field_counts"]).reshape(len(t), fd["n_r"], fd["n_theta"]),
        "tag": np.asarray(info["tags"]),
        "zone": np.asarray(info["zone"]),
        "radius": np.asarray(scene.radius),
        "fill_fraction": np.float64(info["fill"].fraction),
        "free_volume": np.float64(info["fill"].free_volume),
        "n_particles": np.int64(scene.n),
        "rotor_walls": np.asarray(machine.rotor),
        "barrel_radius": np.float64(machine.region.r_out),
        "shaft_radius": np.float64(machine.region.r_in),
        "center": np.asarray(machine.center, float),
    }
    if dim == 2:
        out["thickness"] = np.float64(info["thickness"])
    for group in ("pressure", "von_mises", "contact_force"):
        st = np.asarray(rec[f"{group}_stats"])
        for k, name in enumerate(STATS):
            out[f"{group}_{name}"] = st[:, k]
    return out
