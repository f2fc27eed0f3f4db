"""Seeded random dense packings between two plane walls, generated with the engine itself.

:func:`make_packing` builds a packing of spheres (3D) or discs (2D) in a cell that is periodic
along the first ``dim - 1`` axes and bounded by two plane walls normal to the last axis (z):

1. **Radii.** ``r_i = r (1 + p (u_i - 1/2))``, ``u_i ~ U(0, 1)``: ``p`` (``polydispersity``) is
   the relative radius spread (r_max - r_min) / r, uniform; 0 gives a monodisperse packing.
2. **Random sequential addition.** In a tall box whose height gives the solid fraction
   ``insert_fraction`` (defaults 0.30 in 3D, 0.45 in 2D, well below the RSA jamming limits
   0.38 and 0.547), particles are placed one by one, largest first, at uniformly random
   positions that overlap neither an earlier particle (minimum image sideways) nor a wall.
3. **Compression with the engine.** Linear spring-dashpot contacts (scheme ``"linear"``),
   frictionless, no shear law, no rotation, no gravity, in reduced units (mean radius 1, k = 1,
   mass r_i^dim; damping ratio about 0.35 for a pair). The bottom wall is fixed; the top wall
   (prescribed velocity, set by the host between chunks of ``chunk`` steps) moves down at
   ``v_approach`` until both walls carry the load P A (A the lateral area), then holds while
   the packing relaxes (kinetic energy below 1e-2 of the elastic energy and the two wall forces
   within 10%, or 10 chunks), pushing on slowly if the load drops below P A / 2
   (``equilibrium=True`` instead: the platen is servoed to P A until the packing is static,
   kinetic energy below 1e-6 of the elastic one and both walls within 1 % of P A, or 600
   chunks: a packing at its pressure whose contact network is complete, where the calm hold
   leaves one that is still rearranging, its contact number and stiffness varying from seed
   to seed; benchmarks/results/size_study.md). P is given as
   ``pressure`` = P d^(dim-2) / k (d the mean diameter), the typical relative contact overlap
   delta/d of the compressed packing: a larger P jams faster (rearrangements take ~ d sqrt(m /
   (P d^(dim-1)))), the overlaps scale with it.
4. **Unloading** (``overlaps="remove"``). The platen is moved back up, elastically, to the small
   pressure ``final_pressure``: regula falsi on the platen position, each move followed by two
   chunks of relaxation started from rest (a quench: the barely damped low-pressure packing
   would otherwise keep the kinetic energy released by the unloading) and a reading of the mean
   wall force. It ends within 30% of the target, or when the bracket is narrower than a strain
   of ``final_pressure`` (near jamming the relaxed force keeps decaying at a fixed platen).
5. **Overlap removal** (``overlaps="remove"``). Every radius is multiplied by
   ``s = (1 - rho_max)(1 - 1e-6)``, rho_max the largest relative overlap
   (r_i + r_j - d_ij) / (r_i + r_j) of any pair, so that no two particles overlap (the pair at
   rho_max keeps a gap of 1e-6 of its radii sum, safe in float32 too). The walls are placed at
   the lowest and highest particle surface, 1e-6 r outside. No stored force: every contact of a
   test started from it forms at rest. The price: a uniform shrink by ~rho_max (~5
   ``final_pressure``) and gaps (< 2 rho_max r) at the former contacts, and a sample at zero
   stress, where the contact network is still to be built (a test loading it from rest first
   closes gaps and forms contacts: its response is not linear at small strain).

   ``overlaps="keep"`` instead returns the relaxed compressed state of step 3 (overlaps of
   ~``pressure`` d, the walls at the platen positions, overlapping the particles they touch).
   It is meant for a test that starts every contact *at rest at its present overlap*
   (:func:`dem_jax.scenes.creep_test.contacts_at_rest`): the overlaps then are the force-free
   reference state of each contact (a per-contact equivalent of the shrink), so there is no
   stored force either, but the whole contact network, wall contacts included, exists at t = 0.

Everything is deterministic for a given seed and arguments (NumPy ``default_rng`` for the
insertion; the engine's step is deterministic on a given machine). Packings are cached in
memory per process by their arguments, and on disk where the persistent cache is on
(:mod:`dem_jax.cache`: the CLI and the drivers), so a second run of the same scene does not
make its packings again; :func:`make_packing` returns copies.

Units: SI (lengths in m) for the results; the compression runs in the reduced units above and
is scaled by the mean radius at the end. The finished packing is numbered in cell order
(:func:`dem_jax.space.spatial_order`), so touching particles sit at nearby indices.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dem_jax import cache as cache_store
from dem_jax import creep
from dem_jax.capacity import GROWTH, Overflow
from dem_jax.geometry import pair_geometry, slot_partners
from dem_jax.rollout import grow, make_rollout
from dem_jax.simulate import (
    Material,
    Scene,
    energies,
    make_simulation,
    stable_dt,
)
from dem_jax.space import min_image, spatial_order
from dem_jax.walls import PlaneWall

__all__ = ["Packing", "make_packing", "slab_fraction", "pair_overlaps"]

# Relative gap left by the overlap removal (pairs and walls), see module docstring, step 4.
GAP = 1e-6
# The equilibrium hold (``equilibrium=True``, :func:`_hold_equilibrium`): static when the
# kinetic energy is below EQ_KINETIC x the elastic one and both walls carry the load within
# EQ_FORCE; the platen moves by EQ_GAIN x the force error per chunk; at most EQ_HOLD chunks.
EQ_KINETIC = 1e-6
EQ_FORCE = 0.01
EQ_GAIN = 0.5
EQ_HOLD = 600
_INSERT = {2: 0.45, 3: 0.30}  # default insertion fractions
_GUESS = {2: 0.82, 3: 0.62}  # final fractions assumed to size the lateral box for ``aspect``


@dataclass(frozen=True)
class Packing:
    """A packing at rest between two walls, no overlaps.

    pos: (P, dim) m; the last axis is z, lateral coordinates in [0, box[a]).
    radius: (P,) m.
    box: (dim,) m: the lateral periodic sides, then the wall gap H (= top - bottom).
    bottom, top: z of the two walls, m (bottom = 0).
    fraction: solid fraction of the whole cell between the walls (sum of particle volumes,
      discs' areas in 2D, over box volume).
    bulk_fraction: solid fraction of the central slab one mean diameter away from each wall
      (wall layering excluded), see :func:`slab_fraction`; equal to ``fraction`` for a cell
      thinner than four diameters.
    overlaps: "remove" (no overlaps) or "keep" (the compressed state, see the module docstring).
    info: diagnostics of the generation (steps, shrink factor, pressure reached, converged...).
    """

    pos: np.ndarray
    radius: np.ndarray
    box: tuple
    bottom: float
    top: float
    fraction: float
    bulk_fraction: float
    overlaps: str = "remove"
    info: dict = field(default_factory=dict)

    @property
    def dim(self) -> int:
        return int(self.pos.shape[1])

    @property
    def n(self) -> int:
        return int(self.pos.shape[0])

    @property
    def height(self) -> float:
        return float(self.top - self.bottom)


# --------------------------------------------------------------------------- geometry helpers


def _volume(r: np.ndarray, dim: int) -> np.ndarray:
    """Sphere volumes (3D) or disc areas (2D)."""
    return 4.0 / 3.0 * math.pi * r**3 if dim == 3 else math.pi * r**2


def _min_image(d: np.ndarray, lateral: np.ndarray) -> np.ndarray:
    """Minimum image on the lateral (periodic) axes of displacements d (..., dim); the last
    axis (between the walls) is free."""
    side = np.append(lateral, 1.0)
    return min_image(d, side, np.append(1.0 / lateral, 0.0))


def pair_overlaps(pos: np.ndarray, radius: np.ndarray, lateral) -> np.ndarray:
    """Overlap r_i + r_j - d_ij (m) of every pair i < j, minimum image on the lateral axes.

    pos: (P, dim); radius: (P,); lateral: (dim - 1,) periodic sides. Returns (P (P - 1) / 2,).
    O(P^2) memory (fine up to a few thousand particles).
    """
    lateral = np.asarray(lateral, float)
    i, j = np.triu_indices(len(pos), 1)
    d = _min_image(pos[j] - pos[i], lateral)
    return radius[i] + radius[j] - np.sqrt(np.sum(d * d, axis=-1))


def slab_fraction(pos, radius, lateral, z0: float, z1: float) -> float:
    """Solid fraction of the slab z0 <= z <= z1 (exact sphere / disc sections).

    A sphere of radius r centred at c contributes pi [r^2 s - (s - c)^3 / 3] between the clipped
    limits; a disc 2 int sqrt(r^2 - (s - c)^2) ds (arcsin form).
    """
    pos, radius = np.asarray(pos), np.asarray(radius)
    dim = pos.shape[1]
    c = pos[:, -1]
    a = np.clip(z0 - c, -radius, radius)
    b = np.clip(z1 - c, -radius, radius)
    if dim == 3:
        prim = lambda s: math.pi * (radius**2 * s - s**3 / 3.0)  # noqa: E731
    else:

        def prim(s):
            x = np.clip(s / radius, -1.0, 1.0)
            return radius**2 * (x * np.sqrt(1.0 - x * x) + np.arcsin(x))

    vol = float(np.sum(prim(b) - prim(a)))
    return vol / (float(np.prod(lateral)) * (z1 - z0))


# --------------------------------------------------------------------------- step 2: insertion


def random_sequential_addition(radius, lateral, height, rng, max_tries: int = 2000):
    """Place discs/spheres of ``radius`` (in the given order) without overlap in the box
    ``lateral`` (periodic) x [0, height] (walls). Returns positions (P, dim).

    Each particle gets up to ``max_tries`` uniform random trial positions; raises RuntimeError
    (naming the fraction) if one finds no room.
    """
    radius = np.asarray(radius, float)
    lateral = np.asarray(lateral, float)
    dim = len(lateral) + 1
    pos = np.empty((len(radius), dim))
    batch = 64  # trial positions drawn at once (vectorised test)
    for i, r in enumerate(radius):
        lo = np.append(np.zeros(dim - 1), r)
        hi = np.append(lateral, height - r)
        placed = False
        for _ in range(0, max_tries, batch):
            trial = lo + (hi - lo) * rng.random((batch, dim))
            if i == 0:
                pos[0] = trial[0]
                placed = True
                break
            d = _min_image(trial[:, None, :] - pos[None, :i], lateral)
            ok = np.all(np.sum(d * d, axis=-1) >= (r + radius[:i]) ** 2, axis=1)
            if ok.any():
                pos[i] = trial[int(np.argmax(ok))]
                placed = True
                break
        if not placed:
            frac = float(np.sum(_volume(radius[:i], dim))) / (float(np.prod(lateral)) * height)
            raise RuntimeError(
                f"random sequential addition found no room for particle {i} at solid fraction "
                f"{frac:.3f}; lower packing.insert_fraction"
            )
    return pos


# --------------------------------------------------------------------------- step 3: compression


def _compress(pos, radius, lateral, height, cfg: dict, dtype):
    """Compress the insertion (reduced units), then unload unless ``cfg["keep"]``; see the
    module docstring, steps 3 and 4.

    Returns (positions, top wall z, info).
    """
    dim = pos.shape[1]
    mass = radius**dim
    k, c = 1.0, 0.5  # damping ratio c / (2 sqrt(k m / 2)) ~ 0.35 for an equal pair
    law = creep.LinearParams(k=k, c=c)
    area = float(np.prod(lateral))
    f_high = cfg["pressure"] * k / 2.0 ** (dim - 2) * area  # P = pressure k / d^(dim-2), d = 2
    v_a, chunk, max_steps = cfg["v_approach"], cfg["chunk"], cfg["max_steps"]
    ez = np.eye(dim)[-1]
    walls = (
        PlaneWall(normal=tuple(ez), origin=(0.0,) * dim),
        PlaneWall(normal=tuple(-ez), origin=tuple(height * ez)),  # prescribed, set by the host
    )
    r_max = float(np.max(radius))
    skin = 0.3
    # a dense strip of 3 cells (side 2 r_max + skin) holds at most ~0.9 of its volume / v_min
    side = 2.0 * r_max + skin
    v_min = float(np.min(_volume(radius, dim)))
    cell_cap = int(math.ceil(0.9 * 3.0 * side**dim / v_min)) + 2
    scene = Scene(
        dim=dim,
        box=tuple(float(x) for x in lateral) + (float(height),),
        periodic=(True,) * (dim - 1) + (False,),
        radius=radius,
        mass=mass,
        inertia=0.4 * mass * radius**2,
        dt=1.0,
        scheme="linear",
        rotation=False,
        shear=False,
        walls=walls,
        capacity=16 if dim == 3 else 10,
        skin=skin,
        cell_capacity=cell_cap,
    )
    material = Material(normal=law, wall_normal=law)
    scene = scene.replace(dt=0.8 * stable_dt(scene, material))

    def measure(mat, s):
        rad_j = s.particles.radius
        e = energies(scene, mat, s)
        # largest relative pair overlap (r_i + r_j - d) / (r_i + r_j) over the listed pairs
        j, valid = slot_partners(s.nbrs.idx, scene.n)
        g = pair_geometry(s.pos.T, j, valid, rad_j, scene.box, scene.periodic)
        rho = jnp.where(g.ok, g.overlap / (rad_j[None, :] + rad_j[j]), -jnp.inf)
        return {
            "f_bottom": -s.wall_force[0, -1],
            "f_top": s.wall_force[1, -1],
            "kinetic": e["kinetic"],
            "elastic": e["elastic"],
            "rho_max": jnp.max(rho),
        }

    sim = make_simulation(scene)
    system = sim.init(jnp.asarray(pos, dtype), jnp.zeros(pos.shape, dtype), material)
    n_rec = 4  # records per chunk, averaged for the force readings
    roll = jax.jit(make_rollout(sim, measure, chunk // n_rec, n_rec))
    goal = _Targets(
        v_approach=v_a,
        keep=cfg["keep"],
        f_high=f_high,
        f_low=f_high * cfg["final_pressure"] / cfg["pressure"],
        narrow=cfg["final_pressure"] * height,
        k_guess=f_high / (cfg["pressure"] * height),
        t_chunk=(chunk // n_rec) * n_rec * scene.dt,
        equilibrium=cfg["equilibrium"],
    )
    ph = _Phase(v=-v_a)
    steps, grown, history = 0, 0, {}
    while steps < max_steps and ph.name not in ("done", "unsettled"):
        wv = system.walls.velocity.at[1, -1].set(ph.v)
        system = system._replace(walls=system.walls._replace(velocity=wv))
        new, rec = roll(material, system)
        if bool(new.nbrs.overflow):  # rare: grow, repeat the chunk, contact history kept
            over = Overflow.of(new.nbrs, sim.scene.capacity)
            sizes = GROWTH.next(over, grown, where="in the packing's compression")
            sim, system = grow(sim, system, *sizes)
            roll = jax.jit(make_rollout(sim, measure, chunk // n_rec, n_rec))
            grown += 1
            continue
        system, steps = new, steps + chunk
        last = {key: float(val[-1]) for key, val in rec.items()}
        rd = _Reading(
            f_top=last["f_top"],
            f_bottom=last["f_bottom"],
            f_mean=0.5 * float(np.mean(rec["f_top"]) + np.mean(rec["f_bottom"])),
            calm=last["kinetic"] < 1e-2 * max(last["elastic"], 1e-300),
            z=float(system.walls.origin[1, -1]),
            still=last["kinetic"] < EQ_KINETIC * max(last["elastic"], 1e-300),
        )
        history[ph.name] = steps
        ph, quench = _advance(ph, rd, goal)
        if quench:  # relax chunks start from rest: the low-pressure packing is barely damped,
            system = system._replace(vel=jnp.zeros_like(system.vel))  # its kinetic energy
            # would blur the force reading
    converged = ph.name == "done"
    info = {
        "steps": steps,
        "hold_chunks": ph.held,
        "phase_steps": history,
        "unload_iterations": len(ph.points),
        "pressure_mean": rd.f_mean / f_high * cfg["pressure"],
        "chunk_steps": chunk,
        "dt_reduced": scene.dt,
        "converged": converged,
        "pressure_top": rd.f_top / f_high * cfg["pressure"],
        "pressure_bottom": rd.f_bottom / f_high * cfg["pressure"],
        "residual_overlap": last["rho_max"],
        "kinetic_to_elastic": last["kinetic"] / max(last["elastic"], 1e-300),
    }
    if ph.name == "unsettled":
        warnings.warn(
            f"packing: not static after {EQ_HOLD} hold chunks (packing.equilibrium): kinetic "
            f"energy {info['kinetic_to_elastic']:.2g} of the elastic one (static: < "
            f"{EQ_KINETIC:g}), walls at {info['pressure_top'] / cfg['pressure']:.3f} and "
            f"{info['pressure_bottom'] / cfg['pressure']:.3f} x the pressure; the packing is "
            "used as it is",
            stacklevel=3,
        )
    elif not converged:
        warnings.warn(
            f"packing: compression did not finish within {max_steps} steps (phase {ph.name}); "
            "raise packing.max_steps",
            stacklevel=3,
        )
    return np.asarray(system.pos, float), float(system.walls.origin[1, -1]), info


class _Targets(NamedTuple):
    """The constants of a compression (reduced units): the approach speed, ``keep`` (no
    unloading), the high and low wall forces, the platen-bracket width that ends the unloading
    (a strain of final_pressure), the stiffness guess of the first unloading move and the
    duration of one chunk."""

    v_approach: float
    keep: bool
    f_high: float
    f_low: float
    narrow: float
    k_guess: float
    t_chunk: float
    equilibrium: bool = False


class _Phase(NamedTuple):
    """The host state of the compression between chunks: ``name`` "approach" | "hold" |
    "unload" | "done"; ``v`` the platen velocity of the next chunk; ``held`` the hold chunks so
    far; ``relax`` the relax chunks since the platen last moved; ``points`` the unloading's
    (platen z, relaxed mean wall force)."""

    name: str = "approach"
    v: float = 0.0
    held: int = 0
    relax: int = 0
    points: tuple = ()


class _Reading(NamedTuple):
    """What a chunk ends with: the walls' forces (N, last record; ``f_mean`` the mean of both
    over the chunk's records), ``calm`` (kinetic < 1 % of the elastic energy), the platen z."""

    f_top: float
    f_bottom: float
    f_mean: float
    calm: bool
    z: float
    still: bool = False  # kinetic < EQ_KINETIC x the elastic energy (the equilibrium hold)


def _advance(ph: _Phase, rd: _Reading, goal: _Targets) -> tuple[_Phase, bool]:
    """One step of the compression's state machine after a chunk: the next state, and whether
    the next chunk starts from rest (a quench before a force reading).

    approach (platen at -v_a) until the packing carries the high load (top >= 1, bottom >= 0.5
    of it); hold (relax; push on at 0.2 v_a if it gives way) until calm with top and bottom
    within 10 % (or 10 chunks); then done (``keep``) or unload: move the platen to the next
    z in one chunk, relax two chunks from rest, read the force, until the mean force is within
    30 % of the low target (and top and bottom agree within 30 % of it) or the bracket is
    narrower than ``goal.narrow``.
    """
    ft, fb = rd.f_top / goal.f_high, rd.f_bottom / goal.f_high
    if ph.name == "approach":
        if ft >= 1.0 and fb >= 0.5:
            return ph._replace(name="hold", v=0.0), False
        return ph, False
    if ph.name == "hold" and goal.equilibrium:
        return _hold_equilibrium(ph, rd, goal), False
    if ph.name == "hold":
        held, v = ph.held + 1, (-0.2 * goal.v_approach if ft < 0.5 else 0.0)
        settled = v == 0.0 and ((rd.calm and abs(fb / ft - 1.0) < 0.1) or held >= 10)
        if not settled:
            return ph._replace(held=held, v=v), False
        if goal.keep:
            return ph._replace(name="done", held=held, v=v), False
        ph = ph._replace(name="unload", held=held, v=v, relax=2)  # read this chunk at once
    if ph.relax < 2:
        return ph._replace(relax=ph.relax + 1, v=0.0), True
    points = ph.points + ((rd.z, rd.f_mean),)
    loaded = [p[0] for p in points if p[1] > goal.f_low]
    free = [p[0] for p in points if p[1] <= goal.f_low]
    f_low = goal.f_low
    on_target = abs(rd.f_mean - f_low) < 0.3 * f_low and abs(rd.f_top - rd.f_bottom) < 0.3 * f_low
    # near jamming the relaxed force keeps decaying slowly at a fixed platen (rearrangement),
    # so a bracket narrower than a strain of final_pressure also ends the unloading
    narrow = loaded and free and min(free) - max(loaded) < goal.narrow
    if on_target or narrow:
        return ph._replace(name="done", points=points), False
    z_goal = _next_platen_z(points, f_low, goal.k_guess)
    return ph._replace(points=points, v=(z_goal - rd.z) / goal.t_chunk, relax=0), False


def _hold_equilibrium(ph: _Phase, rd: _Reading, goal: _Targets) -> _Phase:
    """The hold of ``equilibrium=True``: the platen servoed to the high load (each chunk it
    moves by EQ_GAIN x the force error / the stiffness guess) until the packing is static
    (kinetic < EQ_KINETIC x elastic energy) with both walls within EQ_FORCE of the load, or
    EQ_HOLD chunks (then done, not converged: the caller warns)."""
    held = ph.held + 1
    err = (rd.f_mean - goal.f_high) / goal.f_high
    both = max(abs(rd.f_top - goal.f_high), abs(rd.f_bottom - goal.f_high)) / goal.f_high
    if rd.still and both < EQ_FORCE:
        return ph._replace(name="done", held=held, v=0.0)
    if held >= EQ_HOLD:
        return ph._replace(name="unsettled", held=held, v=0.0)
    dz = EQ_GAIN * err * goal.f_high / goal.k_guess  # loaded too much: dz > 0, the platen rises
    return ph._replace(held=held, v=dz / goal.t_chunk)


def _next_platen_z(points, f_target, k_guess):
    """Next platen position of the unloading: the relaxed wall force F(z) decreases with z
    (elastic unloading). Regula falsi on the bracket once there is one (bisection when the
    upper end carries no force), else a secant extrapolation from the loaded side (first step:
    stiffness ``k_guess``)."""
    loaded = [p for p in points if p[1] > f_target]
    free = [p for p in points if p[1] <= f_target]
    z_a, f_a = max(loaded) if loaded else points[-1]
    if free:
        z_b, f_b = min(free)
        if f_b < 0.1 * f_target or f_a == f_b:
            return 0.5 * (z_a + z_b)
        return z_a + (f_a - f_target) * (z_b - z_a) / (f_a - f_b)
    k = k_guess
    if len(loaded) >= 2:
        (z1, f1), (z2, f2) = sorted(loaded)[-2:]
        if f1 > f2:
            k = (f1 - f2) / (z2 - z1)
    return z_a + (f_a - f_target) / k


# --------------------------------------------------------------------------- entry point

_CACHE: dict = {}


def make_packing(
    dim: int,
    n_particles: int,
    radius: float,
    polydispersity: float = 0.0,
    seed: int = 0,
    aspect: float = 1.0,
    insert_fraction: float | None = None,
    pressure: float = 3e-3,
    final_pressure: float = 1e-5,
    overlaps: str = "remove",
    max_steps: int = 60_000,
    v_approach: float = 0.05,
    chunk: int = 200,
    cache: bool = True,
    equilibrium: bool = False,
) -> Packing:
    """A random dense packing at rest between two walls (see the module docstring).

    Args:
      dim: 2 or 3.
      n_particles: number of particles P.
      radius: mean radius r, m.
      polydispersity: relative radius spread p in [0, 1): radii uniform in r [1 - p/2, 1 + p/2].
      seed: seed of the insertion (NumPy ``default_rng``).
      aspect: wall gap / lateral side, approximately (the lateral side is sized assuming a final
        fraction of 0.62 in 3D, 0.82 in 2D).
      insert_fraction: solid fraction of the random insertion (None: 0.30 3D, 0.45 2D).
      pressure: compression load P d^(dim-2)/k, the typical relative overlap delta/d under it.
      final_pressure: ``overlaps="remove"``: unloaded to this pressure (same units) before the
        overlap removal.
      overlaps: ``"remove"`` (unload, shrink: no overlaps) or ``"keep"`` (the compressed state).
      max_steps: cap on the engine steps.
      v_approach: platen speed on the approach, mean radii per reduced time unit sqrt(m/k).
      chunk: steps per host check.
      cache: reuse a packing made earlier with the same arguments: in this process, or, where
        the persistent cache is on (:func:`dem_jax.cache.enable`, as the CLI and the drivers
        turn it on), by an earlier process with the same code (``packings/`` in the cache
        folder).
      equilibrium: hold the platen at the load ``pressure`` until the packing is static
        (module docstring, step 3) instead of until calm: False (default) keeps the packings
        of earlier versions.

    Returns:
      :class:`Packing` (copies of the cached arrays).
    """
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim}")
    if int(n_particles) != n_particles or n_particles < 2:
        raise ValueError(f"n_particles must be an integer >= 2, got {n_particles}")
    if not radius > 0:
        raise ValueError(f"radius must be > 0 (m), got {radius}")
    if not 0.0 <= polydispersity < 1.0:
        raise ValueError(f"polydispersity must be in [0, 1), got {polydispersity}")
    if not aspect > 0:
        raise ValueError(f"aspect must be > 0, got {aspect}")
    if overlaps not in ("remove", "keep"):
        raise ValueError(f"overlaps must be 'remove' or 'keep', got {overlaps!r}")
    limit = 0.38 if dim == 3 else 0.54
    phi0 = _INSERT[dim] if insert_fraction is None else float(insert_fraction)
    if not 0.0 < phi0 < limit:
        raise ValueError(
            f"insert_fraction must be in (0, {limit}) (below the random sequential addition "
            f"limit), got {phi0}"
        )
    if not 0.0 < pressure <= 0.05:
        raise ValueError(
            f"pressure (relative overlap P d^(dim-2)/k) must be in (0, 0.05], got {pressure}"
        )
    if overlaps == "remove" and not 0.0 < final_pressure < pressure:
        raise ValueError(
            f"final_pressure must be in (0, pressure = {pressure}), got {final_pressure}"
        )
    if int(chunk) < 4:
        raise ValueError(f"chunk must be >= 4 steps, got {chunk}")
    ccfg = {
        "pressure": float(pressure),
        "final_pressure": float(final_pressure),
        "keep": overlaps == "keep",
        "max_steps": int(max_steps),
        "v_approach": float(v_approach),
        "chunk": int(chunk),
        "equilibrium": bool(equilibrium),
    }
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    key = (
        dim,
        int(n_particles),
        float(radius),
        float(polydispersity),
        int(seed),
        float(aspect),
        phi0,
        tuple(sorted(ccfg.items())),
        str(dtype),
    )
    if cache and key in _CACHE:
        return _copy(_CACHE[key])
    disk = cache_store.entry("packings", key) if cache else None
    stored = cache_store.load(disk)
    if stored is not None:
        _CACHE[key] = _from_stored(*stored)
        return _copy(_CACHE[key])

    rng = np.random.default_rng(seed)
    rad = 1.0 + polydispersity * (rng.random(int(n_particles)) - 0.5)  # reduced units
    rad = np.sort(rad)[::-1].copy()  # largest first: the insertion succeeds more easily
    v_p = float(np.sum(_volume(rad, dim)))
    side = (v_p / (aspect * _GUESS[dim])) ** (1.0 / dim)
    lateral = np.full(dim - 1, side)
    if side < 2.0 * (2.0 * rad.max() + 0.3) + 1e-9:
        raise ValueError(
            f"packing: the lateral side ({side:.3g} radii) is too short for a periodic cell "
            f"(needs > {2 * (2 * rad.max() + 0.3):.3g} radii); raise n_particles or lower aspect"
        )
    h0 = v_p / (float(np.prod(lateral)) * phi0)
    pos0 = random_sequential_addition(rad, lateral, h0, rng)
    pos, top, info = _compress(pos0, rad, lateral, h0, ccfg, dtype)
    pos = pos.copy()
    pos[:, :-1] = np.mod(pos[:, :-1], lateral)
    i, j = np.triu_indices(len(rad), 1)
    rho_max = max(float(np.max(pair_overlaps(pos, rad, lateral) / (rad[i] + rad[j]))), 0.0)
    info["max_relative_overlap"] = rho_max
    if overlaps == "remove":  # step 5: a uniform shrink, then walls at the particles' extremes
        shrink = (1.0 - rho_max) * (1.0 - GAP)
        rad = rad * shrink
        bottom = float(np.min(pos[:, -1] - rad)) - GAP
        top = float(np.max(pos[:, -1] + rad)) + GAP
        pos[:, -1] -= bottom
        top -= bottom
        info["shrink"] = shrink
    info["insert_height"] = h0 * radius
    # back to SI
    pos_si, rad_si, lateral_si, h_si = pos * radius, rad * radius, lateral * radius, top * radius
    order = spatial_order(pos_si, 2.0 * float(rad_si.max()))  # numbered in cell order
    pos_si, rad_si = pos_si[order], rad_si[order]
    frac = float(np.sum(_volume(rad_si, dim))) / (float(np.prod(lateral_si)) * h_si)
    d = 2.0 * radius
    bulk = frac if h_si < 4 * d else slab_fraction(pos_si, rad_si, lateral_si, d, h_si - d)
    pk = Packing(
        pos=pos_si,
        radius=rad_si,
        box=tuple(float(x) for x in lateral_si) + (h_si,),
        bottom=0.0,
        top=h_si,
        fraction=frac,
        bulk_fraction=bulk,
        overlaps=overlaps,
        info=info,
    )
    if cache:
        _CACHE[key] = pk
        cache_store.store(disk, {"pos": pk.pos, "radius": pk.radius}, _meta(pk))
    return _copy(pk)


def _meta(p: Packing) -> dict:
    """The scalar fields of a packing, for the disk cache (:mod:`dem_jax.cache`)."""
    return {
        f.name: getattr(p, f.name) for f in dataclasses.fields(p) if f.name not in ("pos", "radius")
    }


def _from_stored(arrays: dict, meta: dict) -> Packing:
    return Packing(pos=arrays["pos"], radius=arrays["radius"], **dict(meta, box=tuple(meta["box"])))


def _copy(p: Packing) -> Packing:
    return dataclasses.replace(p, pos=p.pos.copy(), radius=p.radius.copy(), info=dict(p.info))
