"""The DEM step and its ``lax.scan`` rollout.

:class:`Scene` is the static description (shapes, features, geometry, dt): what it says fixes the
compiled program, so a feature a scene does not use allocates no array and does no work.
:class:`Material` holds the contact parameters as array leaves: they are differentiated and
changed without recompiling. :class:`System` is the dynamic state (a PyTree); it carries the
per-particle radius, mass and moment of inertia (:class:`Particles`), so packings of one particle
count and different radii (seeds of a polydisperse packing) share one compiled program.

Time integration is velocity Verlet in kick-drift-kick form, for translation and rotation:
v^{n+1/2} = v^n + dt/2 a^n; x^{n+1} = x^n + dt v^{n+1/2}; forces at (x^{n+1}, v^{n+1/2});
v^{n+1} = v^{n+1/2} + dt/2 a^{n+1}. The contacts' displacement increments are those of the
drift: du_n = overlap^{n+1} - overlap^n, du_t = v_t^{n+1/2} dt.

Compensated positions (``Scene.compensated``, docs/stability.md): the position of a particle is
the unevaluated sum ``pos + pos_lo`` of two numbers of the working dtype (a double-float: ``pos``
the high part, ``pos_lo`` the low part, |pos_lo| <= ulp(pos) / 2 after every drift). The drift
is an error-free addition (:func:`two_sum`): pos + (dt v^{n+1/2} + pos_lo) is split into its
rounded sum (the new ``pos``) and the exact rounding error (the new ``pos_lo``), so a float32
run keeps displacements far below the spacing of its positions (creep of 3e-10 m per step in a
1 cm sample, where float32 positions are 9e-10 m apart). Pair displacements take the minimum
image of the high difference and add the low difference; the periodic wrap acts on ``pos`` and
moves its own rounding error into ``pos_lo``. Neighbour lists use ``pos`` alone. Without the
option ``pos_lo`` is None and the step is the plain one.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dem_jax import contacts as ct
from dem_jax import creep
from dem_jax import walls as wl
from dem_jax.geometry import pair_geometry, slot_partners, wall_geometry
from dem_jax.neighbors import NeighborList, match_slots, neighbor_list, own_sum, partner_sum
from dem_jax.space import displacement_fn, two_sum, wrap_fn


class Material(NamedTuple):
    """Contact parameters (differentiable leaves).

    normal, shear: :class:`creep.CreepParams` (or :class:`creep.LinearParams` for the linear
      scheme); unbatched for uniform contacts, or with a leading particle axis (P,) for
      per-particle fields, mixed per contact by the harmonic mean of the two particles' values
      (two half-contacts in series: exact for springs, and for a Kelvin unit when both
      particles share its time constant). ``shear`` is None in a normal-only scene.
    wall_normal, wall_shear: parameters of particle–wall contacts (always uniform).
    mu, wall_mu: Coulomb coefficients, scalars (None: no cap).
    """

    normal: object
    shear: object = None
    wall_normal: object = None
    wall_shear: object = None
    mu: object = None
    wall_mu: object = None


@dataclass(frozen=True, eq=False)
class Scene:
    """Static scene description. Arrays are NumPy (host) values, shapes with P particles.

    dim: 2 or 3. box: (dim,) m, the periodic cell / neighbour grid extent.
    periodic: per axis. radius, mass: (P,) m, kg (mass already scaled). inertia: (P,) kg m^2:
    the particles ``init`` puts into the state (:class:`Particles`, ``System.particles``) and
    that host-side checks read (:func:`stable_dt`); the compiled step reads the state's, never
    these, so they fix only the particle count P. r_max: m, the largest radius the neighbour
    grid is sized for (None: ``max(radius)``; a batch of packings sets the largest of all).
    dt: s. scheme: "trapezoid" | "exponential" | "linear". rotation, shear: features.
    friction: a Coulomb cap on particle contacts (mu in :class:`Material`).
    wall_friction: likewise for wall contacts.
    gravity: (dim,) m/s^2 or None. walls: plane walls. load_ramp: s, the loads ramp over it.
    load_history: None, or a normalized :class:`dem_jax.load_history.LoadHistory` that replaces the
    ramp: the controlled walls' loads times ``load.stress_at(load_history, t)``.
    capacity: neighbour slots per particle. skin: Verlet skin, m. heterogeneous: per-particle
    parameters. neighbor_method: "cell" | "all_pairs". half_list: each pair once
    (``neighbors.pairs``): the contact law runs on the ``ceil(capacity / 2)`` slots of the pairs
    a particle owns (:func:`dem_jax.neighbors.halve`) and the partner gathers the reaction
    (:func:`dem_jax.neighbors.partner_sum`); contact state and ``nbrs.idx`` then hold each pair
    once.
    damping: background viscous damping rate gamma, 1/s (0: none, compiled away): a drag
    -gamma m v on every particle (and -gamma I omega, and on load-controlled walls), integrated
    implicitly (trapezoidal) in the two kicks, so it never limits the step. For quasi-static
    creep runs with mass scaling: it removes the elastic ringing of the packing; it resists
    the creep itself by a force gamma m v, negligible when the creep velocities are small.
    ensemble_axis: None, or the ``axis_name`` of a ``jax.vmap`` over ensemble members
    (:mod:`dem_jax.ensemble`): the neighbour-rebuild predicate is then reduced over that axis
    (``lax.pmax``), so all members rebuild together when any needs it and the rebuild stays a
    real ``lax.cond`` branch (a per-member predicate turns it into a ``select`` that evaluates
    the rebuild every step). An early rebuild is always valid. A step built with a name runs
    only inside a ``vmap`` (or ``shard_map``) that binds it.
    compensated: positions and the walls' origins carried as double-float (high + low part,
    module docstring): ``System.pos_lo`` and ``WallState.origin_lo``. False (default): no low
    parts, no extra work. Configs: ``numerics.compensated`` ("auto": on in float32 only;
    :func:`dem_jax.scenes.common.compensated_for`).
    integrator: "explicit" (velocity Verlet, this module) or "quasistatic" (every step an
    equilibrium solve, :mod:`dem_jax.quasistatic`; docs/quasistatic.md). The quasi-static
    settings: dt_growth (factor per step) and dt_max (s) of a geometric time grid from ``dt``;
    tolerance (force residual relative to the applied load), max_newton and max_krylov;
    qs_inertia: the particles' inertia as backward Euler in each step (``time.inertia``).
    reorder: the rollout renumbers the particles in cell order once per record
    (:mod:`dem_jax.reorder`; ``System.order``); explicit integrator and cell search only. Users
    never see the storage order: rollouts measure and return systems in user order.
    """

    dim: int
    box: tuple
    periodic: tuple
    radius: np.ndarray
    mass: np.ndarray
    inertia: np.ndarray
    dt: float
    scheme: str = "trapezoid"
    rotation: bool = True
    shear: bool = True
    friction: bool = False
    wall_friction: bool = False
    gravity: tuple | None = None
    walls: tuple = ()
    load_ramp: float = 0.0
    load_history: object = None
    capacity: int = 8
    skin: float = 0.0
    r_max: float | None = None
    heterogeneous: bool = False
    neighbor_method: str = "cell"
    cell_capacity: int | None = None
    half_list: bool = False
    damping: float = 0.0
    ensemble_axis: str | None = None
    compensated: bool = False
    integrator: str = "explicit"
    dt_growth: float = 1.0
    dt_max: float = math.inf
    tolerance: float = 1e-6
    max_newton: int = 20
    max_krylov: int = 1000
    qs_inertia: bool = False
    reorder: bool = False

    @property
    def n(self) -> int:
        return int(len(self.radius))

    @property
    def grid_radius(self) -> float:
        """The largest radius the neighbour grid handles, m (``r_max`` or ``max(radius)``)."""
        return float(np.max(self.radius)) if self.r_max is None else float(self.r_max)

    def replace(self, **kw) -> Scene:
        return dataclasses.replace(self, **kw)


class Particles(NamedTuple):
    """Per-particle properties, array leaves of the state (``System.particles``): radius (P,)
    m, mass (P,) kg (scaled), inertia (P,) kg m^2. Dynamic, like the positions: a batch of
    packings with different radii runs as one program (:mod:`dem_jax.batch_plan`)."""

    radius: jax.Array
    mass: jax.Array
    inertia: jax.Array


def particles_of(scene: Scene, dtype) -> Particles:
    """The scene's particles (its host arrays) as state leaves of ``dtype``."""
    return Particles(*(jnp.asarray(a, dtype) for a in (scene.radius, scene.mass, scene.inertia)))


