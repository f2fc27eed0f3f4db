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
  element's shear force is set to the cap along its own direction, and the Kelvin displacements
  keep the values of the step as computed (advanced under the uncapped trial force: they are
  not re-driven by the capped force). Without friction the shear force is uncapped. Known
  limitation: driving the Kelvin units by the capped force (a force-driven update on slip) is
  the more physical rule and is not implemented yet.

Sign convention: ``n`` points from body i to body j; the force on i is
``-f_n n + f_t`` where ``f_t`` is the shear element force for the displacement of j relative
to i (eq. 17's reaction on j is ``-f_t``).

Layout (structure of arrays): a batch of contacts has shape ``B`` (``(S, P)``: slot-major
particle slots, or ``(W, P)``: walls); vectors carry their component axis first,
``(dim,) + B``, and Kelvin states their unit axis first, ``(N,) + B`` / ``(N, dim) + B``. Dot
products, norms and sums over units are written out component by component: on XLA:CPU a
reduction over a small trailing axis compiles to a slow loop, while these stay fused
elementwise arithmetic (the pieces of the step are timed in
benchmarks/results/engine_profile.md). The components are taken apart once per array
(:func:`components`), not sliced per use, which keeps reverse mode from building a full-size
zero-filled array per slice. Sums over the slot axis are :func:`dem_jax.neighbors.own_sum`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dem_jax import creep
from dem_jax.fusion import materialize


class ContactState(NamedTuple):
    """Creep history of a batch of contacts (batch shape ``B``).

    delta: previous overlap, m, shape B.
    normal: :class:`creep.CreepState` with f B, u_k (N,) + B.
    shear: :class:`creep.CreepState` with f (dim,) + B, u_k (N, dim) + B; ``None`` without shear.
    """

    delta: jax.Array
    normal: creep.CreepState
    shear: creep.CreepState | None


def init_contacts(
    batch: tuple, n_normal: int, n_shear: int | None, dim: int, dtype
) -> ContactState:
    """All contacts at rest. ``n_shear=None`` allocates no shear state."""
    z = jnp.zeros(batch, dtype)
    normal = creep.CreepState(z, jnp.zeros((n_normal,) + batch, dtype))
    shear = None
    if n_shear is not None:
        shear = creep.CreepState(
            jnp.zeros((dim,) + batch, dtype), jnp.zeros((n_shear, dim) + batch, dtype)
        )
    return ContactState(z, normal, shear)


def reset(state: ContactState, keep) -> ContactState:
    """Zero every contact where ``keep`` (shape B, the trailing axes of every leaf) is False."""
    return jax.tree_util.tree_map(lambda x: jnp.where(keep, x, 0.0), state)


_UNIT_AXES = creep.CreepState(0, 1)  # batch axis of f and of u_k (behind the unit axis)


def scalar_step(coeffs, state: creep.CreepState, du, per_contact: bool, lead: int = 0):
    """:func:`creep.step` as a scalar law over every element of ``du``.

    ``du`` has ``lead`` component axes (0 normal, 1 shear) before the contact batch axes B.
    Shared coefficients broadcast directly; per-contact ones (leaves with leading axes B) are
    mapped with ``jax.vmap`` over B, and shared across the components.
    """
    if not per_contact:
        return creep.step(coeffs, state, du)
    fn = creep.step
    for _ in range(du.ndim - lead):
        fn = jax.vmap(fn, in_axes=(0, _UNIT_AXES, 0), out_axes=(_UNIT_AXES, 0))
    for _ in range(lead):
        fn = jax.vmap(fn, in_axes=(None, _UNIT_AXES, 0), out_axes=(_UNIT_AXES, 0))
    return fn(coeffs, state, du)


def components(x, axis: int = 0) -> tuple:
    """The components of ``x`` along ``axis``, as a tuple (a tuple or list is returned as is).

    One ``unstack`` per array instead of one slice per use: in reverse mode the unstack
    transposes to one ``stack`` of the cotangents, while each slice ``x[c]`` transposes to a
    zero-filled copy of the whole array with one component set, added to the others
    (benchmarks/results/gradient_bench_lattice.md)."""
    if isinstance(x, (tuple, list)):
        return tuple(x)
    return jnp.unstack(x, axis=axis)


def dot(a, b):
    """Sum over the leading component axis, written out: (dim,) + X, (dim,) + X -> X.

    ``a`` and ``b`` are stacked arrays or tuples of components (:func:`components`)."""
    a, b = (components(a),) * 2 if b is a else (components(a), components(b))
    out = a[0] * b[0]
    for c in range(1, len(a)):
        out = out + a[c] * b[c]
    return out


def _to_plane(x, n):
    """Project vectors x ((dim,) + B, or (N, dim) + B) onto the plane normal to n ((dim,) + B,
    or its components), keeping their length (the history turns with the contact).

    The rescale sqrt(|x|^2 / |x_proj|^2) = 1 / sqrt(1 - (x.n / |x|)^2) is applied only while x
    lies within 45 degrees of the plane (|x_proj|^2 > |x|^2 / 2); otherwise (x = 0, x along
    n, or any x more than 45 degrees out of the plane, which a physical history cannot be: it
    turns by the contact's rotation in one step, a tiny angle) the projection is returned
    unscaled. This keeps the value and the gradient bounded: the rescale's derivative grows as
    scale^3 / |x|, and a round-off-sized history (|x| ~ 1e-25 m at a head-on contact) pointing
    along n gave gradients of 1e35 (tests/test_stability.py). Scale 1 (not 0) where x = 0 keeps
    the gradient right there: a head-on contact (zero tangential velocity and history) passes
    d(history) on to the next step, so d(loss)/d(v_t) matches finite differences; scale 0
    dropped it every step."""
    n = components(n)
    axis = 0 if x.ndim == n[0].ndim + 1 else 1
    comps = components(x, axis)
    along = sum(xc * nc for xc, nc in zip(comps, n, strict=True))
    proj = [xc - along * nc for xc, nc in zip(comps, n, strict=True)]
    old2 = sum(xc * xc for xc in comps)
    new2 = sum(pc * pc for pc in proj)
    ok = (new2 > 0.5 * old2) & (old2 > 0)  # turned by < 45 degrees: see the docstring
    scale = jnp.where(ok, jnp.sqrt(jnp.where(ok, old2 / jnp.where(ok, new2, 1.0), 1.0)), 1.0)
    return jnp.stack([pc * scale for pc in proj], axis=axis)


class PairResult(NamedTuple):
    force: jax.Array  # (dim,) + B, N, on body i
    f_t: jax.Array | None  # (dim,) + B, N, shear part of ``force``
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
    fade=None,
) -> PairResult:
    """Forces of a batch of contacts and their new creep state.

    Args:
      coeffs_n, coeffs_t: creep step coefficients (normal, shear; ``coeffs_t`` None: no shear).
      state: :class:`ContactState` at the previous step.
      n: unit normal from i to j, (dim,) + B.
      overlap: r_i + r_j - distance, m, B.
      v_rel: velocity of j's surface relative to i's at the contact point, m/s, (dim,) + B.
      active: bool B, the contact exists (overlap > 0 and slot filled).
      dt: time step, s.
      mu: Coulomb coefficient (scalar) or None for no cap.
      per_contact: coefficients carry the batch axes B (heterogeneous contacts).
      fade: None (the explicit engine), or a band (m): the *applied* shear force is the
        element's times min(overlap / fade, 1), so it goes to zero continuously as the contact
        opens instead of jumping there; the element state is kept as computed, as in tension.
        The quasi-static step uses it (:mod:`dem_jax.quasistatic`, ``FADE``).
    """
    state = reset(state, active)
    du_n = jnp.where(active, overlap - state.delta, 0.0)
    normal, f_n = scalar_step(coeffs_n, state.normal, du_n, per_contact)
    # Stored once (no-op scatters, :func:`dem_jax.fusion.materialize`): f_applied, v_t and the trial
    # shear force each feed several fusions, which XLA:CPU would otherwise each recompute them
    # in, re-reading the whole shear history (measured: benchmarks/results/engine_profile.md).
    f_applied = materialize(jnp.where(active, jnp.maximum(f_n, 0.0), 0.0))
    force = -f_applied * n
    shear, f_t = None, None
    if coeffs_t is not None:
        n_c = components(n)
        v_t = materialize(v_rel - dot(v_rel, n_c) * n)
        old = creep.CreepState(_to_plane(state.shear.f, n_c), _to_plane(state.shear.u_k, n_c))
        shear, f_t = scalar_step(coeffs_t, old, v_t * dt, per_contact, lead=1)
        f_t = materialize(f_t)
        shear = creep.CreepState(f_t, shear.u_k)
        if mu is not None:
            cap = mu * f_applied
            mag2 = dot(f_t, f_t)
            slip = mag2 > cap * cap
            f_t = f_t * jnp.where(slip, cap / jnp.sqrt(jnp.where(slip, mag2, 1.0)), 1.0)
            shear = creep.CreepState(f_t, shear.u_k)
        if fade is not None:
            f_t = f_t * jnp.clip(overlap / fade, 0.0, 1.0)
        f_t = jnp.where(active, f_t, 0.0)
        force = force + f_t
    new = reset(ContactState(jnp.where(active, overlap, 0.0), normal, shear), active)
    return PairResult(force, f_t, f_applied, new)


def cross(a, b):
    """a x b over the leading component axis: 3D (3,) + X -> (3,) + X; 2D (2,) + X -> X (z)."""
    a, b = components(a), components(b)
    if len(a) == 3:
        return jnp.stack(
            [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
        )
    return a[0] * b[1] - a[1] * b[0]


def spin_cross(w, r):
    """w x r for an angular velocity w ((3,) + X in 3D; X about z in 2D) and r ((dim,) + X)."""
    r = components(r)
    if len(r) == 3:
        return cross(w, r)
    return jnp.stack([-w * r[1], w * r[0]])
