"""The seeded packing generator: deterministic, no overlaps after the removal, dense.

Packing-fraction bounds. Frictionless spheres compressed into a jammed state reach random close
packing, phi_J ~ 0.64 (O'Hern et al., PRE 68, 011306 (2003): 0.639 quasi-static; faster
compressions jam a little lower, ~0.62-0.64); a little polydispersity (here radii +-10%) raises
it slightly. Bidisperse / polydisperse frictionless discs jam at ~0.84 (0.842, same reference);
monodisperse discs would crystallise (hexagonal 0.907), which the polydispersity prevents.
Near a flat wall the first layer is less dense, so the bounds apply to the central slab one
diameter away from each wall (``bulk_fraction``): 3D in [0.60, 0.655] (above: a crystallised
or overlapping sample; below: not jammed), 2D in [0.80, 0.86] (0.86 is below any hexagonal
order). The whole cell, wall layers included, is ~2-4% lower.
"""

import numpy as np
import pytest

from dem_jax import packing as pk


def _check_no_overlap(p):
    ov = pk.pair_overlaps(p.pos, p.radius, p.box[:-1])
    assert ov.max() < 0.0  # strictly apart: the removal leaves a 1e-6 relative gap
    z = p.pos[:, -1]
    assert np.all(z - p.radius > p.bottom) and np.all(z + p.radius < p.top)
    lateral = np.asarray(p.box[:-1])
    assert np.all(p.pos[:, :-1] >= 0) and np.all(p.pos[:, :-1] < lateral)


def test_deterministic_for_a_seed_and_no_overlaps_2d():
    a = pk.make_packing(2, 60, 1e-3, 0.2, seed=0, pressure=5e-3, cache=False)
    b = pk.make_packing(2, 60, 1e-3, 0.2, seed=0, pressure=5e-3)  # cached (or made again)
    np.testing.assert_array_equal(a.pos, b.pos)
    np.testing.assert_array_equal(a.radius, b.radius)
    assert a.box == b.box and a.fraction == b.fraction
    assert a.info["converged"]
    _check_no_overlap(a)
    # the removal shrank the radii by the largest overlap of the unloaded packing (small)
    assert 1.0 - a.info["shrink"] < 1e-3
    assert 0.80 <= a.bulk_fraction <= 0.86, a.bulk_fraction
    assert 0.78 <= a.fraction <= a.bulk_fraction + 0.01
    # polydispersity: uniform radii in r (1 +- p/2)
    r = a.radius / a.info["shrink"]
    assert 0.9e-3 <= r.min() and r.max() <= 1.1e-3 and r.max() - r.min() > 0.15e-3


def test_dense_3d_packing_no_overlaps():
    p = pk.make_packing(3, 200, 1e-3, 0.2, seed=1)
    assert p.info["converged"]
    _check_no_overlap(p)
    assert 0.60 <= p.bulk_fraction <= 0.655, p.bulk_fraction
    assert 0.57 <= p.fraction <= p.bulk_fraction
    # the unloading left overlaps of order final_pressure only (1e-5): a tiny shrink
    assert p.info["max_relative_overlap"] < 5e-4


def test_insertion_depends_on_the_seed_only():
    rad = np.full(30, 1.0)
    a = pk.random_sequential_addition(rad, [12.0, 12.0], 12.0, np.random.default_rng(5))
    b = pk.random_sequential_addition(rad, [12.0, 12.0], 12.0, np.random.default_rng(5))
    c = pk.random_sequential_addition(rad, [12.0, 12.0], 12.0, np.random.default_rng(6))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert pk.pair_overlaps(a, rad, [12.0, 12.0]).max() <= 0.0


def test_slab_fraction_of_a_single_sphere_and_disc():
    # a sphere of radius 1 centred in a 4 x 4 x [0, 4] cell: 4/3 pi / 64
    f = pk.slab_fraction(np.array([[2.0, 2.0, 2.0]]), np.array([1.0]), [4.0, 4.0], 0.0, 4.0)
    assert f == pytest.approx(4.0 / 3.0 * np.pi / 64.0, rel=1e-12)
    # its upper half only
    f = pk.slab_fraction(np.array([[2.0, 2.0, 2.0]]), np.array([1.0]), [4.0, 4.0], 2.0, 4.0)
    assert f == pytest.approx(2.0 / 3.0 * np.pi / 32.0, rel=1e-12)
    f = pk.slab_fraction(np.array([[2.0, 2.0]]), np.array([1.0]), [4.0], 1.0, 3.0)
    assert f == pytest.approx(np.pi / 8.0, rel=1e-12)


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="polydispersity"):
        pk.make_packing(3, 100, 1e-3, polydispersity=1.5)
    with pytest.raises(ValueError, match="insert_fraction"):
        pk.make_packing(3, 100, 1e-3, insert_fraction=0.5)
    with pytest.raises(ValueError, match="too short"):
        pk.make_packing(3, 10, 1e-3)
    with pytest.raises(ValueError, match="overlaps"):
        pk.make_packing(2, 60, 1e-3, overlaps="shrink")
