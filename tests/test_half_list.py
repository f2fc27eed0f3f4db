"""Half neighbour lists (``neighbors.pairs = "half"``): each pair once, the reaction gathered.

The list is checked against the full list of the same positions (every pair in exactly one row,
``rev`` pointing at the slot that holds it, ownership kept over rebuilds); the engine against
the full-list engine on the same scenes: the pair forces of a full list are exact negatives
of each other (the same subtractions with the operands swapped), so the two differ only in the
order of the slot sums, round-off that the chaotic dynamics of a gas amplifies slowly.
Gradients through half lists are checked against central differences by the tests of the
scenes that use them (``neighbors.pairs = "auto"``: tests/test_lattice.py, test_fit_dem.py,
test_quasistatic.py, test_python_api.py).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dem_jax import creep
from dem_jax.neighbors import neighbor_list, own_sum, partner_sum, slot_sum
from dem_jax.rollout import grow, make_rollout, run
from dem_jax.simulate import Material, Scene, energies, make_simulation

R, RHO = 1e-3, 1000.0
P_N = creep.CreepParams(k_maxwell=1e3, c_maxwell=1e3, k_kelvin=[2e3, 5e3], c_kelvin=[20.0, 500.0])
P_T = creep.CreepParams(k_maxwell=5e2, c_maxwell=5e2, k_kelvin=[1e3, 2.5e3], c_kelvin=[10.0, 250.0])


def _random(seed, box, n, r=(0.1, 0.3)):
    rng = np.random.default_rng(seed)
    box = np.asarray(box, float)
    return rng.uniform(0, 1, (n, box.size)) * box, rng.uniform(*r, n)


def _pairs(idx):
    idx = np.asarray(idx)
    n = idx.shape[0]
    return {(i, int(j)) for i in range(n) for j in idx[i] if j < n}


def _check_half(full, half):
    """Every pair of the full list ``full`` in exactly one row of ``half``, and ``rev`` of the
    other particle pointing at that slot."""
    n, width = half.idx.shape
    pairs, owned = _pairs(full.idx), _pairs(half.idx)
    assert owned <= pairs
    assert {(j, i) for i, j in owned} | owned == pairs  # every pair, from one side
    assert not owned & {(j, i) for i, j in owned}  # and only from one
    idx, rev = np.asarray(half.idx), np.asarray(half.rev)
    held = set()
    for i in range(n):
        for f in rev[i]:
            if f == width * n:
                continue
            s, j = divmod(int(f), n)
            assert idx[j, s] == i  # the slot of i in its owner's row
            held.add((i, j))
    assert held == {(j, i) for i, j in owned}
    assert np.all(np.diff(idx, axis=1) >= 0)  # rows ascending, sentinel last


@pytest.mark.parametrize(
    "box,periodic,n",
    [((6.0, 5.0, 7.0), (True,) * 3, 400), ((9.0, 8.0), (True, False), 300)],
    ids=["3d-periodic", "2d-mixed"],
)
def test_half_list_holds_every_pair_once(box, periodic, n):
    box = np.asarray(box)
    pos, rad = _random(0, box, n)
    full = neighbor_list(box, periodic, 40, 0.05, 0.3).allocate(pos, rad)
    fns = neighbor_list(box, periodic, 40, 0.05, 0.3, half=True)
    half = fns.allocate(pos, rad)
    assert half.idx.shape == half.rev.shape == (n, 20) and not bool(half.overflow)
    _check_half(full, half)
    # moved and rebuilt: the pairs of both lists keep their owner, new ones are shared out
    moved = pos + np.random.default_rng(1).normal(0, 0.05, pos.shape)
    full2 = neighbor_list(box, periodic, 40, 0.05, 0.3).allocate(moved, rad)
    half2 = fns.build(jnp.asarray(moved), jnp.asarray(rad), half)
    _check_half(full2, half2)
    before, after = _pairs(half.idx), _pairs(half2.idx)
    both = _pairs(full.idx) & _pairs(full2.idx)
    assert len(both) > 0.5 * len(_pairs(full2.idx))
    assert {p for p in both if p in before} == {p for p in both if p in after}


def test_half_list_of_a_lattice_is_balanced_and_overflows_honestly():
    """On a periodic simple-cubic lattice every particle owns 3 of its 6 pairs (the upper
    half space); a capacity below the 6 the search needs sets overflow with the count."""
    n, a = 6, 2.0 * R * 0.99
    g = (np.arange(n) + 0.5) * a
    pos = np.stack([x.ravel() for x in np.meshgrid(g, g, g, indexing="ij")], axis=-1)
    rad = np.full(len(pos), R)
    box = (n * a,) * 3
    half = neighbor_list(box, (True,) * 3, 6, 0.1 * R, R, half=True).allocate(pos, rad)
    counts = np.sum(np.asarray(half.idx) < len(pos), axis=1)
    assert np.all(counts == 3) and int(half.max_count) == 6
    with pytest.raises(ValueError, match="neighbors.capacity to at least 6"):
        neighbor_list(box, (True,) * 3, 4, 0.1 * R, R, half=True).allocate(pos, rad)


def test_partner_sum_is_zero_for_full_lists():
    box = np.array([6.0, 5.0, 7.0])
    pos, rad = _random(2, box, 100)
    full = neighbor_list(box, (True,) * 3, 40, 0.05, 0.3).allocate(pos, rad)
    x = jnp.ones((3,) + full.idx.T.shape)
    np.testing.assert_array_equal(partner_sum(x, full), np.zeros((3, 100)))


@pytest.mark.parametrize("lead", [(), (3,), (2, 3)])
def test_slot_sums_match_a_loop_over_the_pairs(lead):
    """own_sum, partner_sum and slot_sum of random slot values ((lead) + (W, P)) against a
    NumPy loop over the owned pairs: the owner i sums its slots, the partner j the slots that
    hold it, in any layout of leading axes (the gathers run per component and reverse slot,
    the sentinel reads 0)."""
    box = np.array([6.0, 5.0, 7.0])
    pos, rad = _random(3, box, 300)
    half = neighbor_list(box, (True,) * 3, 40, 0.05, 0.3, half=True).allocate(pos, rad)
    idx = np.asarray(half.idx)
    n, width = idx.shape
    x = np.random.default_rng(4).normal(size=lead + (width, n))
    x = np.where(idx.T < n, x, 0.0)  # empty slots hold zeros, as the contact law leaves them
    own, other = np.zeros(lead + (n,)), np.zeros(lead + (n,))
    for i in range(n):
        for s_ in range(width):
            j = idx[i, s_]
            if j < n:
                own[..., i] += x[..., s_, i]
                other[..., j] += x[..., s_, i]
    xj = jnp.asarray(x)
    np.testing.assert_allclose(own_sum(xj), own, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(partner_sum(xj, half), other, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(slot_sum(xj, half), own + other, rtol=1e-13, atol=1e-13)
    assert np.count_nonzero(np.asarray(half.rev) < width * n) > 50  # pairs to gather


def _gas(seed=0, n_side=5, spacing=2.02 * R, v=0.3, dim=3):
    g = (np.arange(n_side) + 0.5) * spacing
    pos = np.stack([x.ravel() for x in np.meshgrid(*([g] * dim), indexing="ij")], axis=-1)
    vel = np.random.default_rng(seed).normal(0, v, pos.shape)
    return pos, vel - vel.mean(axis=0), n_side * spacing


def _scene(pos, side, dim, **kw):
    r = np.full(len(pos), R)
    m = RHO * 4 / 3 * np.pi * r**3
    kw.setdefault("dt", 5e-6)
    kw.setdefault("capacity", 12)
    kw.setdefault("skin", 0.3 * R)
    box, periodic = (side,) * dim, (True,) * dim
    return Scene(
        dim=dim, box=box, periodic=periodic, radius=r, mass=m, inertia=0.4 * m * R**2, **kw
    )


def _both(scene, mat, pos, vel, steps, every, measure):
    out = []
    for half in (False, True):
        sim = make_simulation(scene.replace(half_list=half))
        s0 = sim.init(pos, vel, mat)
        out.append(jax.jit(make_rollout(sim, measure, every, steps // every))(mat, s0))
    return out


@pytest.mark.parametrize("dim", [3, 2])
def test_half_list_runs_the_full_list_physics(dim):
    """A creeping, frictional, spinning gas through several rebuilds: the same trajectory,
    forces, torques, contact counts and energies as with the full list, to round-off. The two
    differ first in the last bit of a slot sum (step 10: 2e-16 of the largest force) and the
    collisions amplify that ~10x per 100 steps (positions 2e-15 R at step 100, 8e-14 R at
    300, 7e-12 R at 1000): 300 steps, tolerances 100x what was measured."""
    pos, vel, side = _gas(dim=dim, n_side=5 if dim == 3 else 8)
    scene = _scene(pos, side, dim, friction=True)
    mat = Material(normal=P_N, shear=P_T, mu=0.3)

    def measure(m, s):
        e = energies(scene.replace(half_list=s.nbrs.rev is not None), m, s)
        touch = s.contacts.delta > 0
        count = jnp.sum(touch, axis=0) + partner_sum(touch.astype(jnp.int32), s.nbrs)
        return {"count": count, "builds": s.nbrs.n_builds, **e}

    (sf, rf), (sh, rh) = _both(scene, mat, pos, vel, 300, 50, measure)
    assert rf["builds"][-1] > 3 and np.max(rf["count"]) > 1  # rebuilt, and contacts formed
    np.testing.assert_array_equal(rh["count"], rf["count"])
    np.testing.assert_array_equal(rh["builds"], rf["builds"])
    for k in ("kinetic", "elastic"):
        np.testing.assert_allclose(rh[k], rf[k], rtol=0, atol=1e-12 * np.max(rf[k]))
    np.testing.assert_allclose(sh.pos, sf.pos, rtol=0, atol=1e-11 * R)
    np.testing.assert_allclose(sh.vel, sf.vel, rtol=0, atol=1e-10 * float(jnp.max(jnp.abs(sf.vel))))
    np.testing.assert_allclose(
        sh.force, sf.force, rtol=0, atol=1e-10 * float(jnp.max(jnp.abs(sf.force)))
    )
    np.testing.assert_allclose(
        sh.torque, sf.torque, rtol=0, atol=1e-8 * float(jnp.max(jnp.abs(sf.torque)))
    )


def test_half_list_grows_and_keeps_the_history():
    """Particles converging on the centre overflow a small capacity; the grown run (history
    moved to the new buffers, owners kept) matches a run that had room from the start."""
    pos, _, side = _gas(n_side=4, spacing=2.6 * R, v=0.0)
    vel = -60.0 * (pos - pos.mean(axis=0))
    mat = Material(normal=P_N)
    common = dict(skin=0.4 * R, shear=False, rotation=False, half_list=True)

    def measure(m, s):
        return {"f": jnp.sum(jnp.maximum(s.contacts.normal.f, 0))}

    sim = make_simulation(_scene(pos, side, 3, capacity=2, **common))
    _, rec, grown = run(sim, mat, sim.init(pos, vel, mat), 800, 100, measure)
    assert grown.scene.capacity > 2 and rec["f"][-1] > 0
    big = make_simulation(_scene(pos, side, 3, capacity=16, **common))
    _, ref, _ = run(big, mat, big.init(pos, vel, mat), 800, 100, measure)
    np.testing.assert_allclose(rec["f"], ref["f"], rtol=1e-12)

    # That growth comes before any contact forms (the lists fill at 2.4 R, contacts at 2 R), and
    # the driver repeats the chunk from its start: it moves no history. So grow mid-run too, on
    # a periodic lattice whose every contact carries normal and shear creep history: the grown
    # system continues as the original does: bit for bit here, 1e-12 allowing for another slot
    # order. A grow that drops the history gives forces 30 % off (run against that mutation).
    pos, vel, side = _gas(n_side=4, spacing=1.98 * R, v=0.01)
    mat = Material(normal=P_N, shear=P_T, mu=0.3)
    sim = make_simulation(_scene(pos, side, 3, capacity=8, friction=True, half_list=True))
    roll = jax.jit(make_rollout(sim, lambda m, s: (), 100, 1))
    mid, _ = roll(mat, sim.init(pos, vel, mat))
    assert np.all(np.asarray(mid.contacts.delta > 0).sum(axis=0) == 3)  # 6 contacts each
    assert float(jnp.min(jnp.abs(mid.contacts.normal.u_k[:, mid.contacts.delta > 0]))) > 0
    wide, moved = grow(sim, mid, 16)
    assert moved.nbrs.idx.shape[1] > mid.nbrs.idx.shape[1]
    a, _ = roll(mat, mid)
    b, _ = jax.jit(make_rollout(wide, lambda m, s: (), 100, 1))(mat, moved)
    for x, y in ((a.pos, b.pos), (a.vel, b.vel), (a.force, b.force), (a.torque, b.torque)):
        np.testing.assert_allclose(y, x, rtol=0, atol=1e-12 * float(jnp.max(jnp.abs(x))))


def test_pairs_key_is_checked_and_the_pin_machine_refuses_half():
    from dem_jax import scenes
    from dem_jax.config import ConfigError, shipped_files

    pin = next(f for f in shipped_files() if str(f).endswith("pin_machine_2d.toml"))
    with pytest.raises(ConfigError, match="neighbors.pairs = 'half' is not supported by scene"):
        scenes.build(scenes.load_config(pin, ["neighbors.pairs=half"]))
    with pytest.raises(ConfigError, match="neighbors.pairs"):
        scenes.load_config(pin, ["neighbors.pairs=quarter"])


@pytest.mark.slow  # a non-default pairing (the quasi-static "auto" is full): long tier
def test_quasistatic_half_list_converges_to_the_full_list_solution():
    """The quasi-static step on a random 2D packing (contacts forming in the ramp) with both
    lists: the same compliance to the solver's tolerance and the same Krylov work, the Jacobi
    preconditioner counting a half list's pairs for both partners (neighbors.slot_sum)."""
    from dem_jax import scenes
    from dem_jax.scenes import creep_test as ctm

    out = {}
    for pairs in ("full", "half"):
        cfg = scenes.load_config(
            "configs/creep_test.toml",
            ["time.integrator=quasistatic", "scene.dim=2", "packing.n_particles=60"]
            + ["load.stress=25", "contact.rotation=false", "time.dt=1e-3"]
            + ["time.duration=0.03", "load.ramp=0.02", "time.record_every=1"]
            + ["time.tolerance=1e-10", f"neighbors.pairs={pairs}"],
        )
        setup = scenes.build(cfg)
        assert setup.sim.scene.half_list == (pairs == "half")
        out[pairs] = ctm.make_runner(setup)()
    full, half = out["full"], out["half"]
    assert np.max(half["residual"]) <= 1e-10
    np.testing.assert_allclose(half["compliance"], full["compliance"], rtol=1e-7)
    work = np.sum(full["solver_iterations"])
    assert abs(np.sum(half["solver_iterations"]) - work) <= 0.05 * work
