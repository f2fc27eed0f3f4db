"""Contact geometry: the one home of the particle-pair and particle-wall kinematics.

Structure of arrays, as in the step (:mod:`dem_jax.contacts`): components first, slots before
particles. For a particle ``i`` and its neighbour ``j = idx[i, s]`` in slot ``s``:

    d = x_j - x_i (minimum image on periodic axes, :func:`dem_jax.space.min_image`),
    n = d / |d|,   overlap = r_i + r_j - |d|,
    arm_i = (r_i - overlap / 2) n,   arm_j = (r_j - overlap / 2) n,
    v_rel = (v_j - w_j x arm_j) - (v_i + w_i x arm_i),

the contact point at the middle of the overlap: the lever arms sum to the distance, so the
tangential forces conserve angular momentum (orbital + spin). Walls (:func:`wall_geometry`):
the overlap and normal of :func:`dem_jax.walls.geometry`, ``arm = (r - overlap / 2) n`` and
``v_rel = v_wall - (v_i + w_i x arm)``.

The functions are pure and jit-able; ``dim`` and the periodic flags are static. The step
(:func:`dem_jax.simulate.make_simulation`), the quasi-static solver (through its
``StepParts``), the pin machine's measures, the packing's overlap check and the creep test's
contacts at rest all call them.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dem_jax import contacts as ct
from dem_jax import walls as wl
from dem_jax.fusion import materialize as _store
from dem_jax.space import min_image

__all__ = ["PairGeometry", "WallGeometry", "pair_geometry", "slot_partners", "wall_geometry"]


class PairGeometry(NamedTuple):
    """Geometry of every neighbour slot, shapes with S slots and P particles.

    d: tuple of ``dim`` arrays (S, P), m: the components of x_j - x_i (minimum image, plus
      the low parts of compensated positions). normal: (dim, S, P), unit, from i to j (0 in an
      empty slot). distance: (S, P) m, |d| (0 in an empty slot). overlap: (S, P) m,
      r_i + r_j - |d| (negative for a listed pair that does not touch, 0 in an empty slot).
    ok: (S, P) bool, a filled slot at nonzero distance. active: (S, P) bool, ``ok`` and
      ``overlap > 0``. arm_i, arm_j: (dim, S, P) m, lever arms of the contact point (None
      without spins). spin_i: i's spin broadcast over the slots, (3, 1, P) in 3D, (1, P) in 2D
      (None without spins; what :func:`wall_geometry` takes). v_rel: (dim, S, P) m/s, the
      velocity of j's surface relative to i's at the contact point (None without velocities).
    """

    d: tuple
    normal: jax.Array
    distance: jax.Array
    overlap: jax.Array
    ok: jax.Array
    active: jax.Array
    arm_i: jax.Array | None
    arm_j: jax.Array | None
    spin_i: jax.Array | None
    v_rel: jax.Array | None


class WallGeometry(NamedTuple):
    """Geometry of every wall and particle: overlap (W, P) m, normal (dim, W, P) from the
    particle to the wall, arm (dim, W, P) m (None without spins), v_rel (dim, W, P) m/s the
    wall surface's velocity relative to the particle's at the contact point."""

    overlap: jax.Array
    normal: jax.Array
    arm: jax.Array | None
    v_rel: jax.Array


def slot_partners(idx: jax.Array, n: int) -> tuple[jax.Array, jax.Array]:
    """Slot-major partner indices of a neighbour list ``idx`` (P, S) padded with ``n``:
    ``(j, valid)``, both (S, P); ``j`` is 0 in an empty slot (a safe gather index)."""
    jt = idx.T
    valid = jt < n
    return jnp.where(valid, jt, 0), valid


def pair_geometry(
    pos_t,
    j,
    valid,
    radius,
    box,
    periodic,
    *,
    lo_t=None,
    vel_t=None,
    spin=None,
    store: bool = False,
) -> PairGeometry:
    """The contact geometry of every slot (module docstring).

    Args:
      pos_t: (dim, P) m, positions (components first; the high parts when compensated).
      j, valid: (S, P), partner index and filled-slot mask (:func:`slot_partners`).
      radius: (P,) m.
      box: (dim,) m, static (NumPy); periodic: tuple of ``dim`` Python bools (static).
      lo_t: (dim, P) m, the low parts of compensated positions (None: plain positions). The
        image is taken of the high difference, then the low difference is added.
      vel_t: (dim, P) m/s, velocities (None: no ``v_rel``).
      spin: angular velocities in the layout of ``System.omega``, (P, 3) in 3D, (P,) about z in
        2D (None: no spins, no arms).
      store: keep the geometry in memory in two stages (normal, overlap, active; then v_rel)
        (:func:`dem_jax.fusion.materialize`): XLA:CPU would otherwise recompute it inside each
        fusion of the contact law that reads it (benchmarks/results/engine_profile.md). Values
        are the same bit for bit either way.

    Returns:
      :class:`PairGeometry`.
    """
    dim = len(periodic)
    box = np.asarray(box, float)
    inv = np.where(np.asarray(periodic), 1.0 / box, 0.0)
    d = ct.components(pos_t[:, j] - pos_t[:, None, :])
    d = [min_image(d[c], box[c], inv[c]) if periodic[c] else d[c] for c in range(dim)]
    if lo_t is not None:  # the image of the high difference (nearly exact), plus the low one
        d_lo = ct.components(lo_t[:, j] - lo_t[:, None, :])  # one gather of all components
        d = [dc + d_lo[c] for c, dc in enumerate(d)]
    dist2 = sum(dc * dc for dc in d)
    ok = valid & (dist2 > 0)
    inv_dist = jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, dist2, 1.0)), 0.0)
    n = jnp.stack([dc * inv_dist for dc in d])  # (dim, S, P)
    r_i, r_j = radius[None, :], radius[j]
    r_sum = r_i + r_j
    distance = dist2 * inv_dist
    overlap = jnp.where(ok, r_sum - distance, 0.0)
    active = ok & (overlap > 0)
    if store:
        n, overlap, active = _store(n, overlap, active)
    arm_i = arm_j = w_i = v_rel = None
    if vel_t is not None:
        v_rel = vel_t[:, j] - vel_t[:, None, :]
    if spin is not None:
        spin = spin.T if dim == 3 else spin  # (3, P) or (P,)
        w_j = spin[:, j] if dim == 3 else spin[j]
        w_i = spin[:, None, :] if dim == 3 else spin[None, :]
        arm_i = (r_i - 0.5 * overlap) * n
        arm_j = (r_j - 0.5 * overlap) * n
        if v_rel is not None:
            v_rel = v_rel - ct.spin_cross(w_i, arm_i) - ct.spin_cross(w_j, arm_j)
    if store and v_rel is not None:
        v_rel = _store(v_rel)  # the arms are not stored: recomputed from the stored n, overlap
    return PairGeometry(tuple(d), n, distance, overlap, ok, active, arm_i, arm_j, w_i, v_rel)


def wall_geometry(walls: tuple, state, pos_t, vel_t, radius, *, lo_t=None, spin=None):
    """The contact geometry of every wall and particle (module docstring).

    Args:
      walls: the static walls; state: their :class:`dem_jax.walls.WallState`.
      pos_t, vel_t: (dim, P) m, m/s; radius: (P,) m; lo_t: (dim, P) low parts (compensated
        positions) or None; spin: the particles' angular velocities as broadcast over a slot
        axis, (3, 1, P) in 3D, (1, P) in 2D, or None (no spins, no arm).

    Returns:
      :class:`WallGeometry`.
    """
    ov, nw, vw = wl.geometry(walls, state, pos_t, radius, lo_t)
    v_rel = vw - vel_t[:, None, :]
    arm = None
    if spin is not None:
        arm = (radius[None, :] - 0.5 * ov) * nw
        v_rel = v_rel - ct.spin_cross(spin, arm)
    return WallGeometry(ov, nw, arm, v_rel)
