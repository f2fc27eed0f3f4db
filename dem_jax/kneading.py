"""Kneading measures: what a pin machine does to the material, as pure JAX functions.

Binning of the cross-section (:func:`cylinder_cells`), the Lacey mixing index of tagged
particles (:func:`lacey_index`), the local velocity gradient and shear rate of the particle
flow (:func:`velocity_gradient`, :func:`shear_rate`), the Love–Weber particle stress and its
invariants (:func:`particle_stress`, :func:`stress_invariants`), and the reductions the scene
records (:func:`masked_percentiles`, :func:`bin_mean`).

Every function is jit-, vmap- and grad-friendly: no Python loop over particles, no
data-dependent shapes, the input dtype (float32 or float64) is kept, and the edge cases (no
neighbour, zero velocity, an empty cell) give finite values *and* finite gradients (masks are
applied before every sqrt and division). Layouts follow :mod:`dem_jax.contacts`: per-contact
vectors are component-first and slot-major, ``(d, S, P)`` with masks ``(S, P)``; per-particle
tensors are ``(P, d, d)``.

Sign convention for stresses: ``sigma`` is the mechanics (Cauchy) tensor, tension positive,
``sigma_i = (1/V_i) sum_c arm_c (x) f_c`` with ``f_c`` the force *on* particle i; the pressure
is ``p = -tr(sigma)/d``, **positive in compression** (a pressed packing has p > 0).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def _safe_sqrt(x):
    """sqrt(x) for x >= 0 with gradient 0 (not inf/NaN) at x = 0."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


# --------------------------------------------------------------------------- binning


def cylinder_cells(pos, center, r_in, r_out, n_r: int, n_theta: int, z_edges=None):
    """Polar cells of the machine's cross-section, optionally split along the axis.

    pos: (P, d) m, d = 2 or 3; the axis of the cylinder is z (the cross-section is (x, y)).
    center: (d,) m, a point on the axis (only its x, y are used).
    r_in, r_out: m, the annulus r_in <= r < r_out is binned (e.g. shaft and barrel radii).
    n_r, n_theta: int (static), radial bins of equal width in r, angular bins of equal width
      in theta = atan2(y - y_c, x - x_c) over [-pi, pi).
    z_edges: None, or (n_z + 1,) m increasing edges of axial bins (3D only); z_edges[0] <= z <
      z_edges[-1] is binned.
    Returns (P,) int32: cell = (i_z * n_r + i_r) * n_theta + i_theta, in [0, n_z n_r n_theta);
    -1 outside the annulus or the axial range. Number of cells: n_r * n_theta * n_z.
    """
    if n_r < 1 or n_theta < 1:
        raise ValueError(f"cylinder_cells: n_r and n_theta must be >= 1, got {n_r}, {n_theta}")
    pos = jnp.asarray(pos)
    center = jnp.asarray(center, pos.dtype)
    if pos.ndim != 2 or pos.shape[1] not in (2, 3):
        raise ValueError(f"cylinder_cells: pos must be (P, 2) or (P, 3), got {pos.shape}")
    if z_edges is not None and pos.shape[1] != 3:
        raise ValueError("cylinder_cells: z_edges needs 3D positions (P, 3)")
    x = pos[:, 0] - center[0]
    y = pos[:, 1] - center[1]
    r = jnp.sqrt(x * x + y * y)  # integer output: no gradient flows here
    i_r = jnp.floor((r - r_in) / (r_out - r_in) * n_r).astype(jnp.int32)
    theta = jnp.arctan2(y, x)  # [-pi, pi]
    i_t = jnp.floor((theta + math.pi) / (2.0 * math.pi) * n_theta).astype(jnp.int32)
    i_t = jnp.clip(i_t, 0, n_theta - 1)  # theta = pi lands in the last bin
    inside = (r >= r_in) & (r < r_out) & (i_r >= 0) & (i_r < n_r)
    cell = i_r * n_theta + i_t
    if z_edges is not None:
        z_edges = jnp.asarray(z_edges, pos.dtype)
        n_z = z_edges.shape[0] - 1
        if n_z < 1:
            raise ValueError("cylinder_cells: z_edges needs at least two edges")
        z = pos[:, 2]
        i_z = (jnp.searchsorted(z_edges, z, side="right") - 1).astype(jnp.int32)
        inside = inside & (z >= z_edges[0]) & (z < z_edges[-1])
        cell = i_z * (n_r * n_theta) + cell
    return jnp.where(inside, cell, -1).astype(jnp.int32)


