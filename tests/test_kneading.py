"""Kneading measures (dem_jax/kneading.py): mixing index, velocity gradient, shear rate,
Love–Weber stress, percentiles and bin means, against exact values and numpy."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dem_jax import kneading as kn

# jitted once per shape: op-by-op dispatch of the eager functions costs seconds on this machine
_cells = jax.jit(kn.cylinder_cells, static_argnums=(4, 5))
_lacey = jax.jit(kn.lacey_index, static_argnums=(2, 3))
_vgrad = jax.jit(kn.velocity_gradient)
_rate = jax.jit(kn.shear_rate)
_stress = jax.jit(kn.particle_stress)
_inv = jax.jit(kn.stress_invariants)
_bin_mean = jax.jit(kn.bin_mean, static_argnums=2)

# --------------------------------------------------------------------------- binning


def test_cylinder_cells_matches_a_numpy_loop_in_2d_and_3d():
    rng = np.random.default_rng(0)
    c = np.array([0.5, -0.2, 0.0])
    pos = c + rng.uniform(-1.2, 1.2, (400, 3))
    r_in, r_out, n_r, n_t = 0.2, 1.0, 3, 8
    z_edges = np.array([-0.5, 0.0, 0.7])
    cell3 = np.asarray(_cells(pos, c, r_in, r_out, n_r, n_t, z_edges))
    cell2 = np.asarray(_cells(pos[:, :2], c[:2], r_in, r_out, n_r, n_t))
    for p, (x, y, z) in enumerate(pos - c):
        r, th = math.hypot(x, y), math.atan2(y, x)
        want = -1
        if r_in <= r < r_out:
            want = int((r - r_in) / (r_out - r_in) * n_r) * n_t + int(
                (th + math.pi) / (2 * math.pi) * n_t
            )
        assert cell2[p] == want
        want3 = (
            -1 if want < 0 or not -0.5 <= z + c[2] < 0.7 else want + (z + c[2] >= 0.0) * n_r * n_t
        )
        assert cell3[p] == want3
    assert cell3.dtype == np.int32


# --------------------------------------------------------------------------- mixing


def test_lacey_segregated_is_zero():
    # 10 cells of 20 particles; cells 0..3 fully tagged: s^2 = s0^2 exactly, so M = 0 (round-off)
    cell = np.repeat(np.arange(10), 20)
    tag = cell < 4
    assert abs(float(_lacey(tag, cell, 10))) < 1e-12
    # unequal cell sizes and ignored particles (-1, and a cell below min_count) do not change it
    cell2 = np.concatenate([cell, [-1, -1, 10, 10]])
    tag2 = np.concatenate([tag, [True, False, True, False]])
    assert abs(float(_lacey(tag2, cell2, 11, min_count=3))) < 1e-12


def test_lacey_random_binomial_is_one_within_sampling_error():
    # C cells of n particles, each tagged with probability p independently. With p estimated from
    # the sample, E[s^2] = sr^2 (1 - 1/C) exactly, so E[M] ~ 1 + 1/(C (n - 1)); the spread of one
    # M is ~ sqrt(2/C)/(n - 1) (s^2/sr^2 ~ chi^2_{C-1}/C). Over K seeds the mean must lie within
    # 4 standard errors of the expectation.
    c_cells, n, p, k = 50, 40, 0.3, 400
    cell = jnp.repeat(jnp.arange(c_cells), n)
    keys = jax.random.split(jax.random.PRNGKey(1), k)
    tags = jax.vmap(lambda key: jax.random.bernoulli(key, p, (c_cells * n,)))(keys)
    m = np.asarray(jax.jit(jax.vmap(lambda t: kn.lacey_index(t, cell, c_cells)))(tags))
    sd_one = math.sqrt(2.0 / c_cells) / (n - 1)
    expect = 1.0 + 1.0 / (c_cells * (n - 1))
    assert abs(m.mean() - expect) < 4 * sd_one / math.sqrt(k)
    assert 0.5 * sd_one < m.std() < 1.5 * sd_one  # the spread itself is the predicted one


def test_lacey_undefined_is_zero_not_nan():
    cell = np.repeat(np.arange(5), 4)
    assert float(_lacey(np.zeros(20, bool), cell, 5)) == 0.0  # nothing tagged
    assert float(_lacey(np.ones(20, bool), -np.ones(20, int), 5)) == 0.0  # no cell


# --------------------------------------------------------------------------- kinematics


def _random_neighbours(rng, d, s, p, n_used):
    dx = rng.normal(size=(d, s, p))
    mask = np.arange(s)[:, None] < n_used[None, :]
    return dx, mask


@pytest.mark.parametrize("d", [2, 3])
def test_velocity_gradient_recovers_an_affine_field(d):
    rng = np.random.default_rng(d)
    s, p = 8, 50
    L = rng.normal(size=(p, d, d))
    n_used = rng.integers(d, s + 1, p)  # at least d neighbours, a varying number
    dx, mask = _random_neighbours(rng, d, s, p, n_used)
    dv = np.einsum("pab,bsp->asp", L, dx)
    dv = np.where(mask, dv, rng.normal(size=dv.shape))  # garbage in unused slots is ignored
    got = np.asarray(_vgrad(dx, dv, mask))
    # exact up to the round-off of the d x d solve: forward error <~ eps cond(A) |L|. 1e-12 where
    # the neighbours are well spread (cond(A) < 1e3, most particles); with only d random
    # neighbours a few are nearly collinear (cond up to ~1e5): 64 eps cond |L| there
    a_mat = np.einsum("asp,bsp->pab", dx * mask, dx)
    cond = np.linalg.cond(a_mat)
    err = np.abs(got - L).max(axis=(1, 2))
    good = cond < 1e3
    assert good.mean() > 0.8
    assert np.all(err[good] < 1e-12)
    bound = 64 * np.finfo(float).eps * cond * np.abs(L).max(axis=(1, 2))
    assert np.all(err[~good] < bound[~good])


@pytest.mark.parametrize("d", [2, 3])
def test_velocity_gradient_too_few_or_degenerate_neighbours_is_zero(d):
    rng = np.random.default_rng(7)
    s, p = 6, 4
    dx = rng.normal(size=(d, s, p))
    dv = rng.normal(size=(d, s, p))
    mask = np.zeros((s, p), bool)
    mask[: d - 1, 1] = True  # particle 1: d - 1 neighbours; particle 0: none
    mask[:, 2] = True
    dx[:, :, 2] = np.outer(rng.normal(size=d), rng.normal(size=s))  # collinear neighbours
    mask[:, 3] = True  # a regular particle
    got = np.asarray(_vgrad(dx, dv, mask))
    assert np.all(got[:3] == 0.0)
    assert np.all(np.isfinite(got)) and np.any(got[3] != 0.0)


def test_velocity_gradient_min_spread_rejects_nearly_collinear_neighbours():
    # two neighbours 2 degrees apart from opposite sides: det A / (tr A / 2)^2 = sin^2(2 deg)
    # ~ 1.2e-3: kept (and fitted exactly) by default, rejected with min_spread = 0.05
    a = math.radians(2.0)
    dx = np.array([[1.0, -math.cos(a)], [0.0, -math.sin(a)]])[:, :, None]  # (2, 2, 1)
    L = np.array([[0.3, 1.0], [-0.5, 0.2]])
    dv = np.einsum("ab,bsp->asp", L, dx)
    mask = np.ones((2, 1), bool)
    np.testing.assert_allclose(np.asarray(_vgrad(dx, dv, mask))[0], L, atol=1e-10)
    got = np.asarray(jax.jit(kn.velocity_gradient, static_argnums=3)(dx, dv, mask, 0.05))
    assert np.all(got == 0.0)


def test_shear_rate_of_simple_shear_rotation_and_expansion():
    g = 3.7
    for d in (2, 3):
        shear = np.zeros((d, d))
        shear[0, 1] = g  # v_x = g y
        rot = np.zeros((d, d))
        rot[0, 1], rot[1, 0] = 2.0, -2.0  # rigid rotation
        expand = 1.3 * np.eye(d)  # isotropic expansion
        rates = np.asarray(_rate(np.stack([shear, rot, expand, -shear])))
        np.testing.assert_allclose(rates, [g, 0.0, 0.0, g], rtol=1e-14, atol=1e-14)


def test_shear_rate_in_float32_keeps_dtype():
    L = jnp.asarray(np.array([[[0.0, 2.0], [0.0, 0.0]]]), jnp.float32)
    r = _rate(L)
    assert r.dtype == jnp.float32 and abs(float(r[0]) - 2.0) < 1e-6


def test_gradients_finite_at_zero_velocity_and_no_neighbours():
    rng = np.random.default_rng(3)
    d, s, p = 2, 5, 3
    dx = jnp.asarray(rng.normal(size=(d, s, p)))
    dv = jnp.zeros((d, s, p))  # no motion: shear rate 0, the sqrt's kink
    mask = np.ones((s, p), bool)
    mask[:, 0] = False  # a particle without neighbours

    def mean_rate(dx, dv):
        return jnp.mean(kn.shear_rate(_vgrad(dx, dv, mask)))

    gx, gv = jax.jit(jax.grad(mean_rate, argnums=(0, 1)))(dx, dv)
    assert np.all(np.isfinite(gx)) and np.all(np.isfinite(gv))

    def mean_p_q(force):
        sig = kn.particle_stress(dx, force, mask, jnp.ones(p))
        pr, q = _inv(sig)
        return jnp.mean(pr) + jnp.mean(q)

    gf = jax.jit(jax.grad(mean_p_q))(jnp.zeros((d, s, p)))  # zero force: von Mises' kink
    assert np.all(np.isfinite(gf))

    # the pressure part is linear: d mean(p)/d f = -arm / (d V P) on the used slots
    def mean_p(force):
        return jnp.mean(kn.stress_invariants(kn.particle_stress(dx, force, mask, 1.0))[0])

    gp = jax.jit(jax.grad(mean_p))(jnp.zeros((d, s, p)))
    np.testing.assert_allclose(gp, np.where(mask, -dx / (d * p), 0.0), rtol=1e-14, atol=1e-15)


# --------------------------------------------------------------------------- stress


@pytest.mark.parametrize("d", [2, 3])
def test_love_weber_stress_of_a_compressed_cubic_lattice(d):
    # a simple cubic lattice of spacing a = 2R, every contact pressed by F: each particle has 2d
    # contacts (arm R e, force -F e on it) and a cell volume a^d (2D: a^2 times thickness t).
    # Continuum stress: force / face area, sigma = -F / a^(d-1) (/ t in 2D) on the diagonal.
    rad, f, t = 1e-3, 0.7, 2e-3
    a = 2 * rad
    e = np.concatenate([np.eye(d), -np.eye(d)]).T  # (d, 2d) unit arms
    p = 3
    arm = np.repeat((rad * e)[:, :, None], p, axis=2)
    force = -f * arm / rad
    vol = a**d * (t if d == 2 else 1.0)
    sig = np.asarray(_stress(arm, force, np.ones((2 * d, p), bool), np.full(p, vol)))
    area = a ** (d - 1) * (t if d == 2 else 1.0)
    np.testing.assert_allclose(sig, np.broadcast_to(-f / area * np.eye(d), (p, d, d)), rtol=1e-14)
    pr, q = _inv(sig)
    np.testing.assert_allclose(pr, f / area, rtol=1e-14)
    np.testing.assert_allclose(q, 0.0, atol=1e-9 * f / area)  # isotropic: no deviator


def test_stress_symmetric_iff_contact_torques_balance():
    rng = np.random.default_rng(5)
    s, p = 6, 10
    arm = rng.normal(size=(2, s, p))
    force = rng.normal(size=(2, s, p))
    torque = np.sum(arm[0] * force[1] - arm[1] * force[0], axis=0)  # (P,) on each particle
    vol = rng.uniform(1.0, 2.0, p)
    mask = np.ones((s, p), bool)
    sig = np.asarray(_stress(arm, force, mask, vol))
    # antisymmetric part = torque / (2V), a Love–Weber identity
    np.testing.assert_allclose((sig[:, 0, 1] - sig[:, 1, 0]) / 2, torque / (2 * vol), rtol=1e-12)
    # cancel the torque with a force along the perpendicular of the last arm: symmetric stress
    a_last = arm[:, -1]
    perp = np.stack([-a_last[1], a_last[0]]) / np.sum(a_last**2, axis=0)
    force[:, -1] -= torque * perp
    sig = np.asarray(_stress(arm, force, mask, vol))
    np.testing.assert_allclose(sig[:, 0, 1], sig[:, 1, 0], rtol=1e-12, atol=1e-13)


def test_von_mises_uniaxial_and_pure_shear():
    sig3 = np.zeros((2, 3, 3))
    sig3[0, 0, 0] = 5.0  # uniaxial tension: q = |sigma|, p = -5/3
    sig3[1, 0, 1] = sig3[1, 1, 0] = 2.0  # pure shear: q = sqrt(3) tau
    p3, q3 = _inv(sig3)
    np.testing.assert_allclose(q3, [5.0, 2.0 * math.sqrt(3)], rtol=1e-14)
    np.testing.assert_allclose(p3, [-5.0 / 3, 0.0], atol=1e-14)
    p2, q2 = _inv(sig3[1:, :2, :2])  # the same shear in 2D
    np.testing.assert_allclose(q2, [2.0 * math.sqrt(3)], rtol=1e-14)


# --------------------------------------------------------------------------- reductions


def test_masked_percentiles_equal_numpy():
    rng = np.random.default_rng(11)
    qs = (0.0, 10.0, 50.0, 90.0, 99.0, 100.0)
    f = jax.jit(kn.masked_percentiles, static_argnums=2)
    for n_used in (1, 2, 7, 100):
        x = rng.normal(size=120)
        mask = np.zeros(120, bool)
        mask[rng.choice(120, n_used, replace=False)] = True
        got = np.asarray(f(x, mask, qs))
        np.testing.assert_allclose(got, np.percentile(x[mask], qs), rtol=1e-13, atol=1e-15)
    assert np.all(np.asarray(f(x, np.zeros(120, bool), qs)) == 0.0)  # nothing used: 0
    with pytest.raises(ValueError, match="percentiles"):
        kn.masked_percentiles(x, mask, (50.0, 101.0))


def test_bin_mean_equals_a_numpy_loop():
    rng = np.random.default_rng(13)
    n_cells = 7
    cell = rng.integers(-1, n_cells - 1, 300)  # -1 ignored; the last cell stays empty
    vals = rng.normal(size=(300, 3))
    means, counts = _bin_mean(vals, cell, n_cells)
    for c in range(n_cells):
        sel = cell == c
        assert int(counts[c]) == sel.sum()
        want = vals[sel].mean(axis=0) if sel.any() else np.zeros(3)
        np.testing.assert_allclose(np.asarray(means[c]), want, rtol=1e-13, atol=1e-15)
    assert int(counts[-1]) == 0
