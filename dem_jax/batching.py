"""PyTree batching and sharding of ensembles: members stacked on a leading axis, the vmapped
rollout, and the placement of that axis over devices and processes (the overview:
:mod:`dem_jax.ensemble`; user guide: docs/ensembles.md)."""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from dem_jax.rollout import make_rollout
from dem_jax.simulate import Simulation, make_simulation

AXIS = "ensemble"  # the device-mesh axis
MEMBER_AXIS = "members"  # the vmap axis (Scene.ensemble_axis)


# --------------------------------------------------------------------------- pytree helpers


def stack(trees: Sequence) -> object:
    """Stack PyTrees of identical structure on a new leading axis."""
    return jax.tree_util.tree_map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *trees)


def member(tree, i: int):
    """Member ``i`` of a batched PyTree."""
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def broadcast(tree, b: int):
    """A shared PyTree repeated ``b`` times on a new leading axis."""
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (b,) + jnp.shape(x)), tree)


# --------------------------------------------------------------------------- the program


@functools.lru_cache(maxsize=16)
def batched(sim: Simulation) -> Simulation:
    """``sim`` rebuilt with ``Scene.ensemble_axis = MEMBER_AXIS``: inside the member ``vmap``
    the neighbour-rebuild predicate is reduced over the batch (all members rebuild together
    when any needs it), so the rebuild stays a ``lax.cond`` branch instead of a per-member
    ``select`` evaluated every step. Cached per simulation (one compile per scene)."""
    if sim.scene.ensemble_axis is not None:
        return sim
    return make_simulation(sim.scene.replace(ensemble_axis=MEMBER_AXIS))


def ensemble_rollout(
    sim: Simulation,
    measure: Callable,
    record_every: int,
    n_records: int,
    system_axis: int | None = None,
    checkpoint: bool = False,
    sync_rebuild: bool = True,
):
    """``rollout(materials, system) -> (systems, records)``, both with a leading ensemble axis.

    ``materials``: a :class:`Material` whose leaves carry a leading axis (B, ...) (see
    :func:`stack`). ``system``: shared by every member (``system_axis=None``) or batched
    (``system_axis=0``). The member function is :func:`dem_jax.rollout.make_rollout`; records
    are (B, n_records, ...). ``sync_rebuild`` (default): the members rebuild their neighbour
    lists together (:func:`batched`); False keeps the per-member predicate (a ``select``: every
    member evaluates the rebuild every step; kept for the benchmark's before/after). Not jitted:
    wrap in ``jax.jit`` (or use :func:`run_batch`).
    """
    sim = batched(sim) if sync_rebuild else sim
    one = make_rollout(sim, measure, record_every, n_records, checkpoint)
    axis = sim.scene.ensemble_axis or MEMBER_AXIS
    return jax.vmap(one, in_axes=(0, system_axis), axis_name=axis)


# --------------------------------------------------------------------------- devices


def ensemble_mesh(devices=None) -> Mesh:
    """A 1-D mesh named ``"ensemble"`` over ``devices`` (default: all of ``jax.devices()``)."""
    devs = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devs), (AXIS,))


def shard(tree, mesh: Mesh):
    """Place a batched PyTree with its leading axis split over ``mesh``'s ensemble axis.

    One process: ``jax.device_put``. Several processes (``jax.distributed``): every process
    holds the same host values and builds its own shards (``jax.make_array_from_callback``).
    """
    sharding = NamedSharding(mesh, PartitionSpec(AXIS))
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def place(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    return jax.tree_util.tree_map(place, tree)


def to_host(x) -> np.ndarray:
    """A (possibly globally sharded) array as one NumPy array on every process: shards on
    other hosts are gathered first (``multihost_utils.process_allgather``)."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)