def bin_mean(values, cell, n_cells: int):
    """Mean of per-particle values in each cell.

    values: (P, k) or (P,) any unit; cell: (P,) int, -1 (or any value outside [0, n_cells))
    ignored; n_cells: int (static).
    Returns means (n_cells, k) (or (n_cells,)), 0 in a cell without particles, and counts
    (n_cells,) int32.
    """
    values = jnp.asarray(values)
    cell = jnp.asarray(cell)
    if values.shape[0] != cell.shape[0]:
        raise ValueError(f"bin_mean: values {values.shape} and cell {cell.shape} differ in P")
    ok = (cell >= 0) & (cell < n_cells)
    seg = jnp.where(ok, cell, n_cells)  # an overflow bin, dropped
    sums = jax.ops.segment_sum(values, seg, num_segments=n_cells + 1)[:n_cells]
    counts = jax.ops.segment_sum(ok.astype(jnp.int32), seg, num_segments=n_cells + 1)[:n_cells]
    denom = jnp.maximum(counts, 1).astype(values.dtype)
    denom = denom if values.ndim == 1 else denom[:, None]
    return sums / denom, counts


# --------------------------------------------------------------------------- mixing


def lacey_index(tag, cell, n_cells: int, min_count: int = 3):
    """Lacey mixing index M = (s0^2 - s^2) / (s0^2 - sr^2): 0 segregated, ~1 random.

    tag: (P,) bool, the tagged (tracer) particles; cell: (P,) int (e.g. from
    :func:`cylinder_cells`), -1 ignored; n_cells: int (static); min_count: int (static), cells
    with fewer particles are left out (their fraction is too noisy).

    Estimator, over the counted cells c (n_c >= min_count particles, t_c of them tagged,
    N = sum n_c, C cells):
      p = sum t_c / N                        (tagged fraction in the counted cells)
      s^2 = sum n_c (t_c/n_c - p)^2 / N      (particle-count weighted variance of the fraction)
      s0^2 = p (1 - p)                       (fully segregated: every cell pure)
      sr^2 = p (1 - p) / n_mean, n_mean = N / C   (random binomial mixture)
    A segregated arrangement gives s^2 = s0^2, so M = 0 exactly; for a random assignment with
    equal cells E[s^2] = sr^2 (1 - 1/C), i.e. E[M] = 1 + 1/(C (n_mean - 1)).
    Returns a scalar of the float default dtype; 0 where M is undefined (no counted cell, no
    tagged or no untagged particle in them, or n_mean = 1).
    """
    if min_count < 1:
        raise ValueError(f"lacey_index: min_count must be >= 1, got {min_count}")
    tag = jnp.asarray(tag)
    dtype = jnp.result_type(float)
    _, n_c = bin_mean(jnp.zeros(tag.shape, dtype), cell, n_cells)
    t_frac, _ = bin_mean(tag.astype(dtype), cell, n_cells)
    n_c = n_c.astype(dtype)
    used = n_c >= min_count
    w = jnp.where(used, n_c, 0.0)
    n_tot = jnp.sum(w)
    n_cells_used = jnp.sum(used.astype(dtype))
    safe_n = jnp.where(n_tot > 0, n_tot, 1.0)
    p = jnp.sum(w * t_frac) / safe_n
    s2 = jnp.sum(w * (t_frac - p) ** 2) / safe_n
    s02 = p * (1.0 - p)
    n_mean = n_tot / jnp.maximum(n_cells_used, 1.0)
    sr2 = s02 / jnp.where(n_mean > 0, n_mean, 1.0)
    den = s02 - sr2
    ok = (n_tot > 0) & (den > 0)
    return jnp.where(ok, (s02 - s2) / jnp.where(ok, den, 1.0), 0.0)


# --------------------------------------------------------------------------- kinematics


def _sym_sums(dx, w):
    """A_ab = sum_s w dx_a dx_b, a <= b, as a dict of (P,) arrays."""
    d = dx.shape[0]
    return {(a, b): jnp.sum(w * dx[a] * dx[b], axis=0) for a in range(d) for b in range(a, d)}


