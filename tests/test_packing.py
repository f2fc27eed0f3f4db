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

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dem_jax import creep
from dem_jax import packing as pk
from dem_jax.rollout import make_rollout
from dem_jax.simulate import Material, Scene, make_simulation
from dem_jax.space import spatial_order

_MAT = Material(
    normal=creep.CreepParams(k_maxwell=1e3, c_maxwell=1e1, k_kelvin=[2e3], c_kelvin=[5.0]),
    shear=creep.CreepParams(k_maxwell=5e2, c_maxwell=5.0, k_kelvin=[1e3], c_kelvin=[2.5]),
    mu=0.3,
)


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


def test_packings_are_numbered_in_cell_order():
    """Particles that touch sit at nearby indices (the engine's gathers stay in cache:
    space.spatial_order). The 200-sphere packing of the test above: the median index distance
    of touching pairs against that of random numberings (~0.29 P); in so small a box a pair
    across the slowest axis is still ~P / 4 apart, so the margin is modest."""
    p = pk.make_packing(3, 200, 1e-3, 0.2, seed=1)
    np.testing.assert_array_equal(
        spatial_order(p.pos, 2.0 * p.radius.max()), np.arange(p.n)
    )  # already in that order
    gap = pk.pair_overlaps(p.pos, p.radius, p.box[:-1])  # pairs i < j, -distance + r_i + r_j
    i, j = np.triu_indices(p.n, 1)
    near = gap > -0.05 * 2e-3  # within 5 % of a diameter: the contact network
    assert near.sum() > p.n  # a network, not a few pairs
    shipped = np.median(j[near] - i[near])
    rng = np.random.default_rng(0)
    shuffled = [
        np.median(np.abs(q[j[near]] - q[i[near]]))
        for q in (rng.permutation(p.n) for _ in range(10))
    ]
    assert shipped < 0.7 * min(shuffled)  # measured 29 against ~58


def packing_scene(p, order, **features) -> Scene:
    """The explicit scene of a 3D packing ``p`` (1 mm spheres, periodic sideways) with its
    particles numbered by ``order``: density 1000 kg/m^3, Coulomb friction, half list, dt 2 us,
    a 0.1 mm skin (``features``: other Scene fields)."""
    r = p.radius[order]
    m = 1000.0 * 4.0 / 3.0 * np.pi * r**3
    return Scene(
        dim=3,
        box=tuple(np.asarray(p.box[:-1])) + (p.top,),
        periodic=(True, True, False),
        radius=r,
        mass=m,
        inertia=0.4 * m * r**2,
        dt=2e-6,
        capacity=16,
        skin=0.1e-3,
        friction=True,
        half_list=True,
    ).replace(**features)


def test_the_physics_does_not_depend_on_the_numbering():
    """The explicit engine (creep normal + shear, Coulomb, spin; half list) on a packing and
    on a random renumbering of it (positions, velocities and radii permuted alike): the same
    trajectory, un-permuted, to round-off. Only the order of each particle's slot sums
    differs, and the collisions of 200 steps amplify that last-bit difference little
    (tolerance 1e-11 R, as tests/test_half_list.py for the same kind of difference)."""
    p = pk.make_packing(3, 200, 1e-3, 0.2, seed=1)
    perm = np.random.default_rng(7).permutation(p.n)
    vel = np.random.default_rng(8).normal(0.0, 0.05, p.pos.shape)  # m/s: collisions
    out = []
    for order in (np.arange(p.n), perm):
        sim = make_simulation(packing_scene(p, order))
        s0 = sim.init(jnp.asarray(p.pos[order]), jnp.asarray(vel[order]), _MAT)
        s, _ = jax.jit(make_rollout(sim, lambda mat, s: {}, 200, 1))(_MAT, s0)
        back = np.empty_like(np.asarray(s.pos))
        back[order] = np.asarray(s.pos)
        touching = int(jnp.sum(s.contacts.delta > 0))
        out.append((back, touching))
    assert out[0][1] == out[1][1] > p.n // 4  # contacts formed, the same in both
    np.testing.assert_allclose(out[1][0], out[0][0], rtol=0, atol=1e-11 * 1e-3)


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


def _packing_at(monkeypatch, capacity):
    """A small 2D packing (kept overlaps) whose compression starts with ``capacity`` partner
    slots; returns (packing, the capacities of the simulations it made)."""
    made = []
    orig = pk.make_simulation

    def make(scene):
        if not made:
            scene = scene.replace(capacity=capacity)
        made.append(scene.capacity)
        return orig(scene)

    monkeypatch.setattr(pk, "make_simulation", make)
    import dem_jax.rollout as ro

    monkeypatch.setattr(ro, "make_simulation", make)  # the growth builds its simulation there
    p = pk.make_packing(2, 40, 1e-3, 0.2, seed=2, overlaps="keep", cache=False)
    monkeypatch.undo()
    return p, made


def test_compression_overflow_grows_and_gives_the_packing_of_the_larger_capacity(monkeypatch):
    """Compression started with 4 slots (enough for the sparse insertion, not for the dense
    packing): the policy grows the buffers and repeats the chunk, and the packing equals the
    one compressed with the grown capacity from the start (same pairs found in every build:
    the extra slots only hold empty entries, which add exact zeros)."""
    grown, made = _packing_at(monkeypatch, 4)
    assert made[0] == 4 and len(made) >= 2 and made[-1] > 4
    ref, made_ref = _packing_at(monkeypatch, made[-1])
    assert len(made_ref) == 1
    np.testing.assert_allclose(grown.pos, ref.pos, rtol=0, atol=1e-12 * 1e-3)
    assert grown.info["steps"] == ref.info["steps"]


