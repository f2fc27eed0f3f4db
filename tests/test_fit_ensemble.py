"""Fits over ensembles: fit_bulk_many against fit_bulk one by one; multi-start DEM refinement."""

import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dem_jax import creep
from fitting import bulk, dem
from fitting.bulk import FitError

T = np.geomspace(0.5, 500.0, 40)


def _curves():
    """One Kelvin unit: exact on a shorter window (padded in the batch), and 0.3% noisy."""
    a = bulk.compliance(3e-6, [1e-6], [30.0], 5e8, T[:31])
    b = bulk.compliance(1e-6, [2e-6], [60.0], 2e9, T)
    noisy = b * (1.0 + 0.003 * np.random.default_rng(0).standard_normal(T.size))
    return [(T[:31], a), (T, noisy)]


def test_fit_bulk_many_equals_fits_one_by_one():
    """Same objective and starts per curve: the batch finds each curve's own optimum. The only
    difference is the stopping rule (the batch runs until every member stopped, ftol = 1e-10
    relative in the loss), which moves the parameters by far less than 1e-4 relative."""
    curves = _curves()
    opts = dict(starts=2)
    many = bulk.fit_bulk_many(curves, 1, **opts)
    assert len(many) == 2
    for (t, y), m in zip(curves, many, strict=True):
        one = bulk.fit_bulk((t, y), 1, **opts)
        np.testing.assert_allclose(m.params, one.params, rtol=1e-4)
        # rms of the relative residual: round-off level (1e-16) on the exact curve, the 0.3%
        # noise on the noisy one; equal within 1e-4 relative or 1e-12 absolute
        assert m.rms_relative == pytest.approx(one.rms_relative, rel=1e-4, abs=1e-12)
        assert m.time.shape == t.shape  # the padding is not part of the result
    # the exact curve is recovered, so the padded points did not enter its fit
    np.testing.assert_allclose(many[0].params, [3e-6, 5e8, 1e-6, 30.0], rtol=1e-6)
    assert 0.002 < many[1].rms_relative < 0.004  # the noise, not a misfit
    with pytest.raises(FitError, match="curve 1: 3 points are too few"):
        bulk.fit_bulk_many([curves[0], (T[:3], curves[1][1][:3])], 1)


# The lattice column of tests/test_fit_dem.py, shortened: 27 spheres, 1600 steps.
OV = ["lattice.counts=[3, 3, 3]", "time.record_every=50", "load.ramp=0.004", "time.dt=2e-5"]
TRUE = creep.CreepParams(k_maxwell=1e3, c_maxwell=200.0, k_kelvin=[2e3], c_kelvin=[80.0])
T_DATA = np.geomspace(0.008, 0.03, 8)


def test_multi_start_keeps_the_best_start():
    with open("configs/lattice_creep.toml", "rb") as fh:
        raw = tomllib.load(fh)
    prob = dem.make_problem(raw, T_DATA, np.ones_like(T_DATA), TRUE, None, overrides=OV)
    data = np.asarray(jax.jit(prob.simulate)(jnp.asarray(prob.theta_fixed)))
    prob = dem.make_problem(raw, T_DATA, data, TRUE, None, overrides=OV)
    truth = dem._theta(TRUE)
    # start_points: row 0 is the guess; the others move only the free parameters
    prob.free = np.array([True, True, False, True])
    pts = dem.start_points(prob, truth, 3, spread=0.3, seed=1)
    assert pts.shape == (3, 4) and np.array_equal(pts[0], truth)
    assert np.all(pts[1:, 2] == truth[2]) and np.all(pts[1:, [0, 1, 3]] != truth[[0, 1, 3]])
    prob.free = np.ones(4, bool)
    # a far start first (every parameter / 2.5), a near one second (x1.1): one LM iteration
    # each; a third start 4x stiffer needs a smaller step than the scene's dt (its stable
    # step 1.6e-5 s < 2e-5 s): skipped, never simulated, never chosen
    far, near, stiff = truth - np.log(2.5), truth + np.log(1.1), truth + np.log(4.0)
    assert prob.step_limit(stiff) < prob.dt < prob.step_limit(far)
    best, results, losses = dem.multi_start(prob, np.stack([far, near, stiff]), max_iter=1)
    assert len(results) == 3 and losses[:2] == [r.loss_history[-1] for r in results[:2]]
    assert best == 1 and losses[1] < losses[0]
    assert losses[2] == np.inf and not results[2].loss_history
    assert results[2].events[0]["event"].startswith(dem.HELD)
    # the winner is the start that ended nearer the truth
    err = [np.max(np.abs(r.theta - truth)) for r in results[:2]]
    assert err[1] < err[0]