def velocity_gradient(dx, dv, mask, min_spread: float | None = None):
    """Least-squares velocity gradient of each particle from its neighbours.

    dx: (d, S, P) m, relative positions x_j - x_i of the neighbours in the slots;
    dv: (d, S, P) m/s, relative velocities v_j - v_i; mask: (S, P) bool, the slots to use.
    Returns L: (P, d, d) 1/s, L[p, a, b] = dv_a/dx_b, minimising sum_s |dv_s - L dx_s|^2:
    L = B A^-1 with A = sum dx (x) dx, B = sum dv (x) dx (d = 2, 3; inverse by the adjugate).
    An affine field v = L x + v0 is recovered exactly wherever the neighbours span d
    dimensions. Regularised: a particle whose neighbours do not span d dimensions (fewer than
    d neighbours, or det A <= min_spread (tr A / d)^d: collinear / coplanar neighbours) gets
    L = 0, with finite gradients. min_spread (static): det A / (tr A / d)^d is 1 for neighbours
    spread evenly in every direction and 0 for collinear ones (2D: 4 c / (1 + c)^2, c the ratio
    of the eigenvalues of A); None means sqrt(eps) of the dtype (only exact degeneracy is
    rejected). As a flow measure, a nearly collinear neighbour set fits the noise of the
    velocities with a large L: min_spread ~ 0.05-0.1 discards such particles (L = 0 then).
    """
    dx, dv = jnp.asarray(dx), jnp.asarray(dv)
    d = dx.shape[0]
    if d not in (2, 3) or dv.shape != dx.shape or mask.shape != dx.shape[1:]:
        raise ValueError(
            f"velocity_gradient: need dx, dv (d, S, P) with d = 2, 3 and mask (S, P); got "
            f"{dx.shape}, {dv.shape}, {mask.shape}"
        )
    w = mask.astype(dx.dtype)
    s = _sym_sums(dx, w)

    def a(i, j):
        return s[(min(i, j), max(i, j))]

    bm = [[jnp.sum(w * dv[i] * dx[j], axis=0) for j in range(d)] for i in range(d)]
    if d == 2:
        det = a(0, 0) * a(1, 1) - a(0, 1) ** 2
        adj = [[a(1, 1), -a(0, 1)], [-a(0, 1), a(0, 0)]]
    else:
        c00 = a(1, 1) * a(2, 2) - a(1, 2) ** 2
        c01 = a(0, 2) * a(1, 2) - a(0, 1) * a(2, 2)
        c02 = a(0, 1) * a(1, 2) - a(0, 2) * a(1, 1)
        c11 = a(0, 0) * a(2, 2) - a(0, 2) ** 2
        c12 = a(0, 1) * a(0, 2) - a(0, 0) * a(1, 2)
        c22 = a(0, 0) * a(1, 1) - a(0, 1) ** 2
        det = a(0, 0) * c00 + a(0, 1) * c01 + a(0, 2) * c02
        adj = [[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]]
    scale = sum(a(i, i) for i in range(d)) / d
    tol = math.sqrt(float(jnp.finfo(dx.dtype).eps)) if min_spread is None else float(min_spread)
    count = jnp.sum(w, axis=0)
    ok = (count >= d) & (det > tol * scale**d) & (scale > 0)
    inv_det = jnp.where(ok, 1.0 / jnp.where(ok, det, 1.0), 0.0)
    rows = [
        jnp.stack([sum(bm[i][k] * adj[k][j] for k in range(d)) * inv_det for j in range(d)], -1)
        for i in range(d)
    ]
    return jnp.stack(rows, axis=-2)  # (P, d, d)


def shear_rate(L):
    """Equivalent shear rate gamma_dot = sqrt(2 D':D'), 1/s.

    L: (P, d, d) 1/s velocity gradient; D = (L + L^T)/2, D' = D - tr(D)/d I (the deviator in the
    d-dimensional sense: in 2D the in-plane one). Simple shear v_x = g y gives |g|; rigid
    rotation and isotropic expansion give 0. Returns (P,); gradient 0 (not NaN) at D' = 0.
    """
    L = jnp.asarray(L)
    d = L.shape[-1]
    dsym = 0.5 * (L + jnp.swapaxes(L, -1, -2))
    tr = jnp.trace(dsym, axis1=-2, axis2=-1)
    dev = dsym - (tr / d)[..., None, None] * jnp.eye(d, dtype=L.dtype)
    return _safe_sqrt(2.0 * jnp.sum(dev * dev, axis=(-2, -1)))


# --------------------------------------------------------------------------- stress


