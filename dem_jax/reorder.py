"""Particles renumbered in cell order as a flowing scene mixes them, with stable ids for users.

The step gathers partner data (``x[j]`` for the partner ``j`` of every slot); when touching
particles sit at nearby indices those gathers stay in cache. Generated packings start in cell
order (:func:`dem_jax.space.spatial_order`), but a flowing scene (the pin machine) mixes its
particles, and a random numbering costs up to 1.6x per step at 1e5 spheres
(benchmarks/results/locality.md).

With ``Scene.reorder`` the rollout (:func:`dem_jax.rollout.make_rollout`) renumbers the
particles at the start of every block of ``record_every`` steps, in the order of the neighbour
grid's cells (:func:`in_cell_order`; current index ascending within a cell, so an order that
is still intact is kept). Renumbering maps the partner ids of the neighbour list along with the
state, so the list stays valid and needs no rebuild. It is done between the blocks of steps,
not inside the step at a rebuild: there it put the whole per-particle state through the
rebuild's ``lax.cond``, which XLA:CPU then copied in every step (+30 % per step on the pin
machine, benchmarks/results/locality.md).

``System.order`` (P,) int32 holds the user id of the particle in each storage slot. The storage
order is internal: rollouts hand their measures and return their systems in user order
(:func:`in_user_order`: ``order == arange``, neighbour rows ascending as after a build), so
HDF5 / XDMF frames, per-particle fields, gradients with respect to per-particle parameters and
ensemble members all carry the ids the particles were created with. Per-particle contact
parameters (``Scene.heterogeneous``) are handed to the steps in storage order
(:func:`prepared_in_storage_order`).

Renumbering moves state only; the physics is that of any numbering (tests/test_reorder.py).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from dem_jax.neighbors import cell_order

__all__ = [
    "cell_permutation",
    "in_cell_order",
    "in_user_order",
    "inverse",
    "prepared_in_storage_order",
    "renumber",
]


def inverse(perm: jax.Array) -> jax.Array:
    """The inverse permutation of ``perm`` (P,) int32: ``inverse(perm)[perm[k]] == k``."""
    n = perm.shape[0]
    return jnp.zeros_like(perm).at[perm].set(jnp.arange(n, dtype=perm.dtype))


def cell_permutation(pos: jax.Array, grid: tuple, box, periodic) -> jax.Array:
    """Storage slots (P,) int32 in the order of the cells of ``grid`` the positions (P, dim) m
    lie in (last axis fastest, current index ascending within a cell): what
    :func:`renumber` takes to put touching particles at nearby indices."""
    return cell_order(pos, grid, np.asarray(box, float), periodic).order


def _new_ids(ids: jax.Array, new_id: jax.Array) -> jax.Array:
    """Partner ids (any shape) through the map ``new_id`` (P,); the sentinel P stays P."""
    n = new_id.shape[0]
    return jnp.concatenate([new_id, jnp.full((1,), n, new_id.dtype)])[ids].astype(ids.dtype)


def _remap_rev(rev: jax.Array, width: int, slot_of, id_of) -> jax.Array:
    """Half-list reverse slots ``s * P + j`` (sentinel ``W P``) as ``slot_of(s, j) * P +
    id_of(j)``: the pair's new slot in its owner's row and the owner's new id."""
    n = rev.shape[0]
    valid = rev < width * n
    s, j = jnp.where(valid, rev // n, 0), jnp.where(valid, rev % n, 0)
    return jnp.where(valid, slot_of(s, j) * n + id_of(j), width * n).astype(rev.dtype)


def _sorted_rows(nbrs, contacts):
    """Neighbour rows ascending (empty slots last, as a build leaves them), every contact's
    state moved with its slot, and a half list's reverse slots pointed at the moved slots."""
    n, width = nbrs.idx.shape
    slot = jnp.broadcast_to(jnp.arange(width, dtype=jnp.int32), nbrs.idx.shape)
    idx, src = jax.lax.sort((nbrs.idx, slot), dimension=1, num_keys=1)  # ids unique per row

    def take(x):  # (..., S, P): slot s of particle p from slot src[p, s]
        return jnp.take_along_axis(x, jnp.broadcast_to(src.T, x.shape), axis=-2)

    contacts = jax.tree_util.tree_map(take, contacts)
    rev = nbrs.rev
    if rev is not None:  # slot s of owner j now sits at where[j, s]
        where = jnp.zeros_like(src).at[jnp.arange(n)[:, None], src].set(slot)
        rev = jnp.sort(_remap_rev(rev, width, lambda s, j: where[j, s], lambda j: j), axis=1)
    return dataclasses.replace(nbrs, idx=idx, rev=rev), contacts


def renumber(system, perm: jax.Array, sort_rows: bool = False):
    """``system`` (:class:`dem_jax.simulate.System`) with storage slot ``k`` holding what slot
    ``perm[k]`` held, every partner id and ``order`` renumbered with it (the neighbour list stays
    valid). ``sort_rows``: the neighbour rows then sorted ascending, as a build leaves them, so
    that each slot's gather over the particles reads memory in order.
    Fields that are None stay None; the quasi-static solver's state is not renumbered (the
    option is explicit-only)."""
    new_id = inverse(perm)

    def rows(x):  # (P, ...) per-particle leaves
        return None if x is None else x[perm]

    def cols(x):  # (..., P) slot-major contact leaves
        return jnp.take(x, perm, axis=-1)

    nb = system.nbrs
    width = nb.idx.shape[1]
    rev = None
    if nb.rev is not None:
        rev = _remap_rev(nb.rev[perm], width, lambda s, j: s, lambda j: new_id[j])
    nb = dataclasses.replace(
        nb, idx=_new_ids(nb.idx[perm], new_id), rev=rev, ref_pos=nb.ref_pos[perm]
    )
    contacts = jax.tree_util.tree_map(cols, system.contacts)
    if sort_rows:
        nb, contacts = _sorted_rows(nb, contacts)
    wall_contacts = None
    if system.wall_contacts is not None:
        wall_contacts = jax.tree_util.tree_map(cols, system.wall_contacts)
    return system._replace(
        pos=rows(system.pos),
        vel=rows(system.vel),
        force=rows(system.force),
        omega=rows(system.omega),
        torque=rows(system.torque),
        pos_lo=rows(system.pos_lo),
        contacts=contacts,
        wall_contacts=wall_contacts,
        nbrs=nb,
        particles=None
        if system.particles is None
        else type(system.particles)(*(rows(a) for a in system.particles)),
        order=rows(system.order),
    )


def in_user_order(system):
    """``system`` with every particle at the index of its user id (``order == arange``) and
    neighbour rows ascending: what measures read and rollouts return. A system without
    ``order`` (a scene without ``reorder``) is returned as it is."""
    if system.order is None:
        return system
    return renumber(system, inverse(system.order), sort_rows=True)


def in_cell_order(scene, system):
    """``system`` renumbered in the cell order of its neighbour grid (:func:`cell_permutation`)
    at its positions, for ``scene`` (:class:`dem_jax.simulate.Scene`, cell search)."""
    perm = cell_permutation(system.pos, system.nbrs.grid, scene.box, scene.periodic)
    return renumber(system, perm, sort_rows=True)


def prepared_in_storage_order(scene, prep, order: jax.Array):
    """The step coefficients ``prep`` (:class:`dem_jax.simulate.Prepared`) with the
    per-particle contact parameters of a ``heterogeneous`` scene (leading particle axis, user
    order) in storage order: slot ``k`` reads those of user id ``order[k]``. Uniform
    parameters are returned as they are."""
    if not scene.heterogeneous:
        return prep

    def take(params):
        return jax.tree_util.tree_map(lambda a: a[order], params)

    return prep._replace(normal=take(prep.normal), shear=take(prep.shear))