def test_compression_phases():
    """The state machine of the compression, one chunk reading at a time: approach until the
    load is reached, hold until calm and balanced, then (unless kept) move, relax twice from
    rest, read, and stop once on target."""
    goal = pk._Targets(
        v_approach=0.05, keep=False, f_high=1.0, f_low=0.01, narrow=1e-4, k_guess=0.5,
        t_chunk=10.0,
    )  # fmt: skip

    def read(f, calm=True, z=20.0):
        return pk._Reading(f_top=f, f_bottom=f, f_mean=f, calm=calm, z=z)

    ph = pk._Phase(v=-0.05)
    ph, quench = pk._advance(ph, read(0.3), goal)
    assert ph.name == "approach" and ph.v == -0.05 and not quench
    ph, _ = pk._advance(ph, read(1.2), goal)
    assert ph.name == "hold" and ph.v == 0.0
    ph, _ = pk._advance(ph, read(0.4, calm=False), goal)  # gave way: push on slowly
    assert ph.name == "hold" and ph.v == -0.2 * 0.05 and ph.held == 1
    ph, _ = pk._advance(ph, read(1.0, z=20.0), goal)  # calm, balanced: first unloading move
    assert ph.name == "unload" and ph.points == ((20.0, 1.0),)
    assert ph.v == pytest.approx(((20.0 + (1.0 - 0.01) / 0.5) - 20.0) / 10.0)
    for _ in range(2):  # two relax chunks from rest
        ph, quench = pk._advance(ph, read(0.5), goal)
        assert quench and ph.v == 0.0 and ph.name == "unload"
    ph, quench = pk._advance(ph, read(0.011, z=21.9), goal)  # within 30 % of f_low: done
    assert ph.name == "done" and not quench and len(ph.points) == 2
    kept = pk._advance(pk._Phase("hold"), read(1.0), goal._replace(keep=True))[0]
    assert kept.name == "done" and kept.points == ()


def test_equilibrium_hold_servoes_the_platen_to_the_load():
    """packing.equilibrium: the hold moves the platen by EQ_GAIN x the force error / the
    stiffness guess per chunk (up when overloaded, down when underloaded), ends when static
    with both walls within EQ_FORCE of the load, and gives up (unsettled) after EQ_HOLD chunks."""
    goal = pk._Targets(
        v_approach=0.05, keep=True, f_high=1.0, f_low=0.01, narrow=1e-4, k_guess=0.5,
        t_chunk=10.0, equilibrium=True,
    )  # fmt: skip

    def read(f, still=False):
        return pk._Reading(f_top=f, f_bottom=f, f_mean=f, calm=True, z=20.0, still=still)

    hold = pk._Phase("hold")
    up = pk._advance(hold, read(1.2), goal)[0]
    assert up.name == "hold" and up.v == pytest.approx(pk.EQ_GAIN * 0.2 / 0.5 / 10.0)
    assert pk._advance(hold, read(0.9), goal)[0].v < 0.0
    assert pk._advance(hold, read(1.005), goal)[0].name == "hold"  # balanced, still moving
    assert pk._advance(hold, read(1.02, still=True), goal)[0].name == "hold"  # 2 % off
    assert pk._advance(hold, read(1.005, still=True), goal)[0].name == "done"
    late = hold._replace(held=pk.EQ_HOLD - 1)
    assert pk._advance(late, read(1.3), goal)[0].name == "unsettled"


def _constraint_ratio(p) -> float:
    """Contacts (particle-particle and particle-wall, overlap > 0) over the degrees of freedom
    dim x (non-rattlers): at least 1 for a frictionless packing in static equilibrium
    (isostatic counting, Z >= 2 dim; O'Hern et al. 2003: the excess ~ sqrt(pressure))."""
    n = len(p.radius)
    i, j = np.triu_indices(n, 1)
    touch = pk.pair_overlaps(p.pos, p.radius, p.box[:-1]) > 0
    z_w = (p.pos[:, -1] - p.radius < p.bottom).astype(int)
    z_w += (p.pos[:, -1] + p.radius > p.top).astype(int)
    z = np.bincount(i[touch], minlength=n) + np.bincount(j[touch], minlength=n) + z_w
    dim = p.pos.shape[1]
    return (int(touch.sum()) + int(z_w.sum())) / (dim * int(np.sum(z > 0)))


def test_equilibrium_packing_is_static_at_its_pressure_with_a_complete_network():
    """A frictionless packing in static equilibrium under a load has at least the isostatic
    contact number 2 dim on its non-rattlers (O'Hern et al. 2003: Z - Z_iso ~ sqrt(pressure)),
    :func:`_constraint_ratio` >= 1. The equilibrium hold gets there, both walls within 1 % of
    the load; the calm hold of the same seed stops while the packing still rearranges, below
    it (measured, 150 spheres: 1.096 against 0.853; 2D relaxes faster: 80 discs 1.08 and
    1.006)."""
    kw = dict(seed=1, overlaps="keep", cache=False)
    eq = pk.make_packing(3, 150, 1e-3, 0.2, equilibrium=True, **kw)
    calm = pk.make_packing(3, 150, 1e-3, 0.2, **kw)
    assert eq.info["converged"]
    for side in ("pressure_top", "pressure_bottom"):
        assert eq.info[side] == pytest.approx(3e-3, rel=pk.EQ_FORCE)
    assert _constraint_ratio(eq) >= 1.0 > _constraint_ratio(calm)
