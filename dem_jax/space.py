"""Periodic and free boundaries: displacement with the minimum-image convention, and wrapping.

The box is an axis-aligned rectangle (2D) or cuboid (3D) with side lengths ``box`` (m) and its
lower corner at the origin. Each axis is either periodic (positions are equivalent modulo the
side length) or free (positions are taken as they are; a free axis has no walls here, walls are
the engine's business, and particles may lie outside ``[0, L)``).

Both factories close over the static geometry and return pure, jit-able functions in the style
of ``jax_md.space``. ``periodic`` must be a tuple of Python bools (static: it selects code).

The minimum image is ``d - L * round(d / L)`` on periodic axes. It gives the nearest image only
while the interaction range is below ``L / 2``; :func:`dem_jax.neighbors.neighbor_list` checks
that. The integer shift ``round(d / L)`` has zero derivative, so gradients flow through ``d``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "check_geometry",
    "displacement_fn",
    "min_image",
    "spatial_order",
    "two_sum",
    "wrap_fn",
]


def check_geometry(box, periodic: Sequence[bool]) -> tuple[np.ndarray, tuple[bool, ...]]:
    """Validate a box and its periodicity flags at the boundary (host side).

    Args:
      box: side lengths, m, shape ``(dim,)``, dim 2 or 3 (1 also accepted), all finite and > 0.
      periodic: one Python bool per axis.

    Returns:
      ``(box, periodic)`` as a float64 numpy array and a tuple of bools.

    Raises:
      ValueError: naming the offending value.
    """
    if isinstance(box, jax.core.Tracer):
        raise ValueError("box must be concrete (a static geometry), not a traced array")
    box_np = np.asarray(box, dtype=np.float64)
    if box_np.ndim != 1 or box_np.shape[0] not in (1, 2, 3):
        raise ValueError(f"box must have shape (dim,) with dim in 1..3, got shape {box_np.shape}")
    if not np.all(np.isfinite(box_np)) or np.any(box_np <= 0):
        raise ValueError(f"box side lengths must be finite and > 0, got {box_np.tolist()}")
    periodic = tuple(periodic)
    if len(periodic) != box_np.shape[0]:
        raise ValueError(
            f"periodic has {len(periodic)} entries but box has {box_np.shape[0]} axes: {periodic}"
        )
    if not all(isinstance(p, bool | np.bool_) for p in periodic):
        raise ValueError(f"periodic must be a tuple of Python bools, got {periodic!r}")
    return box_np, tuple(bool(p) for p in periodic)


def _inv_side(box: np.ndarray, periodic: tuple[bool, ...]) -> np.ndarray:
    """1/L on periodic axes, 0 on free axes (so the image shift vanishes there)."""
    return np.where(np.asarray(periodic), 1.0 / box, 0.0)


def min_image(d: jax.Array, box, inv_box) -> jax.Array:
    """Minimum-image reduction ``d - L round(d / L)`` of displacements ``d`` (..., dim), m.

    ``inv_box`` is ``1/L`` on periodic axes and ``0`` on free ones (free axes are untouched).
    Both ``box`` and ``inv_box`` are cast to ``d.dtype``. The one home of the formula: the
    engine (jax arrays) and the host-side packing and filling (a NumPy ``d`` gives a NumPy
    result) call it.
    """
    xp = jnp if isinstance(d, jax.Array) else np
    side = xp.asarray(box, dtype=d.dtype)
    inv = xp.asarray(inv_box, dtype=d.dtype)
    return d - side * xp.round(d * inv)


def displacement_fn(box, periodic: Sequence[bool]) -> Callable[[jax.Array, jax.Array], jax.Array]:
    """Displacement ``disp(xi, xj) = xj - xi`` with the minimum image on periodic axes.

    Args:
      box: side lengths, m, shape ``(dim,)`` (concrete).
      periodic: tuple of ``dim`` Python bools.

    Returns:
      ``disp(xi, xj) -> d``: ``xi``, ``xj`` positions in m with shapes broadcasting to
      ``(..., dim)``; ``d`` has the broadcast shape and the dtype of ``xj - xi``. On a periodic
      axis each component lies in ``[-L/2, L/2]``.
    """
    box_np, periodic = check_geometry(box, periodic)
    inv = _inv_side(box_np, periodic)
    any_periodic = any(periodic)

    def disp(xi: jax.Array, xj: jax.Array) -> jax.Array:
        d = jnp.asarray(xj) - jnp.asarray(xi)
        if not any_periodic:
            return d
        return min_image(d, box_np, inv)

    return disp


def wrap_fn(box, periodic: Sequence[bool]) -> Callable[[jax.Array], jax.Array]:
    """Fold positions into ``[0, L)`` on periodic axes; free axes are returned unchanged.

    Args:
      box: side lengths, m, shape ``(dim,)`` (concrete).
      periodic: tuple of ``dim`` Python bools.

    Returns:
      ``wrap(x) -> x'``: ``x`` positions (..., dim) in m; ``x'`` same shape and dtype, with
      ``0 <= x'_a < L_a`` on every periodic axis ``a`` (guarded against the rounding that would
      otherwise give exactly ``L`` for tiny negative ``x``).
    """
    box_np, periodic = check_geometry(box, periodic)
    inv = _inv_side(box_np, periodic)
    mask = np.asarray(periodic)
    any_periodic = bool(mask.any())

    def wrap(x: jax.Array) -> jax.Array:
        x = jnp.asarray(x)
        if not any_periodic:
            return x
        side = jnp.asarray(box_np, dtype=x.dtype)
        y = x - side * jnp.floor(x * jnp.asarray(inv, dtype=x.dtype))
        y = jnp.where(mask & (y < 0), y + side, y)
        return jnp.where(mask & (y >= side), y - side, y)

    return wrap


def two_sum(a, b):
    """Error-free sum: ``(s, e)`` with ``s = fl(a + b)`` and ``s + e = a + b`` exactly (Knuth's
    TwoSum: any magnitudes and signs, six operations). Needs IEEE round-to-nearest arithmetic
    without reassociation, which is how XLA compiles it (tests/test_compensated.py checks the
    jitted result). The derivative flows through ``s``; that of ``e`` is 0. Used by the
    compensated (double-float) positions of :mod:`dem_jax.simulate` and :mod:`dem_jax.walls`.
    """
    s = a + b
    bb = s - a
    return s, (a - (s - bb)) + (b - bb)


def spatial_order(pos: np.ndarray, cell: float) -> np.ndarray:
    """The permutation (P,) that numbers particles at ``pos`` (P, dim), m, in cell order: by the
    cell of side ``cell`` (m) they lie in, the first axis slowest and the last fastest, then by
    position along the last axis (host side, NumPy).

    The particles a particle touches then sit at nearby indices, so the engine's gathers of
    partner data stay in cache. A random numbering costs 1.2x at 4096 spheres and 1.6x at 97 336
    (``benchmarks/bench_locality.py``). The generators number their particles this way;
    the physics does not depend on the numbering.
    """
    pos = np.asarray(pos, float)
    c = np.floor((pos - pos.min(axis=0)) / cell).astype(np.int64)
    keys = [pos[:, -1]] + [c[:, a] for a in reversed(range(pos.shape[1]))]
    return np.lexsort(keys)