class System(NamedTuple):
    """Dynamic state. pos, vel, force (P, dim); omega, torque (P, 3) in 3D, (P,) in 2D (None
    without rotation); contacts over slot-major (capacity, P) (layout: :mod:`dem_jax.contacts`);
    wall_contacts over (W, P) (None without
    walls); walls: :class:`walls.WallState`; wall_force (W, dim) N, the particles' push.
    pos_lo (P, dim): the low part of the positions (true position pos + pos_lo) when the scene
    is ``compensated``, else None (:func:`positions` gives the sum). solver: the quasi-static
    integrator's state (:class:`dem_jax.quasistatic.SolverState`), None for the explicit one.
    particles: :class:`Particles` (radius, mass, inertia), what the step reads.
    order: (P,) int32, the user id of the particle in each storage slot when the scene
    ``reorder``s (:mod:`dem_jax.reorder`), else None."""

    pos: jax.Array
    vel: jax.Array
    force: jax.Array
    omega: jax.Array | None
    torque: jax.Array | None
    contacts: ct.ContactState
    wall_contacts: ct.ContactState | None
    walls: wl.WallState | None
    wall_force: jax.Array | None
    nbrs: NeighborList
    time: jax.Array
    pos_lo: jax.Array | None = None
    solver: object = None
    particles: Particles | None = None
    order: jax.Array | None = None