def particle_stress(arm, force, mask, volume):
    """Love–Weber stress of each particle: sigma_i = (1/V_i) sum_c arm_c (x) f_c, Pa.

    arm: (d, S, P) m, from the particle centre to the contact point; force: (d, S, P) N, the
    force ON particle i at that contact; mask: (S, P) bool, the contacts to include (walls can be
    appended as extra slots); volume: (P,) m^3, the volume attributed to the particle (its
    Voronoi cell, or particle volume / solid fraction; in 2D the cell area times the disc
    thickness).
    Returns sigma: (P, d, d), sigma[p, a, b] = sum arm_a f_b / V, tension positive (a pressed
    particle has negative diagonal; :func:`stress_invariants` gives p > 0 for it). The
    antisymmetric part is (torque on the particle)/(2V) (in 2D): sigma is symmetric when the
    contact torques balance. Volumes <= 0 give sigma = 0.
    """
    arm, force = jnp.asarray(arm), jnp.asarray(force)
    d = arm.shape[0]
    if force.shape != arm.shape or mask.shape != arm.shape[1:]:
        raise ValueError(
            f"particle_stress: need arm, force (d, S, P) and mask (S, P); got {arm.shape}, "
            f"{force.shape}, {mask.shape}"
        )
    volume = jnp.asarray(volume, arm.dtype)
    w = mask.astype(arm.dtype)
    good = volume > 0
    inv_v = jnp.where(good, 1.0 / jnp.where(good, volume, 1.0), 0.0)
    rows = [
        jnp.stack([jnp.sum(w * arm[a] * force[b], axis=0) * inv_v for b in range(d)], -1)
        for a in range(d)
    ]
    return jnp.stack(rows, axis=-2)


def stress_invariants(sigma):
    """Pressure and von Mises stress of (P, d, d) stress tensors (tension positive), Pa.

    pressure = -tr(sigma)/d (compression positive).
    von_mises = sqrt(3/2 s:s), s = sigma + p I the deviator (d-dimensional). In 3D this is the
    usual equivalent stress (|sigma| in uniaxial tension, sqrt(3) tau in pure shear). In 2D it is
    the von Mises stress of the 3D state whose out-of-plane normal stress equals the in-plane
    mean (then the 3D deviator is the in-plane one): pure shear tau gives sqrt(3) tau, as in 3D.
    Returns (pressure (P,), von_mises (P,)); gradients finite at s = 0.
    """
    sigma = jnp.asarray(sigma)
    d = sigma.shape[-1]
    tr = jnp.trace(sigma, axis1=-2, axis2=-1)
    p = -tr / d
    dev = sigma + p[..., None, None] * jnp.eye(d, dtype=sigma.dtype)
    return p, _safe_sqrt(1.5 * jnp.sum(dev * dev, axis=(-2, -1)))


# --------------------------------------------------------------------------- reductions


def masked_percentiles(x, mask, qs: tuple):
    """Percentiles of the unmasked values, as numpy.percentile's default (linear) method.

    x: (N,); mask: (N,) bool, True = use; qs: tuple of percentiles in [0, 100] (static).
    The masked values are sorted to the end (+inf); with n used values the q-th percentile is
    interpolated linearly between the order statistics at (n - 1) q / 100. Returns
    (len(qs),) in x's dtype; all zeros when no value is used (documented choice: no NaN).
    """
    qs = tuple(float(q) for q in qs)
    if any(not 0.0 <= q <= 100.0 for q in qs):
        raise ValueError(f"masked_percentiles: percentiles must be in [0, 100], got {qs}")
    x = jnp.asarray(x)
    mask = jnp.asarray(mask, bool)
    xs = jnp.sort(jnp.where(mask, x, jnp.inf))
    n = jnp.sum(mask.astype(jnp.int32))
    last = jnp.maximum(n - 1, 0)
    q = jnp.asarray(qs, x.dtype) / 100.0
    h = last.astype(x.dtype) * q
    lo = jnp.clip(jnp.floor(h).astype(jnp.int32), 0, last)
    hi = jnp.minimum(lo + 1, last)
    x_lo, x_hi = xs[lo], xs[hi]
    # x_lo/x_hi are used values whenever n > 0; guard the n = 0 case (they are +inf there)
    x_lo = jnp.where(n > 0, x_lo, 0.0)
    x_hi = jnp.where(n > 0, x_hi, 0.0)
    return x_lo + (h - lo.astype(x.dtype)) * (x_hi - x_lo)
