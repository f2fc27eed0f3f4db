"""Seeded filling of a cylindrical annulus (shaft, barrel, pins) to a given fill fraction.

The pin-machine scene (:mod:`dem_jax.scenes.pin_machine`) fills the free space between a shaft
and a barrel, around the pins, with polydisperse spheres (3D, periodic along the axis z) or
discs (2D). Everything is NumPy on the host, deterministic for a seed:

1. **Free volume.** V_free = the annulus r_in < rho < r_out (area in 2D, times the length in
   3D) minus the part of each pin inside it, each pin's part measured on a midpoint grid of
   spacing ``pin radius / 16`` over its bounding box (relative error ~1e-3 of a pin; the pins
   may not overlap each other, which the scene checks).
2. **Radii.** r_i = r (1 + p (u_i - 1/2)), u_i ~ U(0, 1) (``polydispersity`` p), drawn until
   the particles' volume reaches ``fraction`` V_free; then all radii are scaled by the common
   factor (fraction V_free / sum v_i)^(1/dim) (a change of the mean radius below 1/(dim P)),
   so the fill fraction sum v_i / V_free is met to round-off. Sorted largest first.
3. **Random sequential addition** of the particles shrunk by s = min(1, (rsa_fraction /
   fraction)^(1/dim)) at uniform random positions of the annulus (uniform in rho^2, theta, z),
   each rejected if it overlaps a wall (shaft, barrel, pin) or an earlier particle (minimum
   image along a periodic z), up to ``max_tries`` per particle.
4. **Inflation.** The radii grow from s to 1 in ``stages`` equal steps; after each step the
   overlaps are relaxed by Jacobi sweeps with heavy-ball momentum (each overlapping pair is
   pushed apart along its line of centres by ``relax_factor`` = 0.5 x half its overlap from
   each side, each particle out of a wall by 0.5 x its overlap; the move is added to 0.95 x the
   previous move), until the largest overlap is below 1e-2 of the particle radius (1e-3 at
   full size, ``tolerance``) or ``sweeps`` sweeps (10 x at full size); the momentum cut the
   sweeps of the 2D config's last stage from ~3400 to ~140. Pairs come from a cell grid of
   side 2 r_max + skin rebuilt when a particle moved more than half the skin. If the overlaps
   cannot be removed (a fill fraction beyond the jamming density: ~0.84 for discs, ~0.64 for
   spheres), a ValueError says so and names the largest overlap left.

The walls are taken at t = 0 (pins at their initial angle): :func:`wall_overlaps` is the NumPy
counterpart of :func:`dem_jax.walls.geometry` for cylinders and pins. The filling is numbered in
cell order at the end (:func:`dem_jax.space.spatial_order`).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from dem_jax.space import min_image, spatial_order
from dem_jax.walls import Cylinder, Pin


@dataclass(frozen=True)
class Annulus:
    """The region to fill: r_in < rho < r_out about the axis e_z through ``center`` (x, y, and
    z unused), z in [0, length) periodic (3D; length None in 2D). m."""

    center: tuple
    r_in: float
    r_out: float
    length: float | None = None

    @property
    def dim(self) -> int:
        return 2 if self.length is None else 3

    def measure(self) -> float:
        """Area (2D, m^2) or volume (3D, m^3) of the annulus."""
        a = math.pi * (self.r_out**2 - self.r_in**2)
        return a if self.length is None else a * self.length


@dataclass(frozen=True)
class Filling:
    """pos (P, dim) m; radius (P,) m; fraction: sum of particle volumes / free volume;
    free_volume m^3 (3D) or m^2 (2D); max_overlap: largest overlap left (pair or wall) over the
    smaller radius; info: diagnostics (shrink factor, sweeps, tries)."""

    pos: np.ndarray
    radius: np.ndarray
    fraction: float
    free_volume: float
    max_overlap: float
    info: dict = field(default_factory=dict)


def _volume(r, dim):
    return 4.0 / 3.0 * math.pi * r**3 if dim == 3 else math.pi * r**2


def _pin_ends(pin: Pin):
    a = np.asarray(pin.a, float)
    return a, (a if pin.b is None else np.asarray(pin.b, float))


def _segment_distance(pos, a, b):
    """Vector from each point of pos (N, dim) to its nearest point of segment a-b, and |.|."""
    ab = b - a
    ab2 = float(ab @ ab)
    t = np.zeros(len(pos)) if ab2 == 0 else np.clip((pos - a) @ ab / ab2, 0.0, 1.0)
    d = a + t[:, None] * ab - pos
    return d, np.sqrt(np.sum(d * d, axis=-1))


def wall_overlaps(walls: tuple, pos: np.ndarray, radius: np.ndarray):
    """Overlap (W, P) m and unit normal from particle to wall (W, P, dim) of cylinders and pins
    at t = 0 (as :func:`dem_jax.walls.geometry`; a pin at its initial angle)."""
    n_p, dim = pos.shape
    ov = np.empty((len(walls), n_p))
    nrm = np.zeros((len(walls), n_p, dim))
    pins = [k for k, w in enumerate(walls) if isinstance(w, Pin)]
    for k, w in enumerate(walls):
        if isinstance(w, Cylinder):
            rel = pos[:, :2] - np.asarray(w.center[:2], float)
            rho = np.hypot(rel[:, 0], rel[:, 1])
            e = rel / np.where(rho > 0, rho, 1.0)[:, None]
            if w.inside:
                ov[k], nrm[k, :, :2] = rho + radius - w.radius, e
            else:
                ov[k], nrm[k, :, :2] = w.radius + radius - rho, -e
        elif not isinstance(w, Pin):
            raise TypeError(f"filling: only Cylinder and Pin walls, got {type(w).__name__}")
    if pins:  # all pins at once: (K, P, dim)
        a = np.asarray([_pin_ends(walls[k])[0] for k in pins])[:, None, :]
        ab = np.asarray([_pin_ends(walls[k])[1] for k in pins])[:, None, :] - a
        ab2 = np.sum(ab * ab, -1)
        t = np.sum((pos[None] - a) * ab, -1) / np.where(ab2 > 0, ab2, 1.0)
        d = a + np.clip(t, 0.0, 1.0)[..., None] * ab - pos[None]
        dist = np.sqrt(np.sum(d * d, -1))
        rp = np.asarray([walls[k].radius for k in pins])[:, None]
        ov[pins] = rp + radius[None] - dist
        nrm[pins] = d / np.where(dist > 0, dist, 1.0)[..., None]
    return ov, nrm


def free_volume(region: Annulus, pins: tuple) -> float:
    """The annulus' measure minus the part of each pin inside it (step 1 of the module)."""
    total = region.measure()
    c = np.asarray(region.center[:2], float)
    for pin in pins:
        a, b = _pin_ends(pin)
        h = pin.radius / 16.0
        lo = np.minimum(a, b) - pin.radius
        hi = np.maximum(a, b) + pin.radius
        n_ax = [max(1, math.ceil((hi[i] - lo[i]) / h)) for i in range(len(a))]
        axes = [lo[i] + h * (np.arange(n_ax[i]) + 0.5) for i in range(len(a))]
        cell = h ** len(a)
        pts = np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1)
        _, dist = _segment_distance(pts, a, b)
        rho = np.hypot(pts[:, 0] - c[0], pts[:, 1] - c[1])
        hit = (dist < pin.radius) & (rho > region.r_in) & (rho < region.r_out)
        inside = int(np.count_nonzero(hit))
        total -= inside * cell
    return float(total)