def positions(sys: System) -> jax.Array:
    """The particle positions (P, dim) m: ``pos + pos_lo`` rounded to the working dtype
    (compensated scenes), else ``pos``. What outputs write."""
    return sys.pos if sys.pos_lo is None else sys.pos + sys.pos_lo


class Prepared(NamedTuple):
    """Per-rollout constants derived from a :class:`Material`: step coefficients (uniform) or
    per-particle parameters (heterogeneous) and the Coulomb coefficients."""

    normal: object
    shear: object
    wall_normal: object
    wall_shear: object
    mu: object
    wall_mu: object


def _n_units(params) -> int:
    return 1 if isinstance(params, creep.LinearParams) else params.n_kelvin


def _harmonic(a, b):
    return 2.0 * a * b / (a + b)


def _check_representable(name: str, params, dt: float, scheme: str) -> None:
    """Reject a law whose parameters or step coefficients do not fit the float type the run
    computes in (float32 unless ``jax_enable_x64``): a value that overflows to inf or flushes to
    0 in that type, or a coefficient that comes out inf / NaN (e.g. 2 c overflowing). Without
    this a float32 run of c_kelvin = 1e39 N s/m gave NaN forces from the first step.
    Traced parameters are skipped (see :func:`creep.validate`)."""
    leaves = [getattr(params, f.name) for f in dataclasses.fields(params)]
    if any(isinstance(v, jax.core.Tracer) for v in leaves):
        return
    dtype = jnp.zeros(()).dtype
    fi = np.finfo(dtype)
    key = f"contact.{name.replace('_', '.')}"
    fix = (
        "rescale the units (e.g. mm, g, ms) or run in float64 (dem-jax run --dtype float64)"
        if dtype == np.float32
        else "rescale the units"
    )
    for f in dataclasses.fields(params):
        v = np.asarray(getattr(params, f.name), float)
        if np.any(v > fi.max) or np.any(v < fi.tiny):
            raise ValueError(
                f"{key}.{f.name} = {v} is outside the normal range of {dtype.name} "
                f"({fi.tiny:.3g} .. {fi.max:.3g}); {fix}"
            )
    cast = type(params)(
        **{f.name: jnp.asarray(getattr(params, f.name), dtype) for f in dataclasses.fields(params)}
    )
    coeffs = creep.coefficients(cast, jnp.asarray(dt, dtype), scheme)
    bad = [k for k, a in coeffs._asdict().items() if not np.all(np.isfinite(np.asarray(a)))]
    if bad:
        raise ValueError(
            f"{key}: the {scheme} step coefficients {bad} are not finite in {dtype.name} at "
            f"dt = {dt:.4g} s; bring k and c closer to the scales of the scene, {fix}"
        )


def check_material(scene: Scene, material: Material) -> None:
    """Clear errors for a material that does not fit the scene (concrete values only): missing
    or mistyped laws, non-physical values (:func:`creep.validate`), and values or step
    coefficients that do not fit the run's float type (:func:`_check_representable`)."""
    want = creep.LinearParams if scene.scheme == "linear" else creep.CreepParams
    pairs = [("normal", True), ("shear", scene.shear)]
    if scene.walls:
        pairs += [("wall_normal", True), ("wall_shear", scene.shear)]
    for name, needed in pairs:
        p = getattr(material, name)
        if needed and p is None:
            raise ValueError(f"material.{name} is required by this scene")
        if needed and not isinstance(p, want):
            raise TypeError(f"material.{name} must be {want.__name__} for scheme {scene.scheme!r}")
        if needed:
            creep.validate(p, scene.dt)
            _check_representable(name, p, scene.dt, scene.scheme)
    if scene.friction and material.mu is None:
        raise ValueError("scene uses friction: set material.mu (Coulomb coefficient)")
    if scene.walls and scene.wall_friction and material.wall_mu is None:
        raise ValueError("scene uses wall friction: set material.wall_mu")
    for name in ("mu", "wall_mu"):
        v = getattr(material, name)
        if v is not None and not isinstance(v, jax.core.Tracer) and not float(v) >= 0:
            raise ValueError(f"material.{name} must be >= 0, got {v}")


