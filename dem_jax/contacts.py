"""The contact law lifted to DEM contacts: creep normal + creep shear, tension and Coulomb rules.

One function, :func:`pair_law`, turns the geometry and kinematics of a batch of contacts into the
forces on the first body and the new creep state. Particle–particle slots and particle–wall
contacts both use it (a wall is a body of zero radius and zero spin).

Rules the source paper leaves open, decided here:

* Normal displacement: u_n is the overlap; du_n = overlap^{t+1} - overlap^t, with the previous
  overlap stored per contact. A contact that forms (or exists at t = 0) starts at rest with
  zero previous overlap, so its first step loads it by the whole overlap.
* Tension: the element may compute f_n < 0 while the bodies still overlap (viscoelastic
  unloading). The *applied* normal force is max(f_n, 0): a contact never pulls. The element
  state is kept as computed, so the recurrence stays that of the paper while it overlaps.
* Loss: when the overlap is <= 0 (or the slot empties) every state of the contact is reset to
  rest: the contact is dropped, a new one starts from zero.
* Shear: du_t = (tangential relative velocity at the contact point) * dt. Before each step the
  stored shear force and Kelvin displacement vectors are projected onto the current contact
  plane and rescaled to their previous length, so the history turns with the contact.
* Coulomb cap (optional, coefficient mu): when |f_t| > mu * f_n(applied), the contact slips: the
  element's shear force is set to the cap along its own direction; the Kelvin displacements are
  kept (the excess displacement is taken by slip). Without friction the shear force is uncapped.

Sign convention: ``n`` points from body i to body j; the force on i is
``-f_n n + f_t`` where ``f_t`` is the shear element force for the displacement of j relative
to i (eq. 17's reaction on j is ``-f_t``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dem_jax import creep


class ContactState(NamedTuple):
    """Creep history of a batch of contacts, shapes ``B = (P, S)`` or ``(P, W)``.

    delta: previous overlap, m, shape B.
    normal: :class:`creep.CreepState` with f B, u_k B + (N,).
    shear: :class:`creep.CreepState` with f B + (dim,), u_k B + (N, dim); ``None`` without shear.
    """

    delta: jax.Array
    normal: creep.CreepState
    shear: creep.CreepState | None


def init_contacts(batch: tuple, n_normal: int, n_shear: int | None, dim: int, dtype) -> ContactState:
    """All contacts at rest. ``n_shear=None`` allocates no shear state."""
    z = jnp.zeros(batch, dtype)
    normal = creep.CreepState(z, jnp.zeros(batch + (n_normal,), dtype))
    shear = None
    if n_shear is not None:
        shear = creep.CreepState(
            jnp.zeros(batch + (dim,), dtype), jnp.zeros(batch + (n_shear, dim), dtype)
        )
    return ContactState(z, normal, shear)


def reset(state: ContactState, keep) -> ContactState:
    """Zero every contact where ``keep`` (shape B) is False."""

    def f(x):
        k = keep.reshape(keep.shape + (1,) * (x.ndim - keep.ndim))
        return jnp.where(k, x, 0.0)

    return jax.tree_util.tree_map(f, state)


def batched_step(coeffs, state: creep.CreepState, du, batch_ndim: int, per_contact: bool):
    """:func:`creep.step` over the first ``batch_ndim`` axes (the contacts) of ``state`` and ``du``.

    Coefficients are shared (``per_contact=False``) or carry the same batch axes.
    """
    fn = creep.step
    for _ in range(batch_ndim):
        fn = jax.vmap(fn, in_axes=(0 if per_contact else None, 0, 0))
    return fn(coeffs, state, du)


def _safe_norm(v, axis=-1, keepdims=False):
    sq = jnp.sum(v * v, axis=axis, keepdims=keepdims)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def _to_plane(x, n):
    """Project vectors x (B + (..., d)) onto the plane normal to n (B + (d,)), keeping |x|."""
    extra = x.ndim - n.ndim
    nn = n.reshape(n.shape[:-1] + (1,) * extra + n.shape[-1:])
    p = x - jnp.sum(x * nn, axis=-1, keepdims=True) * nn
    old, new = _safe_norm(x, keepdims=True), _safe_norm(p, keepdims=True)
    scale = jnp.where(new > 0, old / jnp.where(new > 0, new, 1.0), 0.0)
    return p * scale


class PairResult(NamedTuple):
    force: jax.Array  # B + (dim,), N, on body i
    f_t: jax.Array | None  # B + (dim,), N, shear part of ``force``
    f_n: jax.Array  # B, N, applied normal force (>= 0)
    state: ContactState


def pair_law(
    coeffs_n,
    coeffs_t,
    state: ContactState,
    n,
    overlap,
    v_rel,
    active,
    dt,
    mu=None,
    per_contact: bool = False,
) -> PairResult:
    """Forces of a batch of contacts and their new creep state.

    Args:
      coeffs_n, coeffs_t: creep step coefficients (normal, shear; ``coeffs_t`` None: no shear).
      state: :class:`ContactState` at the previous step.
      n: unit normal from i to j, B + (dim,).
      overlap: r_i + r_j - distance, m, B.
      v_rel: velocity of j's surface relative to i's at the contact point, m/s, B + (dim,).
      active: bool B, the contact exists (overlap > 0 and slot filled).
      dt: time step, s.
      mu: Coulomb coefficient (scalar) or None for no cap.
      per_contact: coefficients carry the batch axes B (heterogeneous contacts).
    """
    state = reset(state, active)
    du_n = jnp.where(active, overlap - state.delta, 0.0)
    normal, f_n = batched_step(coeffs_n, state.normal, du_n, overlap.ndim, per_contact)
    f_applied = jnp.where(active, jnp.maximum(f_n, 0.0), 0.0)
    force = -f_applied[..., None] * n
    shear, f_t = None, None
    if coeffs_t is not None:
        v_t = v_rel - jnp.sum(v_rel * n, axis=-1, keepdims=True) * n
        old = creep.CreepState(_to_plane(state.shear.f, n), _to_plane(state.shear.u_k, n))
        shear, f_t = batched_step(coeffs_t, old, v_t * dt, overlap.ndim, per_contact)
        if mu is not None:
            cap = mu * f_applied
            mag = _safe_norm(f_t)
            scale = jnp.where(mag > cap, cap / jnp.where(mag > 0, mag, 1.0), 1.0)
            f_t = f_t * scale[..., None]
            shear = creep.CreepState(f_t, shear.u_k)
        f_t = jnp.where(active[..., None], f_t, 0.0)
        force = force + f_t
    new = reset(ContactState(jnp.where(active, overlap, 0.0), normal, shear), active)
    return PairResult(force, f_t, f_applied, new)


def cross(a, b):
    """a x b for 3-vectors; in 2D (a, b of shape (..., 2)) the scalar z-component."""
    if a.shape[-1] == 3:
        return jnp.cross(a, b)
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def spin_cross(w, r):
    """w x r for an angular velocity w (3D: (..., 3); 2D: (...,) about z) and a vector r."""
    if r.shape[-1] == 3:
        return jnp.cross(w, r)
    return jnp.stack([-w * r[..., 1], w * r[..., 0]], axis=-1)