def polydisperse_radii(target_volume, radius, polydispersity, dim, rng) -> np.ndarray:
    """Radii (largest first) whose volumes sum to ``target_volume`` exactly (step 2)."""
    v_mean = _volume(radius, dim)
    n_guess = int(math.ceil(2.0 * target_volume / v_mean)) + 16
    r = radius * (1.0 + polydispersity * (rng.random(n_guess) - 0.5))
    cum = np.cumsum(_volume(r, dim))
    n = int(np.searchsorted(cum, target_volume)) + 1
    n = max(1, min(n, len(r)))
    if cum[n - 1] - target_volume > target_volume - (cum[n - 2] if n > 1 else 0.0) and n > 1:
        n -= 1  # the count whose volume is nearest to the target
    r = r[:n] * (target_volume / cum[n - 1]) ** (1.0 / dim)
    return np.sort(r)[::-1].copy()


def _min_image_z(d, length):
    """Minimum image along z (the axis of a periodic annulus of ``length`` m; None: free)."""
    if length is not None:
        d[..., -1] = min_image(d[..., -1], length, 1.0 / length)
    return d


def _sample(region: Annulus, n, rng):
    c = np.asarray(region.center[:2], float)
    rho = np.sqrt(region.r_in**2 + (region.r_out**2 - region.r_in**2) * rng.random(n))
    th = 2.0 * np.pi * rng.random(n)
    xy = c + np.stack([rho * np.cos(th), rho * np.sin(th)], 1)
    if region.length is None:
        return xy
    return np.concatenate([xy, region.length * rng.random((n, 1))], 1)