def prepare(scene: Scene, material: Material) -> Prepared:
    """Step coefficients, computed once per rollout (differentiable in the material); the
    parameters themselves where the step computes them (per-particle fields, mixed per contact;
    a quasi-static run whose dt grows)."""

    per_step = scene.integrator == "quasistatic" and scene.dt_growth != 1.0

    def coeffs(p, uniform=True):
        if p is None:
            return None
        if scene.heterogeneous and not uniform:
            return p  # mixed per contact inside the step
        if per_step:
            return p  # a geometric time grid: coefficients per step (dem_jax.quasistatic)
        return creep.coefficients(p, scene.dt, scene.scheme)

    return Prepared(
        coeffs(material.normal, False),
        coeffs(material.shear, False) if scene.shear else None,
        coeffs(material.wall_normal) if scene.walls else None,
        coeffs(material.wall_shear) if scene.walls and scene.shear else None,
        material.mu if scene.friction else None,
        material.wall_mu if scene.walls and scene.wall_friction else None,
    )


# --------------------------------------------------------------------------- stability


def stable_dt(scene: Scene, material: Material) -> float:
    """Upper bound of the explicit step (s), from the contacts' step stiffness and the smallest
    mass and moment of inertia (Gershgorin bound over at most capacity + walls contacts).

    omega_max^2 <= Z (2 k_n + 4 k_t) / m_min + Z 4 k_t r^2 / I_min,   dt_max = 2 / omega_max,
    with k the step stiffness (1/C for the trapezoid, psi_0 exponential; <= k_maxwell) and, for
    the linear scheme, the damping reduction (sqrt(1 + zeta^2) - zeta).
    """

    def k_and_c(p):
        if p is None:
            return 0.0, 0.0
        if isinstance(p, creep.LinearParams):
            return float(np.max(p.k)), float(np.max(p.c))
        c = creep.coefficients(p, scene.dt, scene.scheme)
        return float(np.max(creep.step_stiffness(c))), 0.0

    kn, cn = k_and_c(material.normal)
    kt, ctt = k_and_c(material.shear if scene.shear else None)
    if scene.walls:
        kwn, cwn = k_and_c(material.wall_normal)
        kwt, cwt = k_and_c(material.wall_shear if scene.shear else None)
        kn, cn, kt, ctt = max(kn, kwn), max(cn, cwn), max(kt, kwt), max(ctt, cwt)
    z = scene.capacity + len(scene.walls)
    m = float(np.min(scene.mass))
    w2 = z * (2.0 * kn + 4.0 * kt) / m
    if scene.rotation and kt > 0:
        w2 += z * 4.0 * kt * float(np.max(scene.radius**2 / scene.inertia))
    w = math.sqrt(w2)
    zeta = z * (cn + ctt) / (m * w)
    return 2.0 / w * (math.sqrt(1.0 + zeta**2) - zeta)


def largest_dt(scene: Scene) -> float:
    """The largest step of the run: ``dt``, or ``dt_max`` on a growing quasi-static grid
    (``dt`` itself when dt_max is unbounded: the grid's own length decides, see
    :func:`dem_jax.quasistatic.time_grid`)."""
    if scene.integrator == "quasistatic" and scene.dt_growth > 1.0 and math.isfinite(scene.dt_max):
        return max(scene.dt, scene.dt_max)
    return scene.dt


