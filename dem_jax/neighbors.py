"""Verlet neighbour lists with fixed per-particle slots (full or half), cell or all-pairs search.

A :class:`NeighborList` holds, for each of the ``P`` particles, ``S`` slots of partner ids
(``idx``, shape ``(P, S)``, int32). A *full* list (the default) has a pair ``(i, j)`` in row
``i`` and in row ``j``, so a force loop over the slots needs no scatter. A *half* list
(``half=True``) has it once, in the row of its owner (:func:`halve`: the particle that saw its
partner in the upper half space when the pair was first listed; the owner is kept over
rebuilds), on ``W = ceil(capacity / 2)`` slots, and ``rev`` (P, W) tells every particle where
its other pairs are held, so the reaction is a gather (:func:`partner_sum`), not a scatter.
Empty slots hold the sentinel ``P``. Within a row the partners are in ascending id order, empty
slots last, so the result is deterministic and does not depend on the search method.

Two particles are neighbours when (eq. N1)

    |d_ij| < r_i + r_j + cutoff_pad,    d_ij = x_j - x_i   (minimum image on periodic axes),

with ``cutoff_pad`` the Verlet skin (m; 0 means exact contact). A list built at positions
``x_ref`` stays valid (contains every touching pair) while every particle has moved less than
``cutoff_pad / 2`` from ``x_ref`` (minimum image) and the radii have not grown: ``update``
rebuilds under :func:`jax.lax.cond` only when that is violated.

Fixed capacities (static shapes, jax-md style): ``capacity = S`` slots per particle, and for the
cell method ``cell_capacity``, the most particles read from one *strip* (see below). Whenever a
build meets more than that (or a radius above ``r_max``, for which the cells are too small),
``overflow`` becomes True and stays True (sticky) until the host re-allocates. A pair is never
dropped without the flag being set. ``max_count`` / ``max_cell_count`` report what the last
build met, to size a new allocation::

    if nl.overflow:   # on the host, between jitted chunks
        nl = fns.allocate(pos, radius, capacity=int(nl.max_count) + 2,
                          cell_capacity=int(nl.max_cell_count) + 4)

Method ``"cell"`` (cost and memory linear in ``P``). A uniform grid whose cells have side
``>= range = 2 r_max + cutoff_pad`` on the first ``dim - 1`` axes and ``>= range / 2`` on the
last axis (sides enlarged by a relative 1e-3 so that float32 rounding cannot put two neighbours
further apart in cell coordinates than the stencil reaches). Particles are sorted by cell id
(one int32 sort of the key ``cell * P + id``). A *strip* is a run of 5 consecutive cells along
the last axis in one row of cells; in sorted order it is one contiguous range, so each particle
reads, for each of the ``3^(dim-1)`` rows around its own, one window of ``cell_capacity``
entries with a contiguous (slice) gather: ``P * 3^(dim-1) * cell_capacity`` candidate tests,
about 17% fewer than 27 cells of side ``range`` and with far less padding than a fixed
per-cell capacity. On a periodic last axis each row is stored twice in a row, so that a strip
that wraps round the box is still contiguous. Periodic axes with few cells visit each
neighbouring row or cell once (no candidate is seen twice). The hits are packed into 32-bit
words, slot ``s`` takes the ``s``-th hit (running popcount + bit search) and the row is then
sorted by id. On a free (non-periodic) axis particles may lie outside ``[0, L)``: their cell
coordinate is clamped to the first/last layer of cells (clamping never moves two particles
further apart in cell coordinates, so no pair is lost; only the edge cells get fuller). On a
periodic axis positions are folded into the box for the cell search only (``ref_pos`` is the
position as given). XLA:CPU notes that shaped this (the stages are timed by
benchmarks/bench_neighbors.py, benchmarks/results/neighbor_stages.md): row gathers ``x[idx]``
of ``(P, K, 3)`` are much slower than 1-D or slice gathers, ``argsort`` slower than a
one-operand int32 sort, and a per-candidate ``top_k``/``sort`` costs more than the whole search.

Method ``"all_pairs"``: the ``(P, P)`` distance matrix, O(P^2) time and memory; the reference
for small systems and tests.

Units: positions, radii, box, ``cutoff_pad``, ``r_max`` in m. Float32 and float64 positions both
work (the arithmetic is done in the dtype of ``pos``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dem_jax.capacity import CapacityError, Overflow
from dem_jax.fusion import materialize
from dem_jax.space import check_geometry, displacement_fn, min_image, wrap_fn

__all__ = [
    "METHODS",
    "NeighborFns",
    "NeighborList",
    "halve",
    "match_slots",
    "neighbor_list",
    "partner_sum",
    "slot_sum",
]

METHODS = ("cell", "all_pairs")

# Relative enlargement of the cell side over the interaction range: float32 cell coordinates
# x * n / L carry an absolute error of a few n * eps; 1e-3 covers n up to ~2000 cells per axis.
_CELL_MARGIN = 1e-3
# Automatic cell_capacity: the largest strip occupancy at allocation, plus 2 + 25%.
_CELL_SLACK = 2
_CELL_SLACK_FRACTION = 0.25
# Cells per interaction range along the last axis (the strip axis): a strip spans
# 2 _SUBDIV + 1 cells, (2 + 1/_SUBDIV) ranges.
_SUBDIV = 2
# Sort cell ids packed with particle ids into one int32 key while n_cells * P stays below this
# (then int64 when x64 is on, else a two-operand sort). Tests lower it to reach the fallbacks.
_PACKED_KEY_LIMIT = 2**31


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class NeighborList:
    """Fixed-capacity full neighbour list (a PyTree).

    Attributes:
      idx: partner ids, int32 ``(P, S)``; row ``i`` lists its partners in ascending id order,
        then the sentinel ``P`` in the empty slots. ``S`` (= capacity) is its static width.
      ref_pos: positions at the last build, m, ``(P, dim)`` (dtype of the positions given to
        ``allocate``).
      overflow: bool scalar, sticky: True once any build met more than ``S`` partners for one
        particle, more than ``cell_capacity`` particles in one strip, or a radius above
        ``r_max``. The list may then be incomplete; re-allocate on the host.
      n_builds: int32 scalar, number of builds since allocation (allocation's build counts 1).
      max_count: int32 scalar, the largest number of partners any particle had at the last
        build (a lower bound when a strip overflowed).
      max_cell_count: int32 scalar, the most particles any strip (5 cells along the last
        axis, see the module docstring) held at the last build (0 for ``all_pairs``).
      rev: None (a full list), or for a *half* list (``half=True`` in :func:`neighbor_list`)
        int32 ``(P, W)``: the pairs of particle ``i`` that its partner owns, each as the flat
        index ``s * P + j`` of its slot ``s`` in the owner ``j``'s row of ``idx`` (slot-major
        ``(W, P)`` arrays flattened), the sentinel ``W * P`` in empty slots; ``idx`` is then
        ``(P, W)`` and lists the partners ``i`` owns only (:func:`halve`), ascending.
      cell_capacity: static int, particles read per strip (0 for ``all_pairs``).
      grid: static tuple of ints, cells per axis (empty for ``all_pairs``).
    """

    idx: jax.Array
    ref_pos: jax.Array
    overflow: jax.Array
    n_builds: jax.Array
    max_count: jax.Array
    max_cell_count: jax.Array
    rev: jax.Array | None = None
    cell_capacity: int = dataclasses.field(default=0, metadata=dict(static=True))
    grid: tuple[int, ...] = dataclasses.field(default=(), metadata=dict(static=True))

    @property
    def capacity(self) -> int:
        """Slots per particle of the search: ``S`` (full list), ``2 W`` (half list)."""
        return self.idx.shape[1] * (1 if self.rev is None else 2)


class NeighborFns(NamedTuple):
    """The functions returned by :func:`neighbor_list`.

    Attributes:
      allocate: ``allocate(pos, radius, capacity=None, cell_capacity=None) -> NeighborList``;
        host side (not jit-able), validates the input, sizes the static parts from the data and
        builds once. Raises :class:`dem_jax.capacity.CapacityError` (a ValueError) if that first
        build overflows.
      update: ``update(pos, radius, nl) -> NeighborList``; rebuilds only when some particle
        moved more than ``cutoff_pad / 2`` since ``nl.ref_pos``.
      build: ``build(pos, radius, nl) -> NeighborList``; rebuilds unconditionally.

    ``update`` and ``build`` are pure and already wrapped in :func:`jax.jit` (so eager calls
    and ``allocate`` share one compiled version); they trace into an enclosing
    ``jit``/``scan``/``vmap`` like any function.
    """

    allocate: Callable[..., NeighborList]
    update: Callable[[jax.Array, jax.Array, NeighborList], NeighborList]
    build: Callable[[jax.Array, jax.Array, NeighborList], NeighborList]


# ----------------------------------------------------------------------------- helpers


def _within(d2: jax.Array, ri: jax.Array, rj: jax.Array, pad: jax.Array) -> jax.Array:
    """Neighbour criterion (eq. N1) on squared distances: ``d2 < (ri + rj + pad)^2``."""
    cut = ri + rj + pad
    return d2 < cut * cut


def _take(arr: jax.Array, idx: jax.Array) -> jax.Array:
    """``arr[idx]`` for indices known to be in range (no negative-index or clamping code)."""
    return arr.at[idx].get(mode="promise_in_bounds", wrap_negative_indices=False)


def _take_along_rows(arr: jax.Array, idx: jax.Array) -> jax.Array:
    """``take_along_axis(arr, idx, axis=1)`` for in-range ``idx``, as one flat 1-D gather."""
    rows = jnp.arange(arr.shape[0], dtype=jnp.int32)[:, None] * arr.shape[1]
    return _take(arr.reshape(-1), rows + idx)


def _sort_rows(x: jax.Array) -> jax.Array:
    """Sort each row of a small-width int array ``(P, S)`` ascending.

    By rank: two fused ``(P, S, S)`` passes (compare-count, then place); ties (the sentinel)
    keep their slot order. Faster on XLA:CPU than ``jnp.sort`` at these widths (S ~ 8-16), and
    as fast as a sorting network over the columns with far fewer kernels.
    """
    s = jnp.arange(x.shape[1], dtype=jnp.int32)
    before = (x[:, None, :] < x[:, :, None]) | (
        (x[:, None, :] == x[:, :, None]) & (s[None, None, :] < s[None, :, None])
    )
    rank = materialize(jnp.sum(before, axis=2, dtype=jnp.int32))  # (P, S), a permutation per row
    return jnp.sum(jnp.where(rank[:, None, :] == s[None, :, None], x[:, None, :], 0), axis=2)


def _upper(d: jax.Array) -> jax.Array:
    """``d`` (..., dim) lies in the upper half space, lexicographically from the last axis
    (z > 0, or z = 0 and y > 0, ...); for ``d = 0`` False. Exactly one of ``d``, ``-d`` is
    upper when ``d != 0``."""
    up = jnp.zeros(d.shape[:-1], bool)
    for a in range(d.shape[-1]):  # the last axis decides last: it overrides
        up = jnp.where(d[..., a] != 0, d[..., a] > 0, up)
    return up


def halve(
    idx: jax.Array, d: jax.Array, width: int, previous: jax.Array | None = None
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """A full list ``idx`` (P, S) as a half list of ``width`` W slots: ``(owned, rev, count)``.

    Ownership: a pair listed in ``previous`` (an earlier half list's ``idx``, (P, W'); None:
    none) keeps its owner, so that its contact history stays in its row
    (:func:`match_slots`); a new pair goes to the particle that sees its partner in the upper
    half space (``d`` (P, S, dim), the minimum-image ``x_j - x_i`` of every slot; on a lattice
    exactly half of each particle's pairs; coincident particles: the smaller id). ``owned``
    (P, W): the partners each particle owns, ascending, sentinel ``P``; ``rev`` (P, W): the
    others, as the flat slot index ``s * P + j`` of the pair in its owner's row
    (:class:`NeighborList`), sentinel ``W * P``; ``count``: the most owned or reverse pairs of
    one particle, times 2 (the full capacity the half list needs).
    """
    n_part = idx.shape[0]
    i = jnp.arange(n_part, dtype=jnp.int32)[:, None]
    valid = idx < n_part
    j = jnp.where(valid, idx, 0)
    up = _upper(d) | (jnp.all(d == 0, axis=-1) & (i < j))
    if previous is not None:
        mine = jnp.any(previous[:, None, :] == idx[:, :, None], axis=-1)
        theirs = jnp.any(_take(previous, j) == i[:, :, None], axis=-1)
        up = mine | (~theirs & up)
    own = valid & up
    other = valid & ~own
    owned = _sort_rows(jnp.where(own, idx, n_part))[:, :width]
    hit = _take(owned, j) == i[:, :, None]  # (P, S, W): i in the owner's row
    slot = jnp.argmax(hit, axis=-1).astype(jnp.int32)
    flat = jnp.where(other & jnp.any(hit, axis=-1), slot * n_part + j, width * n_part)
    rev = _sort_rows(flat)[:, :width]
    count = 2 * jnp.maximum(jnp.max(jnp.sum(own, axis=1)), jnp.max(jnp.sum(other, axis=1)))
    return owned, rev, count.astype(jnp.int32)


def partner_sum(x: jax.Array, nl: NeighborList) -> jax.Array:
    """For each particle, the sum of the slot values ``x`` ((...,) + (W, P), slot-major, in the
    layout of ``nl.idx.T``) that its partners hold for it: the other side of a half list
    (:class:`NeighborList`), (...,) + (P,). Zero for a full list (every pair is in both rows)."""
    if nl.rev is None:
        return jnp.zeros(x.shape[:-2] + x.shape[-1:], x.dtype)
    lead = x.shape[:-2]
    flat = x.reshape((-1, x.shape[-2] * x.shape[-1]))
    rev = nl.rev.T  # (W, P)

    # One gather per component and reverse slot, summed by hand: gathering all components at
    # once, XLA:CPU lays the result out component-minor, and it runs the sum over the slots of
    # the gathered values as a reduction that took up to 3 ms per component at 64 000
    # particles (engine_profile.md). The sentinel (W * P, one past the end) reads 0 by the
    # gather's fill mode.
    def gathered(f, r):
        return f.at[rev[r]].get(mode="fill", fill_value=0)

    out = []
    for f in jnp.unstack(flat):  # not flat[c]: contacts.components
        total = gathered(f, 0)
        for r in range(1, rev.shape[0]):
            total = total + gathered(f, r)
        out.append(total)
    return jnp.stack(out).reshape(lead + x.shape[-1:])


def own_sum(x: jax.Array) -> jax.Array:
    """Per particle, the sum of its own slots: (...,) + (W, P) -> (...,) + (P,).

    ``x`` is stored once (:func:`dem_jax.fusion.materialize`) and its slots added by hand.
    ``jnp.sum`` over the slot axis compiles on XLA:CPU to a reduction whose cost grows much
    faster than its size once the array leaves the cache (15 ms per step for the force of
    97 336 spheres); without the store, XLA fuses the whole contact law into the additions and
    recomputes it (benchmarks/results/engine_profile.md)."""
    slots = jnp.unstack(materialize(x), axis=-2)  # not x[..., s, :]: contacts.components
    total = slots[0]
    for s in slots[1:]:
        total = total + s
    return total


def slot_sum(x: jax.Array, nl: NeighborList) -> jax.Array:
    """Per particle, the sum over all its pairs of a quantity the same from both sides
    (a count, a stiffness, ``n n``): its own slots plus, in a half list, the slots its partners
    hold (:func:`partner_sum`). ``x`` (...,) + (W, P) -> (...,) + (P,)."""
    own = own_sum(x)
    return own if nl.rev is None else own + partner_sum(x, nl)


def _stencil(grid: tuple[int, ...], periodic: tuple[bool, ...]) -> np.ndarray:
    """Cell offsets (M, dim) to visit: -1, 0, 1 per axis, without repeats on periodic axes.

    A periodic axis with 2 cells needs offsets {0, 1} only (-1 is the same cell as +1), one cell
    needs {0}; a free axis with one cell needs {0}.
    """
    if not grid:  # 1D: a single strip, the particle's own row
        return np.zeros((1, 0), np.int32)
    per_axis = []
    for n, p in zip(grid, periodic, strict=True):
        if n == 1:
            per_axis.append([0])
        elif p and n == 2:
            per_axis.append([0, 1])
        else:
            per_axis.append([-1, 0, 1])
    mesh = np.meshgrid(*per_axis, indexing="ij")
    return np.stack([m.reshape(-1) for m in mesh], axis=-1).astype(np.int32)


def _grid_shape(box: np.ndarray, cell_min: float, n_particles: int) -> tuple[int, ...]:
    """Cells per axis: side >= cell_min, except the last axis (side >= cell_min / _SUBDIV).

    At most about max(4 P, 4096) * _SUBDIV cells in all: coarser cells are always correct (only
    more candidates per strip); the cap keeps the tables proportional to P for dilute systems in
    large boxes.
    """
    side = cell_min * (1.0 + _CELL_MARGIN)
    sides = np.full(box.shape, side)
    sides[-1] = side / _SUBDIV
    n = np.maximum(1, np.floor(box / sides)).astype(np.int64)
    limit = max(4 * n_particles, 4096) * _SUBDIV
    while int(np.prod(n)) > limit:
        factor = (np.prod(n) / limit) ** (1.0 / len(n)) * 1.0001
        n = np.maximum(1, np.floor(n / factor)).astype(np.int64)
    return tuple(int(v) for v in n)


def _strip_mode(n_last: int, periodic_last: bool) -> str:
    """How strips run along the last axis: "clip" (free axis), "whole" (a periodic row shorter
    than a strip: the strip is the whole row), "double" (periodic: read from a doubled row)."""
    if not periodic_last:
        return "clip"
    return "double" if n_last >= 2 * _SUBDIV + 1 else "whole"


def _max_strip(counts: np.ndarray, periodic_last: bool) -> int:
    """Largest particle count in one strip (host side); ``counts`` has the grid's shape."""
    n = counts.shape[-1]
    mode = _strip_mode(n, periodic_last)
    if mode == "whole":
        return int(counts.sum(axis=-1).max())
    if mode == "double":
        total = sum(np.roll(counts, s, axis=-1) for s in range(-_SUBDIV, _SUBDIV + 1))
    else:
        padded = np.pad(counts, [(0, 0)] * (counts.ndim - 1) + [(_SUBDIV, _SUBDIV)])
        total = sum(padded[..., s : s + n] for s in range(2 * _SUBDIV + 1))
    return int(total.max())


# ----------------------------------------------------------------------------- cell-list stages
#
# The cell search as module-level stages with explicit static arguments (box, periodic, grid,
# strip width), in the order the build runs them: cell_order -> strip_table -> strip_ranges ->
# candidate_hits -> select_slots. Each is a pure jnp function, testable and timeable alone.


class CellOrder(NamedTuple):
    """Particles grouped by cell (stage 1 of the cell build); ``P`` particles.

    u: (P, dim) int32 cell coordinates; row: (P,) int32 the row of cells (all axes but the
    last) of each particle; c: (P,) int32 its cell along the last axis; ids: (P,) int32
    arange; order: (P,) int32 particle ids in cell order (ids ascending within a cell);
    start: (n_cells + 1,) int32 first sorted index of each cell; rank: (P,) int32 sorted
    position of each particle; seg, seg_len: (P,) int32 first sorted index and length of
    each particle's row.
    """

    u: jax.Array
    row: jax.Array
    c: jax.Array
    ids: jax.Array
    order: jax.Array
    start: jax.Array
    rank: jax.Array
    seg: jax.Array
    seg_len: jax.Array


def cell_coords(pos: jax.Array, grid: tuple[int, ...], box: np.ndarray, periodic) -> jax.Array:
    """Integer cell coordinates (P, dim) int32 of positions (P, dim) m, folded into the box on
    periodic axes, clamped to the first/last layer on free ones (NaN -> cell 0)."""
    n = np.asarray(grid)
    scale = jnp.asarray(n / box, dtype=pos.dtype)
    u = jnp.floor(wrap_fn(box, periodic)(pos) * scale)
    u = jnp.where(jnp.isnan(u), 0, u)  # keeps every table index in range even for NaN input
    u = jnp.clip(u, 0, jnp.asarray(n - 1, dtype=pos.dtype))
    return u.astype(jnp.int32)


def linear_cell(u: jax.Array, grid: tuple[int, ...]) -> jax.Array:
    """Row-major linear cell index of cell coordinates ``u`` (..., dim)."""
    strides = np.cumprod((grid[1:] + (1,))[::-1])[::-1]
    lin = u[..., 0] * int(strides[0])
    for a in range(1, len(grid)):
        lin = lin + u[..., a] * int(strides[a])
    return lin


def sort_by_cell(lin: jax.Array, n_cells: int) -> tuple[jax.Array, jax.Array]:
    """Permutation grouping particles by linear cell id ``lin`` (P,) (ids ascending within a
    cell), and the cell starts: ``order`` (P,) int32, ``start`` (n_cells + 1,) int32 with
    ``start[-1] == P``."""
    n_part = lin.shape[0]
    ids = jnp.arange(n_part, dtype=jnp.int32)
    if n_cells * n_part < _PACKED_KEY_LIMIT:  # one packed int32 key (faster than argsort)
        key = jax.lax.sort(lin * n_part + ids, is_stable=False)  # keys are unique
        order = jax.lax.rem(key, jnp.int32(n_part))
    elif jax.config.jax_enable_x64 and _PACKED_KEY_LIMIT > 0:
        key = lin.astype(jnp.int64) * n_part + ids
        order = jax.lax.rem(jax.lax.sort(key, is_stable=False), jnp.int64(n_part))
        order = order.astype(jnp.int32)
    else:
        order = jax.lax.sort((lin, ids), num_keys=2, is_stable=False)[1]
    counts = jnp.zeros(n_cells, jnp.int32).at[lin].add(1)
    start = jnp.concatenate([jnp.zeros((1,), jnp.int32), jnp.cumsum(counts, dtype=jnp.int32)])
    return order, start


def cell_order(pos: jax.Array, grid: tuple[int, ...], box: np.ndarray, periodic) -> CellOrder:
    """Stage 1: cells of the particles, sorted, and each one's place in its row of cells."""
    n_part, dim = pos.shape
    n_last = grid[-1]
    ids = jnp.arange(n_part, dtype=jnp.int32)
    u = cell_coords(pos, grid, box, periodic)
    row = jnp.zeros((n_part,), jnp.int32)
    for a in range(dim - 1):
        row = row * grid[a] + u[:, a]
    c = u[:, -1]
    u, row, c = materialize(u, row, c)
    order, start = sort_by_cell(row * n_last + c, int(np.prod(grid)))
    rank = jnp.zeros(n_part, jnp.int32).at[order].set(ids)  # sorted position of each id
    seg = _take(start, row * n_last)  # first sorted index of the particle's row
    seg_len = _take(start, (row + 1) * n_last) - seg
    return CellOrder(u, row, c, ids, order, start, rank, seg, seg_len)


def strip_table(
    pos: jax.Array, radius: jax.Array, co: CellOrder, mode: str, width: int
) -> tuple[jax.Array, jax.Array]:
    """Stage 2: the table the strips read from, in cell order.

    Returns ``source`` (n_src,) int32, the particle id at each table entry, and ``table``
    (dim + 1, n_src + width): rows x, (y, (z,)) r (m), padded by ``width``. For a periodic
    last axis (``mode == "double"``) every row of cells is stored twice in a row, so that a
    strip that wraps round the box is contiguous. Rows of components (SoA) because slices
    of them gather faster than rows of a (n, dim) array.
    """
    dim = pos.shape[1]
    if mode == "double":
        first = _take(co.seg, co.order) + co.ids  # 2 seg + (p - seg) for the particle at sorted p
        second = first + _take(co.seg_len, co.order)
        source = jnp.zeros(2 * pos.shape[0], jnp.int32)
        source = source.at[first].set(co.order, mode="promise_in_bounds")
        source = source.at[second].set(co.order, mode="promise_in_bounds")
    else:
        source = co.order
    table = jnp.stack(
        [jnp.pad(_take(pos[:, a], source), (0, width)) for a in range(dim)]
        + [jnp.pad(_take(radius, source), (0, width))],
        axis=0,
    )
    return source, table


def strip_ranges(
    co: CellOrder, grid: tuple[int, ...], periodic, mode: str
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Stage 3: where each particle's strips lie in the table.

    One strip per offset of the stencil over the other axes (:func:`_stencil`); strip ``m`` of
    particle ``i`` is ``table[:, lo[i, m] : lo[i, m] + n_in[i, m]]``. Returns ``lo``, ``n_in``
    (P, M) int32 and ``own`` (P,) int32, the particle's own table entry (not its own partner).
    """
    n_part, dim = co.u.shape
    n_last = grid[-1]
    u, c, start, rank = co.u, co.c, co.start, co.rank
    stencil = _stencil(grid[:-1], periodic[:-1])
    n_stencil = stencil.shape[0]
    ok = jnp.ones((n_part, n_stencil), dtype=bool)
    rn = jnp.zeros((n_part, n_stencil), jnp.int32)
    for a in range(dim - 1):
        ca = u[:, a][:, None] + jnp.asarray(stencil[:, a])[None, :]
        if periodic[a]:
            ca = jnp.where(ca < 0, ca + grid[a], jnp.where(ca >= grid[a], ca - grid[a], ca))
        else:
            ok = ok & (ca >= 0) & (ca < grid[a])
        rn = rn * grid[a] + ca
    rn, ok = materialize(jnp.where(ok, rn, 0) * n_last, ok)  # first cell of each row
    if mode == "clip":
        a0 = jnp.maximum(c - _SUBDIV, 0)[:, None]
        b0 = jnp.minimum(c + _SUBDIV + 1, n_last)[:, None]
        lo = _take(start, rn + a0)
        hi = _take(start, rn + b0)
        own = rank
    elif mode == "whole":
        lo = _take(start, rn)
        hi = _take(start, rn + n_last)
        own = rank
    else:
        wraps = c < _SUBDIV
        a0 = jnp.where(wraps, c - _SUBDIV + n_last, c - _SUBDIV)[:, None]
        b0 = a0 + 2 * _SUBDIV + 1  # in [1, 2 n_last)
        s0 = _take(start, rn)
        row_len = _take(start, rn + n_last) - s0
        lo = s0 + _take(start, rn + a0)  # = 2 s0 + (start[a0] - s0)
        hi = jnp.where(
            b0 <= n_last,
            s0 + _take(start, rn + jnp.minimum(b0, n_last)),
            s0 + row_len + _take(start, rn + jnp.maximum(b0 - n_last, 0)),
        )
        own = co.seg + rank + jnp.where(wraps, co.seg_len, 0)  # 2 seg + offset (+ row if wrapped)
    n_in = jnp.where(ok, hi - lo, 0)  # (P, M)
    lo = jnp.where(ok, lo, 0)
    return materialize(lo, n_in, own)


def candidate_hits(
    pos: jax.Array,
    radius: jax.Array,
    table: jax.Array,
    lo: jax.Array,
    n_in: jax.Array,
    own: jax.Array,
    width: int,
    box: np.ndarray,
    periodic,
    cutoff_pad: float,
) -> jax.Array:
    """Stage 4: test the candidates, (P, M, width) windows gathered as contiguous slices.

    Returns ``hit`` bool (P, M, width): entry ``w`` of strip ``m`` is a neighbour of particle
    ``i`` (eq. N1 with the minimum image on periodic axes), excluding ``i`` itself.
    """
    dim = pos.shape[1]
    dtype = pos.dtype
    inv = np.where(np.asarray(periodic), 1.0 / box, 0.0)
    win = jax.vmap(
        jax.vmap(lambda s: jax.lax.dynamic_slice(table, (jnp.int32(0), s), (dim + 1, width)))
    )(lo)  # (P, M, dim + 1, width)
    w = jnp.arange(width, dtype=jnp.int32)
    valid = (w[None, None, :] < n_in[:, :, None]) & (
        lo[:, :, None] + w[None, None, :] != own[:, None, None]
    )
    d2 = jnp.zeros(valid.shape, dtype)
    for a in range(dim):
        da = win[:, :, a, :] - pos[:, a][:, None, None]
        if periodic[a]:
            da = min_image(da, box[a], inv[a])
        d2 = d2 + da * da
    pad = jnp.asarray(cutoff_pad, dtype)
    return valid & _within(d2, radius[:, None, None], win[:, :, dim, :], pad)


def select_slots(
    hit: jax.Array, lo: jax.Array, source: jax.Array, slots: int
) -> tuple[jax.Array, jax.Array]:
    """Stage 5: slot ``s`` takes the ``s``-th hit in strip order; rows sorted by id.

    The hits are packed into 32-bit words, the word of hit ``s`` found from the running
    popcount and its bit by a 5-step binary search on popcounts of the masked word. Returns
    ``idx`` (P, slots) int32 (partners ascending, sentinel ``P`` in empty slots) and
    ``count`` (P,) int32, the hits per particle (may exceed ``slots``: overflow).
    """
    n_part, n_stencil, width = hit.shape
    n_src = source.shape[0]
    wps = -(-width // 32)  # words per strip
    if wps > 1:
        hit = jnp.pad(hit, ((0, 0), (0, 0), (0, wps * 32 - width)))
    n_words = n_stencil * wps
    hit = hit.reshape(n_part, n_words, hit.shape[-1] // wps)
    shifts = jnp.arange(hit.shape[-1], dtype=jnp.uint32)
    words = jnp.sum(hit.astype(jnp.uint32) << shifts, axis=-1, dtype=jnp.uint32)
    words = materialize(words)
    pc = jax.lax.population_count(words).astype(jnp.int32)
    running = [pc[:, 0]]
    for j in range(1, n_words):
        running.append(running[-1] + pc[:, j])
    incl = materialize(jnp.stack(running, axis=1))  # (P, NW) hits up to word j
    count = incl[:, -1]
    s = jnp.arange(slots, dtype=jnp.int32)
    jw = jnp.sum(incl[:, None, :-1] <= s[None, :, None], axis=2, dtype=jnp.int32)
    jw = materialize(jw)  # (P, S) the word holding hit s
    has = s[None, :] < count[:, None]
    word = _take_along_rows(words, jw)
    excl = _take_along_rows(incl, jw) - jax.lax.population_count(word).astype(jnp.int32)
    k = s[None, :] - excl  # rank of the hit within its word
    bit = jnp.zeros(word.shape, jnp.uint32)
    for step in (16, 8, 4, 2, 1):
        mid = bit + jnp.uint32(step)
        below = jax.lax.population_count(word & ((jnp.uint32(1) << mid) - jnp.uint32(1)))
        bit = jnp.where(below.astype(jnp.int32) <= k, mid, bit)
    if wps == 1:
        g = _take_along_rows(lo, jw) + bit.astype(jnp.int32)
    else:
        strip = jax.lax.div(jw, jnp.int32(wps))
        g = _take_along_rows(lo, strip) + (jw - strip * wps) * 32
        g = g + bit.astype(jnp.int32)
    partner = jnp.where(has, _take(source, jnp.clip(g, 0, n_src - 1)), jnp.int32(n_part))
    partner = materialize(partner)
    return _sort_rows(partner), count


def build_cell(
    pos: jax.Array,
    radius: jax.Array,
    nl: NeighborList,
    box: np.ndarray,
    periodic,
    cutoff_pad: float,
    r_max: float,
    slots: int | None = None,
):
    """The cell build: the five stages, ``slots`` partners per row (default the width of
    ``nl.idx``). Returns (max_count, max_strip, overflow, idx)."""
    grid, width = nl.grid, nl.cell_capacity
    slots = nl.idx.shape[1] if slots is None else slots
    mode = _strip_mode(grid[-1], periodic[-1])
    co = cell_order(pos, grid, box, periodic)
    source, table = strip_table(pos, radius, co, mode, width)
    lo, n_in, own = strip_ranges(co, grid, periodic, mode)
    max_strip = jnp.max(n_in)
    hit = candidate_hits(pos, radius, table, lo, n_in, own, width, box, periodic, cutoff_pad)
    idx, count = select_slots(hit, lo, source, slots)
    max_count = jnp.max(count)
    over = (max_count > slots) | (max_strip > width) | (jnp.max(radius) > r_max)
    return max_count, max_strip, over, idx


# ----------------------------------------------------------------------------- factory


def neighbor_list(
    box,
    periodic: Sequence[bool],
    capacity: int,
    cutoff_pad: float,
    r_max: float,
    method: str = "cell",
    cell_capacity: int | None = None,
    half: bool = False,
) -> NeighborFns:
    """Neighbour-list factory: returns ``NeighborFns(allocate, update, build)``.

    Args:
      box: side lengths, m, shape ``(dim,)``, concrete (static geometry).
      periodic: tuple of ``dim`` Python bools, True for a periodic axis.
      capacity: slots per particle ``S`` (default for ``allocate``; the width of ``nl.idx`` is
        what ``build``/``update`` use).
      cutoff_pad: Verlet skin, m, >= 0: pairs with ``|d| < r_i + r_j + cutoff_pad`` are listed.
      r_max: largest radius the list must handle, m, > 0 (sets the cell side
        ``>= 2 r_max + cutoff_pad``; a build that meets a larger radius sets ``overflow``).
      method: ``"cell"`` (linear cost) or ``"all_pairs"`` (O(P^2) reference).
      cell_capacity: for ``"cell"``, the most particles read from one strip of 5 cells along
        the last axis (module docstring); None: sized by ``allocate`` from the data as the
        largest strip occupancy + 2 + 25%.
      half: build *half* lists (each pair once, in the row of the particle that owns it,
        :func:`halve`; ``NeighborList.rev`` says where a particle's other pairs are), of
        ``W = ceil(capacity / 2)`` slots: the search still takes ``2 W`` partners per row.

    Raises:
      ValueError: bad arguments, or a periodic side shorter than ``2 (2 r_max + cutoff_pad)``
        (the minimum image would then not be unique).
    """
    box_np, periodic = check_geometry(box, periodic)
    dim = box_np.shape[0]
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if isinstance(capacity, bool) or int(capacity) != capacity or capacity < 1:
        raise ValueError(f"capacity must be a positive integer, got {capacity!r}")
    capacity = int(capacity)
    if cell_capacity is not None and (
        isinstance(cell_capacity, bool) or int(cell_capacity) != cell_capacity or cell_capacity < 1
    ):
        raise ValueError(f"cell_capacity must be a positive integer or None, got {cell_capacity!r}")
    cutoff_pad = float(cutoff_pad)
    r_max = float(r_max)
    if not math.isfinite(cutoff_pad) or cutoff_pad < 0:
        raise ValueError(f"cutoff_pad must be finite and >= 0 (m), got {cutoff_pad}")
    if not math.isfinite(r_max) or r_max <= 0:
        raise ValueError(f"r_max must be finite and > 0 (m), got {r_max}")
    cell_min = 2.0 * r_max + cutoff_pad
    for a in range(dim):
        if periodic[a] and box_np[a] < 2.0 * cell_min:
            raise ValueError(
                f"periodic axis {a}: box side {box_np[a]} m is shorter than 2 (2 r_max + "
                f"cutoff_pad) = {2.0 * cell_min} m; the minimum image would not be unique"
            )

    capacity_default = capacity
    cell_capacity_default = cell_capacity
    disp = displacement_fn(box_np, periodic)

    def _dtypes(pos, radius):
        pos = jnp.asarray(pos)
        if not jnp.issubdtype(pos.dtype, jnp.floating):
            pos = pos.astype(jnp.result_type(float))
        return pos, jnp.asarray(radius).astype(pos.dtype)

    # ------------------------------------------------------------------ all-pairs build

    def _build_all_pairs(pos, radius, nl):
        n_part = pos.shape[0]
        slots = nl.capacity
        d = disp(pos[:, None, :], pos[None, :, :])
        d2 = jnp.sum(d * d, axis=-1)
        pad = jnp.asarray(cutoff_pad, pos.dtype)
        hit = _within(d2, radius[:, None], radius[None, :], pad)
        hit = hit & ~jnp.eye(n_part, dtype=bool)
        count = jnp.sum(hit, axis=1, dtype=jnp.int32)
        key = jnp.where(hit, jnp.arange(n_part, dtype=jnp.int32)[None, :], jnp.int32(n_part))
        key = jnp.sort(key, axis=1)
        if slots > n_part:
            key = jnp.pad(key, ((0, 0), (0, slots - n_part)), constant_values=n_part)
        max_count = jnp.max(count)
        return max_count, jnp.int32(0), max_count > slots, key[:, :slots]

    def _build_cell(pos, radius, nl):
        return build_cell(pos, radius, nl, box_np, periodic, cutoff_pad, r_max, nl.capacity)

    _impl = _build_cell if method == "cell" else _build_all_pairs

    def build(pos: jax.Array, radius: jax.Array, nl: NeighborList, previous=None) -> NeighborList:
        """Rebuild the list unconditionally (jit-able).

        Args:
          pos: positions, m, ``(P, dim)``.
          radius: radii, m, ``(P,)``.
          nl: the current list (its static capacities and ``P`` must match).
          previous: half lists: the ``idx`` whose pairs keep their owner (:func:`halve`);
            default ``nl.idx``.

        Returns:
          The new list; ``overflow`` is the old flag OR this build's overflow.
        """
        pos, radius = _dtypes(pos, radius)
        if pos.shape != nl.ref_pos.shape:
            raise ValueError(
                f"pos has shape {pos.shape}, the list was allocated for {nl.ref_pos.shape}"
            )
        max_count, max_cell, over, idx = _impl(pos, radius, nl)
        idx, rev = idx.astype(jnp.int32), None
        if half:
            width = nl.idx.shape[1]
            j = jnp.where(idx < pos.shape[0], idx, 0)
            d = disp(pos[:, None, :], pos[j])  # (P, S, dim)
            idx, rev, count = halve(idx, d, width, nl.idx if previous is None else previous)
            max_count = jnp.maximum(max_count, count)
            over = over | (count > 2 * width)
        return dataclasses.replace(
            nl,
            idx=idx,
            rev=rev,
            ref_pos=pos.astype(nl.ref_pos.dtype),
            overflow=nl.overflow | over,
            n_builds=nl.n_builds + jnp.int32(1),
            max_count=max_count.astype(jnp.int32),
            max_cell_count=jnp.asarray(max_cell, jnp.int32),
        )

    def update(pos: jax.Array, radius: jax.Array, nl: NeighborList) -> NeighborList:
        """Rebuild only if some particle moved more than ``cutoff_pad / 2`` since the last build.

        The displacement is measured with the minimum image, from ``nl.ref_pos``. Jit-able
        (:func:`jax.lax.cond`; under ``vmap`` both branches run). Radii must not have grown
        since the last build (call ``build`` if they did).

        Args:
          pos: positions, m, ``(P, dim)``.
          radius: radii, m, ``(P,)``.
          nl: the current list.

        Returns:
          ``nl`` itself (unchanged, ``n_builds`` too) or the rebuilt list.
        """
        pos, radius = _dtypes(pos, radius)
        d = disp(nl.ref_pos.astype(pos.dtype), pos)
        moved2 = jnp.max(jnp.sum(d * d, axis=-1))
        half = jnp.asarray(0.5 * cutoff_pad, pos.dtype)
        return jax.lax.cond(moved2 > half * half, build, lambda p, r, n: n, pos, radius, nl)

    build = jax.jit(build)
    update = jax.jit(update)

    def allocate(
        pos,
        radius,
        capacity: int | None = None,
        cell_capacity: int | None = None,
        previous: NeighborList | None = None,
    ) -> NeighborList:
        """Allocate and build a list on the host (not jit-able).

        Args:
          pos: positions, m, ``(P, dim)``, finite; its dtype is kept (float32 or float64).
          radius: radii, m, ``(P,)``, finite, ``0 <= radius <= r_max``.
          capacity: slots per particle; default: the factory's ``capacity``.
          cell_capacity: particles read per strip (``"cell"``); default: the factory's, else
            the largest strip occupancy of ``pos`` + 2 + 25%.
          previous: half lists: the list this one replaces (any width), whose pairs keep their
            owner (:func:`halve`), so that a contact state moved over by
            :func:`dem_jax.simulate.remap_contacts` keeps every history. Ignored by full lists.

        Returns:
          A built :class:`NeighborList` (``n_builds == 1``).

        Raises:
          ValueError: bad shapes or values.
          dem_jax.capacity.CapacityError: the first build overflows (a ValueError too; the
            message names the key to raise and the size the data need).
        """
        pos, radius = _dtypes(pos, radius)
        if pos.ndim != 2 or pos.shape[1] != dim or pos.shape[0] < 1:
            raise ValueError(f"pos must have shape (P, {dim}) with P >= 1, got {pos.shape}")
        n_part = pos.shape[0]
        if radius.shape != (n_part,):
            raise ValueError(f"radius must have shape ({n_part},), got {radius.shape}")
        pos_np, rad_np = np.asarray(pos), np.asarray(radius)
        if not np.all(np.isfinite(pos_np)):
            raise ValueError("pos contains non-finite values")
        if not np.all(np.isfinite(rad_np)) or np.any(rad_np < 0):
            raise ValueError("radius must be finite and >= 0")
        if rad_np.max() > r_max:
            raise ValueError(f"max radius {rad_np.max()} m exceeds r_max = {r_max} m")
        cap = capacity_default if capacity is None else capacity
        if isinstance(cap, bool) or int(cap) != cap or cap < 1:
            raise ValueError(f"capacity must be a positive integer, got {cap!r}")
        cap = int(cap)

        if method == "cell":
            grid = _grid_shape(box_np, cell_min, n_part)
            ccap = cell_capacity if cell_capacity is not None else cell_capacity_default
            if ccap is None:
                lin = np.asarray(linear_cell(cell_coords(pos, grid, box_np, periodic), grid))
                counts = np.bincount(lin, minlength=int(np.prod(grid))).reshape(grid)
                most = _max_strip(counts, periodic[-1])
                ccap = most + _CELL_SLACK + int(math.ceil(_CELL_SLACK_FRACTION * most))
            if isinstance(ccap, bool) or int(ccap) != ccap or ccap < 1:
                raise ValueError(f"cell_capacity must be a positive integer, got {ccap!r}")
            ccap = int(ccap)
        else:
            grid, ccap = (), 0

        width = -(-cap // 2) if half else cap
        empty = NeighborList(
            idx=jnp.full((n_part, width), n_part, dtype=jnp.int32),
            rev=jnp.full((n_part, width), width * n_part, dtype=jnp.int32) if half else None,
            ref_pos=pos,
            overflow=jnp.zeros((), dtype=bool),  # not weak-typed: same avals as after a build
            n_builds=jnp.zeros((), dtype=jnp.int32),
            max_count=jnp.zeros((), dtype=jnp.int32),
            max_cell_count=jnp.zeros((), dtype=jnp.int32),
            cell_capacity=ccap,
            grid=grid,
        )
        if previous is None or previous.rev is None:
            nl = build(pos, radius, empty)  # the users' signature: one compiled build
        else:
            nl = build(pos, radius, empty, previous.idx)
        if bool(nl.overflow):
            over = Overflow.of(nl, cap)
            raise CapacityError(f"neighbour list overflows at allocation: {over.need()}", over)
        return nl

    return NeighborFns(allocate=allocate, update=update, build=build)


# ----------------------------------------------------------------------------- history transfer


def match_slots(old_idx: jax.Array, new_idx: jax.Array, sentinel) -> tuple[jax.Array, jax.Array]:
    """Where each new slot's partner sat in the old list, to carry contact history over a rebuild.

    For every new slot ``(i, s)`` with partner ``j = new_idx[i, s]``, finds ``s'`` with
    ``old_idx[i, s'] == j``. Works for any slot order (O(S_old * S_new) comparisons per row).
    Use as ``where(found, take_along_axis(old_state, src, axis=1), 0)`` (add trailing axes to
    ``src``/``found`` for per-slot vectors).

    Args:
      old_idx: int ``(P, S_old)`` partner ids before the rebuild, sentinel in empty slots.
      new_idx: int ``(P, S_new)`` partner ids after the rebuild.
      sentinel: the empty-slot value (``P``).

    Returns:
      ``(src, found)``: ``src`` int32 ``(P, S_new)``, the old slot (0 where not found);
      ``found`` bool ``(P, S_new)``, False for empty new slots and for new partners.
    """
    eq = (old_idx[:, :, None] == new_idx[:, None, :]) & (new_idx < sentinel)[:, None, :]
    found = jnp.any(eq, axis=1)  # (P, S_new)
    src = jnp.argmax(eq, axis=1).astype(jnp.int32)
    return jnp.where(found, src, 0), found