def random_sequential(region, walls, radius, rng, max_tries: int = 4000) -> tuple:
    """Step 3: positions (P, dim) of non-overlapping particles of ``radius`` (in order) and the
    total number of trial positions drawn. RuntimeError if one finds no room."""
    n = len(radius)
    pos = np.empty((n, region.dim))
    batch, tries = 16, 0
    for i, r in enumerate(radius):
        for _ in range(0, max_tries, batch):
            trial = _sample(region, batch, rng)
            tries += batch
            ov, _ = wall_overlaps(walls, trial, np.full(batch, r))
            ok = np.all(ov <= 0, axis=0)
            if i and ok.any():
                d = _min_image_z(trial[ok][:, None, :] - pos[None, :i], region.length)
                gap = np.sqrt(np.sum(d * d, -1)) - radius[:i] - r
                ok[np.nonzero(ok)[0][np.any(gap < 0, axis=1)]] = False
            if ok.any():
                pos[i] = trial[np.argmax(ok)]
                break
        else:
            raise RuntimeError(
                f"filling: no room for particle {i} of {n} after {max_tries} random tries "
                "(random sequential addition); lower filling.rsa_fraction"
            )
    return pos, tries


def close_pairs(pos, cut, length):
    """Pairs (i < j) closer than ``cut`` (m), from a cell grid (periodic z when ``length``)."""
    n, dim = pos.shape
    lo = pos.min(axis=0)
    g = np.floor((pos - lo) / cut).astype(np.int64)
    dims = g.max(axis=0) + 1
    offsets = [(-1, 0, 1)] * dim
    if length is not None:
        nz = max(1, int(length // cut))
        g[:, -1] = np.floor(np.mod(pos[:, -1], length) / (length / nz)).astype(np.int64) % nz
        dims[-1] = nz
        offsets[-1] = tuple(sorted({o % nz for o in (-1, 0, 1)}))
    strides = np.cumprod(np.concatenate([[1], dims[::-1][:-1]]))[::-1]
    lin = g @ strides
    order = np.argsort(lin, kind="stable")
    n_cells = int(np.prod(dims))
    counts = np.bincount(lin, minlength=n_cells)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    ii, jj = [], []
    for off in itertools.product(*offsets):
        nb = g + np.asarray(off)
        if length is not None:
            nb[:, -1] %= dims[-1]
        ok = np.all((nb >= 0) & (nb < dims), axis=1)
        cell = np.where(ok, nb @ strides, 0)
        st, ct = starts[cell], np.where(ok, counts[cell], 0)
        for k in range(int(ct.max(initial=0))):
            sel = np.nonzero(ct > k)[0]
            j = order[st[sel] + k]
            keep = sel < j
            ii.append(sel[keep])
            jj.append(j[keep])
    if not ii:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    i, j = np.concatenate(ii), np.concatenate(jj)
    d = _min_image_z(pos[j] - pos[i], length)
    near = np.sum(d * d, -1) < cut * cut
    return i[near], j[near]


def _max_overlap(pos, radius, walls, length, pairs):
    i, j = pairs
    d = _min_image_z(pos[j] - pos[i], length)
    ov = radius[i] + radius[j] - np.sqrt(np.sum(d * d, -1))
    rel = np.max(ov / np.minimum(radius[i], radius[j]), initial=0.0)
    ovw, _ = wall_overlaps(walls, pos, radius)
    return max(rel, float(np.max(ovw / radius, initial=0.0)))


def relax(pos, radius, walls, length, tolerance, sweeps, relax_factor=0.5, skin=None, beta=0.95):
    """Jacobi overlap removal (step 4) at fixed radii; returns (pos, sweeps used, max overlap
    over the smaller radius)."""
    pos = pos.copy()
    n, dim = pos.shape
    skin = 0.3 * float(np.mean(radius)) if skin is None else skin
    cut = 2.0 * float(np.max(radius)) + skin
    ref = pos.copy()
    pairs = close_pairs(pos, cut, length)
    worst = np.inf
    vel = np.zeros_like(pos)
    for sweep in range(1, sweeps + 1):
        d = _min_image_z(pos - ref, length)
        if np.max(np.sum(d * d, -1)) > (0.5 * skin) ** 2:
            ref, pairs = pos.copy(), close_pairs(pos, cut, length)
        i, j = pairs
        dij = _min_image_z(pos[j] - pos[i], length)
        dist = np.sqrt(np.sum(dij * dij, -1))
        ov = radius[i] + radius[j] - dist
        hit = ov > 0
        i, j, ov, dij, dist = i[hit], j[hit], ov[hit], dij[hit], dist[hit]
        push = (0.5 * relax_factor * ov / np.where(dist > 0, dist, 1.0))[:, None] * dij
        move = np.zeros_like(pos)
        for c in range(dim):
            move[:, c] -= np.bincount(i, push[:, c], minlength=n)
            move[:, c] += np.bincount(j, push[:, c], minlength=n)
        ovw, nw = wall_overlaps(walls, pos, radius)
        rel_p = np.max(ov / np.minimum(radius[i], radius[j]), initial=0.0)
        worst = max(rel_p, float(np.max(ovw / radius, initial=0.0)))
        if worst < tolerance:
            return pos, sweep, worst
        move -= relax_factor * np.sum(np.maximum(ovw, 0.0)[:, :, None] * nw, axis=0)
        vel = beta * vel + move
        pos = pos + vel
        if length is not None:
            pos[:, -1] = np.mod(pos[:, -1], length)
    return pos, sweeps, _max_overlap(pos, radius, walls, length, close_pairs(pos, cut, length))


def fill_annulus(
    region: Annulus,
    walls: tuple,
    fraction: float,
    radius: float,
    polydispersity: float,
    seed: int,
    rsa_fraction: float = 0.3,
    stages: int = 12,
    sweeps: int = 400,
    tolerance: float = 1e-3,
) -> Filling:
    """Fill ``region`` around ``walls`` (cylinders and pins at t = 0) to ``fraction`` of its
    free volume with particles of mean ``radius`` (m); the module docstring gives the steps.
    ``tolerance``: the largest overlap left, relative to the smaller radius."""
    if not 0 < fraction < 1:
        raise ValueError(f"fill fraction must be in (0, 1), got {fraction}")
    rng = np.random.default_rng(seed)
    dim = region.dim
    pins = tuple(w for w in walls if isinstance(w, Pin))
    v_free = free_volume(region, pins)
    r = polydisperse_radii(fraction * v_free, radius, polydispersity, dim, rng)
    s = min(1.0, (rsa_fraction / fraction) ** (1.0 / dim))
    pos, tries = random_sequential(region, walls, s * r, rng)
    used = 0
    worst = 0.0
    if s < 1.0:
        for k in range(1, stages + 1):
            scale = s + (1.0 - s) * k / stages
            tol = tolerance if k == stages else max(tolerance, 1e-2)
            n_sw = sweeps if k < stages else 10 * sweeps
            pos, n_used, worst = relax(pos, scale * r, walls, region.length, tol, n_sw)
            used += n_used
    if worst >= tolerance:
        raise ValueError(
            f"filling: overlaps of {worst:.3g} x the radius remain after {used} relaxation "
            f"sweeps at fill fraction {fraction}; that is beyond what relaxation reaches (jamming "
            f"near 0.84 for discs, 0.64 for spheres): lower machine.fill_fraction"
        )
    v = float(np.sum(_volume(r, dim)))
    info = {"shrink": s, "rsa_tries": tries, "sweeps": used, "n": len(r)}
    order = spatial_order(pos, 2.0 * float(r.max()))  # numbered in cell order
    return Filling(pos[order], r[order], v / v_free, v_free, worst, info)