def check_dt(scene: Scene, material: Material, allow_unstable: bool = False) -> float:
    """Reject a dt above :func:`stable_dt` (unless ``allow_unstable``) and warn about trapezoid
    ringing (dt > 2 tau of a unit; at the largest step of a quasi-static grid). Returns the
    stable limit (inf for the quasi-static integrator, which is not bound by it: only the ringing
    is checked, and the bound is not computed: its coefficients cost seconds of eager dispatch)."""
    if scene.integrator == "quasistatic":
        limit = math.inf
    else:
        limit = stable_dt(scene, material)
    if scene.dt > limit and not allow_unstable:
        raise ValueError(
            f"time.dt = {scene.dt:.4g} s is above the stable explicit step {limit:.4g} s for this "
            "scene (contact stiffness and smallest particle mass); lower time.dt, raise the "
            "density / mass scaling, or set time.allow_unstable_dt = true for a study"
        )
    if scene.scheme == "trapezoid":
        for name in ("normal", "shear", "wall_normal", "wall_shear"):
            p = getattr(material, name)
            if p is None or (name.endswith("shear") and not scene.shear):
                continue
            units = creep.ringing_units(p, largest_dt(scene))
            if units:
                warnings.warn(
                    f"contact.{name.replace('_', '.')}: the trapezoid scheme rings for "
                    f"{', '.join(units)} at dt = {largest_dt(scene):.3g} s; use contact.scheme = "
                    "'exponential' or a dt below 2 c/k of that unit",
                    stacklevel=2,
                )
    return limit


# --------------------------------------------------------------------------- the step


class Simulation(NamedTuple):
    """Pure functions of one scene: ``init(pos, vel, material, omega=None) -> System`` (host
    side: allocates the neighbour list); ``step(prepared, system) -> system``; the neighbour
    functions (:func:`dem_jax.neighbors.neighbor_list`)."""

    scene: Scene
    init: object
    step: object
    neighbor_fns: object
    parts: object = None


class ParticleForces(NamedTuple):
    """What the particle-contact half of a step hands on: force (dim, P) N and torque ((3, P)
    or (P,), None without rotation) summed over each particle's slots; ``result`` the slots'
    :class:`contacts.PairResult`; the transposed positions, velocities and low parts, the
    particles' spin as broadcast in the slots, the contact normals (dim, S, P), overlaps and
    ``active`` (S, P), the partner index of every slot (S, P), the slots' step coefficients
    (normal, shear) and the radii (P,) the contacts were computed with."""

    force: jax.Array
    torque: jax.Array | None
    result: ct.PairResult
    pos_t: jax.Array
    vel_t: jax.Array
    lo_t: jax.Array | None
    w_i: jax.Array | None
    normal: jax.Array
    overlap: jax.Array
    active: jax.Array
    partner: jax.Array
    coeffs_n: object
    coeffs_t: object
    radius: jax.Array


class StepParts(NamedTuple):
    """The pieces of the step another integrator reuses (:mod:`dem_jax.quasistatic`):
    ``maybe_rebuild(pos, nbrs, contacts, radius)``, ``particle_forces(prep, contacts, nbrs,
    radius, pos, pos_lo, vel, spin, dt)``, ``wall_forces(prep, wall_contacts, walls,
    particle_forces, dt)``,
    ``wrap(pos)``, ``disp(a, b)`` (minimum-image b - a)."""

    maybe_rebuild: object
    particle_forces: object
    wall_forces: object
    wrap: object
    disp: object


def remap_contacts(old_idx, new_idx, cs, sentinel: int):
    """Carry each contact's state from its slot in ``old_idx`` (P, S_old) to the slot of the same
    partner in ``new_idx`` (P, S_new) (:func:`dem_jax.neighbors.match_slots`); new partners start
    at rest. Widths may differ. State leaves are slot-major, ``lead + (S, P)``."""
    src, found = match_slots(old_idx, new_idx, sentinel)
    src, found = src.T, found.T  # (S_new, P), slot-major like the state

    def take(x):
        idx = jnp.broadcast_to(src, x.shape[:-2] + src.shape)
        return jnp.where(found, jnp.take_along_axis(x, idx, axis=-2), 0.0)

    return jax.tree_util.tree_map(take, cs)


def make_simulation(scene: Scene) -> Simulation:
    """Build the pure step of ``scene`` (a factory: everything static is closed over)."""
    dim, dt, p_count = scene.dim, scene.dt, scene.n
    if scene.reorder and (scene.integrator != "explicit" or scene.neighbor_method != "cell"):
        raise ValueError(
            "neighbors.reorder = true needs time.integrator = 'explicit' and neighbors.method "
            f"= 'cell' (got {scene.integrator!r}, {scene.neighbor_method!r}); set it to 'auto' "
            "or false"
        )
    comp = scene.compensated
    disp = displacement_fn(jnp.asarray(scene.box), scene.periodic)
    wrap = wrap_fn(jnp.asarray(scene.box), scene.periodic)
    r_max = scene.grid_radius
    nfns = neighbor_list(
        jnp.asarray(scene.box),
        scene.periodic,
        scene.capacity,
        scene.skin,
        r_max,
        method=scene.neighbor_method,
        cell_capacity=scene.cell_capacity,
        half=scene.half_list,
    )
    gravity = None if scene.gravity is None else jnp.asarray(scene.gravity)
    walls = scene.walls

    def init(pos, vel, material: Material, omega=None, particles=None) -> System:
        """System at rest contact-wise: every contact present at t = 0 starts from zero.
        ``particles``: :class:`Particles` (default: the scene's, :func:`particles_of`)."""
        dtype = jnp.asarray(pos).dtype
        pos = wrap(jnp.asarray(pos, dtype))
        vel = jnp.asarray(vel, dtype)
        bodies = particles_of(scene, dtype) if particles is None else particles
        bodies = Particles(*(jnp.asarray(a, dtype) for a in bodies))
        nbrs = nfns.allocate(pos, bodies.radius)
        n_t = _n_units(material.shear) if scene.shear else None
        slots = (nbrs.idx.shape[1], p_count)
        cs = ct.init_contacts(slots, _n_units(material.normal), n_t, dim, dtype)
        omega_v, torque = None, None
        if scene.rotation:
            rot_shape = (p_count, 3) if dim == 3 else (p_count,)
            omega_v = jnp.zeros(rot_shape, dtype) if omega is None else jnp.asarray(omega, dtype)
            torque = jnp.zeros(rot_shape, dtype)
        wcs, wst, wf = None, None, None
        if walls:
            wt = _n_units(material.wall_shear) if scene.shear else None
            wcs = ct.init_contacts(
                (len(walls), p_count), _n_units(material.wall_normal), wt, dim, dtype
            )
            wst = wl.init_walls(walls, dtype, scene.compensated)
            wf = jnp.zeros((len(walls), dim), dtype)
        zero = jnp.zeros((), dtype)
        lo = jnp.zeros_like(pos) if scene.compensated else None
        solver = None
        if scene.integrator == "quasistatic":
            from dem_jax import quasistatic

            solver = quasistatic.init_solver(scene, pos, dtype)
        order = jnp.arange(p_count, dtype=jnp.int32) if scene.reorder else None
        return System(
            pos,
            vel,
            jnp.zeros_like(pos),
            omega_v,
            torque,
            cs,
            wcs,
            wst,
            wf,
            nbrs,
            zero,
            lo,
            solver,
            bodies,
            order,
        )

    def maybe_rebuild(pos, nbrs, cs, radius, trigger=0.5):
        """The list and contacts, rebuilt at ``pos`` where a particle moved more than
        ``trigger`` x skin since the last build (0.5: the list stays valid)."""
        d = disp(nbrs.ref_pos, pos)
        moved = jnp.max(ct.dot(d.T, d.T))  # not a sum over the minor axis: slow on XLA:CPU
        need = moved > (trigger * scene.skin) ** 2
        if scene.ensemble_axis is not None:  # one predicate for the batch: cond stays a branch
            need = jax.lax.pmax(need.astype(jnp.int32), scene.ensemble_axis) > 0

        def rebuild(args):
            nb, c = args
            new = nfns.build(pos, radius, nb)
            return new, remap_contacts(nb.idx, new.idx, c, p_count)

        return jax.lax.cond(need, rebuild, lambda a: a, (nbrs, cs))

    def slot_coeffs(params, j, dt=dt):
        mixed = jax.tree_util.tree_map(lambda a: _harmonic(a[None, :], a[j]), params)
        return creep.coefficients(mixed, dt, scene.scheme)

    box = np.asarray(scene.box, float)
    per = np.asarray(scene.periodic, bool)

    def drift(hi, lo, dx):
        """Compensated drift: (hi, lo) + dx as a new (hi, lo), then the periodic wrap of hi with
        its rounding error moved into lo (the shift is a whole number k of box sides; the
        residual (hi - k L) - wrap(hi) is formed error-free by :func:`two_sum`)."""
        hi, lo = two_sum(hi, dx + lo)
        if not per.any():
            return hi, lo
        wrapped = wrap(hi)
        side = jnp.asarray(np.where(per, box, 0.0), hi.dtype)
        inv = jnp.asarray(np.where(per, 1.0 / box, 0.0), hi.dtype)
        shift = side * jnp.round((hi - wrapped) * inv)  # k L, exact for small k
        s, e = two_sum(hi, -shift)
        return wrapped, lo + ((s - wrapped) + e)

    def particle_forces(
        prep: Prepared, cs, nbrs, rad, pos, pos_lo, v_half, w_half, dt=dt, sheared=None, fade=None
    ):
        """Particle-particle contacts of particles of radii ``rad`` (P,) at positions ``pos``
        (+ ``pos_lo``) moving at ``v_half`` (spin ``w_half``) over one step of ``dt`` (default
        the scene's): :class:`ParticleForces`
        (sums over slots, the contacts' new state and the geometry the wall contacts reuse).
        ``sheared`` (the quasi-static step; bool (S, P)): the contacts that get a shear increment
        in the step, the others start at rest in shear (:func:`dem_jax.quasistatic.make_step`).
        None (the explicit step): all. ``fade`` (m, the quasi-static step): the shear force's
        fade band at opening (:func:`dem_jax.contacts.pair_law`); None: none."""
        # structure of arrays: components first, slots before particles
        j, valid = slot_partners(nbrs.idx, p_count)  # (S, P)
        pos_t, vel_t = pos.T, v_half.T  # (dim, P)
        lo_t = pos_lo.T if comp else None
        spin = w_half if scene.rotation else None
        g = pair_geometry(
            pos_t, j, valid, rad, box, scene.periodic, lo_t=lo_t, vel_t=vel_t, spin=spin, store=True
        )
        n, overlap, active, v_rel, arm_i = g.normal, g.overlap, g.active, g.v_rel, g.arm_i
        if sheared is not None:
            v_rel = jnp.where(sheared, v_rel, 0.0)
        if scene.heterogeneous:
            cn = slot_coeffs(prep.normal, j, dt)
            ctt = slot_coeffs(prep.shear, j, dt) if scene.shear else None
        else:
            cn, ctt = prep.normal, prep.shear
        res = ct.pair_law(
            cn,
            ctt,
            cs,
            n,
            overlap,
            v_rel,
            active,
            dt,
            prep.mu,
            per_contact=scene.heterogeneous,
            fade=fade,
        )
        force = own_sum(res.force)  # (dim, P)
        torque = None
        if scene.rotation:
            torque = own_sum(ct.cross(arm_i, res.f_t))  # (3, P) or (P,)
        if scene.half_list:  # the pairs partners hold: the reaction, and its torque
            force = force - partner_sum(res.force, nbrs)
            if scene.rotation:  # the partner's arm is (r_j - overlap / 2) n: torque arm_j x f_t
                torque = torque + partner_sum(ct.cross(g.arm_j, res.f_t), nbrs)
        return ParticleForces(
            force, torque, res, pos_t, vel_t, lo_t, g.spin_i, n, overlap, active, j, cn, ctt, rad
        )

    def wall_forces(prep: Prepared, wcs, wst, pf: ParticleForces, dt=dt, sheared=None, fade=None):
        """Particle-wall contacts with the walls in state ``wst`` (at the end of a step of
        ``dt``), added to the particle sums ``pf``: (force (dim, P), torque, wall contact state,
        walls with their recorded torque, wall force (W, dim), wall
        :class:`contacts.PairResult`, the wall geometry (overlap (W, P), normal (dim, W, P)))."""
        rad = pf.radius
        force, torque = pf.force, pf.torque
        ov, nw, arm_w, v_rel_w = wall_geometry(
            walls, wst, pf.pos_t, pf.vel_t, rad, lo_t=pf.lo_t, spin=pf.w_i
        )
        if sheared is not None:  # (W, P), as in particle_forces
            v_rel_w = jnp.where(sheared, v_rel_w, 0.0)
        rw = ct.pair_law(
            prep.wall_normal,
            prep.wall_shear,
            wcs,
            nw,
            ov,
            v_rel_w,
            ov > 0,
            dt,
            prep.wall_mu,
            fade=fade,
        )
        force = force + own_sum(rw.force)
        if scene.rotation:
            torque = torque + own_sum(ct.cross(arm_w, rw.f_t))
        wf = -jnp.sum(rw.force, axis=-1).T
        wst = wl.record_torque(walls, wst, pf.pos_t, rad, ov, nw, rw.force)
        return force, torque, rw.state, wst, wf, rw, (ov, nw)

    def step(prep: Prepared, sys: System) -> System:
        dtype = sys.pos.dtype
        bodies = sys.particles
        inv_m = 1.0 / bodies.mass[:, None]
        g = 0.0 if gravity is None else gravity.astype(dtype)
        keep = 1.0 - 0.5 * dt * scene.damping  # trapezoidal drag: first half of the kick
        v_half = (keep * sys.vel if scene.damping else sys.vel) + 0.5 * dt * (sys.force * inv_m + g)
        if comp:
            pos, pos_lo = drift(sys.pos, sys.pos_lo, dt * v_half)
        else:
            pos, pos_lo = wrap(sys.pos + dt * v_half), None
        w_half = None
        if scene.rotation:
            inv_i = 1.0 / bodies.inertia
            inv_i = inv_i[:, None] if dim == 3 else inv_i
            w_old = keep * sys.omega if scene.damping else sys.omega
            w_half = w_old + 0.5 * dt * sys.torque * inv_i
        t_new = sys.time + dt

        nbrs, cs = maybe_rebuild(pos, sys.nbrs, sys.contacts, bodies.radius)
        pf = particle_forces(prep, cs, nbrs, bodies.radius, pos, pos_lo, v_half, w_half)
        force, torque = pf.force, pf.torque
        wcs, wst, wf = None, None, None
        if walls:
            wst = wl.advance(
                walls,
                sys.walls,
                sys.wall_force,
                t_new,
                dt,
                scene.load_ramp,
                scene.damping,
                scene.load_history,
            )
            force, torque, wcs, wst, wf, *_ = wall_forces(prep, sys.wall_contacts, wst, pf)

        force = force.T  # (P, dim)
        vel = v_half + 0.5 * dt * (force * inv_m + g)
        omega = None
        if scene.rotation:
            torque = torque.T if dim == 3 else torque
            omega = w_half + 0.5 * dt * torque * inv_i
        if scene.damping:  # second half of the trapezoidal drag, implicit
            vel = vel / (1.0 + 0.5 * dt * scene.damping)
            omega = None if omega is None else omega / (1.0 + 0.5 * dt * scene.damping)
        return System(
            pos,
            vel,
            force,
            omega,
            torque,
            pf.result.state,
            wcs,
            wst,
            wf,
            nbrs,
            t_new,
            pos_lo,
            None,
            bodies,
            sys.order,
        )

    parts = StepParts(maybe_rebuild, particle_forces, wall_forces, wrap, disp)
    if scene.integrator == "quasistatic":
        from dem_jax import quasistatic

        step = quasistatic.make_step(scene, parts)
    return Simulation(scene, init, step, nfns, parts)


# --------------------------------------------------------------------------- diagnostics


def _spring_energy(params, state: creep.CreepState, vector: bool):
    """Energy stored in the springs of a batch of elements (J): f^2/(2 k_M) + sum k_i u_i^2/2
    (linear scheme: k u^2/2). Leaves in the contacts layout (unit / component axes first)."""
    f2 = ct.dot(state.f, state.f) if vector else state.f**2
    uk = state.u_k
    uk2 = [ct.dot(uk[i], uk[i]) if vector else uk[i] ** 2 for i in range(uk.shape[0])]
    if isinstance(params, creep.LinearParams):
        return jnp.sum(0.5 * params.k * uk2[0])
    kk = jnp.asarray(params.k_kelvin)  # (N,) shared or (S, P, N) per slot
    e = f2 / (2.0 * params.k_maxwell) + sum(0.5 * kk[..., i] * uk2[i] for i in range(len(uk2)))
    return jnp.sum(e)


def energies(scene: Scene, material: Material, sys: System) -> dict:
    """Kinetic (translation + rotation) and elastic (spring) energy, J. Particle pairs of a full
    list are stored from both sides, so their spring energy is halved (a half list: once).
    Per-particle fields are mixed per slot as in the step (empty slots hold zero state, so
    their mixed values do not matter)."""
    mass = sys.particles.mass
    ke = 0.5 * jnp.sum(mass[:, None] * sys.vel**2)
    if scene.rotation:
        inertia = sys.particles.inertia
        w2 = jnp.sum(sys.omega**2, axis=-1) if scene.dim == 3 else sys.omega**2
        ke = ke + 0.5 * jnp.sum(inertia * w2)
    normal, shear = material.normal, material.shear
    if scene.heterogeneous:  # per-particle fields: the per-slot mixed values
        jt = sys.nbrs.idx.T
        j = jnp.where(jt < scene.n, jt, 0)

        def mix(p):
            return jax.tree_util.tree_map(lambda a: _harmonic(a[None, :], a[j]), p)

        normal = mix(normal)
        shear = mix(shear) if scene.shear else None
    half = 1.0 if scene.half_list else 0.5
    pe = half * _spring_energy(normal, sys.contacts.normal, False)
    if scene.shear:
        pe = pe + half * _spring_energy(shear, sys.contacts.shear, True)
    if scene.walls:
        pe = pe + _spring_energy(material.wall_normal, sys.wall_contacts.normal, False)
        if scene.shear:
            pe = pe + _spring_energy(material.wall_shear, sys.wall_contacts.shear, True)
    return {"kinetic": ke, "elastic": pe}
