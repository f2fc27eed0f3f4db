"""Renumbering in cell order (dem_jax.reorder, ``Scene.reorder``): the storage order is
internal, so a run that renumbers its particles gives what one that does not gives, in the
particles' own ids (records, final state, neighbour lists, gradients, ensembles, files)."""

import dataclasses

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_packing import _MAT, packing_scene

from dem_jax import packing as pk
from dem_jax import reorder, scenes
from dem_jax.config import ConfigError
from dem_jax.driver import run_config
from dem_jax.rollout import make_rollout
from dem_jax.scenes.common import reorder_for
from dem_jax.simulate import make_simulation

R = 1e-3  # m, mean radius of the packing


@pytest.fixture(scope="module")
def packing():
    return pk.make_packing(3, 200, R, 0.2, seed=1)


def _shuffled(p, half, reorder_on, material=_MAT, **features):
    """The packing in a random numbering, moving at ~0.5 m/s (the list is rebuilt ~10 times
    in 200 steps), as a scene that does or does not renumber (``features``: Scene fields)."""
    perm = np.random.default_rng(7).permutation(p.n)
    scene = packing_scene(p, perm, half_list=half, reorder=reorder_on, **features)
    vel = np.random.default_rng(8).normal(0.0, 0.5, p.pos.shape)
    sim = make_simulation(scene)
    return sim, sim.init(jnp.asarray(p.pos[perm]), jnp.asarray(vel), material)


def _records(mat, s):
    return {"pos": s.pos, "omega": s.omega, "idx": s.nbrs.idx, "ft": s.contacts.shear.f}


def _runs(packing, half):
    """An ensemble of two members (velocities v and -v, ``vmap``) of the shuffled packing,
    200 steps, with and without renumbering: {reorder: (final states, records)}, and the
    scene."""
    out = {}
    for on in (False, True):
        sim, s0 = _shuffled(packing, half, on)
        batch = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), s0)
        batch = batch._replace(vel=jnp.stack([s0.vel, -s0.vel]))
        roll = jax.vmap(make_rollout(sim, _records, 50, 4), in_axes=(None, 0))
        final, rec = jax.jit(roll)(_MAT, batch)
        out[on] = (final, jax.tree_util.tree_map(np.asarray, rec))
    return out, sim.scene


def test_a_renumbering_run_looks_like_one_that_does_not(packing):
    """Records every 50 steps and the final states of both members, in user ids: the same
    to round-off (only the order of the slot sums differs; 1e-11 R as tests/test_packing.py),
    and the neighbour lists (rows, half-list reverse slots) identical, so every contact's
    history sits in the same slot. Then a final state (with contact history) put in cell
    order: touching particles at nearby storage indices, each particle's state and its
    partners (in user ids) unchanged; back in user order it is the same state bit for bit.
    A half list, the default of explicit scenes and the harder case (its reverse slots are
    renumbered too); the pin machine's test below runs a full list."""
    runs = _runs(packing, half=True)
    (a, ra), (b, rb) = runs[0][False], runs[0][True]
    assert int(jnp.min(a.nbrs.n_builds)) > 5  # the particles moved: lists were rebuilt
    np.testing.assert_array_equal(
        np.asarray(b.order), np.broadcast_to(np.arange(packing.n), (2, packing.n))
    )
    np.testing.assert_array_equal(rb["idx"], ra["idx"])
    np.testing.assert_array_equal(np.asarray(b.nbrs.idx), np.asarray(a.nbrs.idx))
    if runs[1].half_list:
        np.testing.assert_array_equal(np.asarray(b.nbrs.rev), np.asarray(a.nbrs.rev))
    assert not np.allclose(ra["pos"][0], ra["pos"][1])  # two different members
    np.testing.assert_allclose(rb["pos"], ra["pos"], rtol=0, atol=1e-11 * R)
    np.testing.assert_allclose(rb["omega"], ra["omega"], rtol=1e-9, atol=1e-9)
    ft = np.abs(ra["ft"]).max()
    assert ft > 0  # contacts carry shear history
    np.testing.assert_allclose(rb["ft"], ra["ft"], rtol=0, atol=1e-9 * ft)
    leaves = jax.tree_util.tree_leaves
    for x, y in zip(leaves(b._replace(order=None)), leaves(a), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-9, atol=1e-12 * R)

    s1 = jax.tree_util.tree_map(lambda a: a[0], runs[0][True][0])
    s2 = reorder.in_cell_order(runs[1], s1)
    order = np.asarray(s2.order)
    assert sorted(order) == list(range(packing.n)) and not np.all(order == np.arange(packing.n))
    np.testing.assert_array_equal(np.asarray(s2.pos), np.asarray(s1.pos)[order])

    def spread(s):
        idx = np.asarray(s.nbrs.idx)
        i = np.broadcast_to(np.arange(len(idx))[:, None], idx.shape)
        return np.median(np.abs(idx - i)[idx < len(idx)])

    assert spread(s2) < 0.5 * spread(s1)  # measured 14 against 60 for the random numbering
    user_rows = np.asarray(s2.order)[np.minimum(np.asarray(s2.nbrs.idx), packing.n - 1)]
    user_rows = np.where(np.asarray(s2.nbrs.idx) < packing.n, user_rows, packing.n)
    np.testing.assert_array_equal(
        np.sort(user_rows, axis=1), np.asarray(s1.nbrs.idx)[order]
    )  # the same partners, in user ids
    back = reorder.in_user_order(s2)
    for x, y in zip(jax.tree_util.tree_leaves(back), jax.tree_util.tree_leaves(s1), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_gradients_with_respect_to_per_particle_fields_are_in_user_ids(packing):
    """A per-particle k_maxwell field (heterogeneous contacts, one value per user id): the
    final mean normal force and its gradient with respect to every particle's value are the
    same with and without renumbering (1e-9 relative)."""
    n = packing.n
    k = jnp.linspace(0.8e3, 1.2e3, n)  # N/m, one value per particle (user id)

    def field(p):
        return jax.tree_util.tree_map(
            lambda a: jnp.broadcast_to(jnp.asarray(a), (n,) + np.shape(a)), p
        )

    per_particle = field(_MAT.normal)
    normal_only = _MAT._replace(shear=None, mu=None)  # the smallest program: compiles fastest

    def setup(on):
        sim, s0 = _shuffled(
            packing, False, on, normal_only, shear=False, rotation=False, friction=False
        )
        sim = make_simulation(sim.scene.replace(heterogeneous=True))
        roll = make_rollout(sim, lambda m, s: {"f": jnp.mean(s.contacts.normal.f)}, 20, 2)
        return roll, s0

    def scalar(roll, s0):
        def f(kf):
            normal = dataclasses.replace(per_particle, k_maxwell=kf)
            return roll(normal_only._replace(normal=normal), s0)[1]["f"][-1]

        return jax.jit(jax.value_and_grad(f))(k)

    (va, ga), (vb, gb) = (scalar(*setup(on)) for on in (False, True))
    assert float(jnp.max(jnp.abs(ga))) > 0
    np.testing.assert_allclose(vb, va, rtol=1e-9)
    np.testing.assert_allclose(gb, ga, rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(ga))))


def test_pin_machine_files_do_not_depend_on_renumbering(tmp_path):
    """The 2D pin machine (walls with dense contact state, frames, mixing tags, per-particle
    fields): ``neighbors.reorder = "auto"`` renumbers it; its HDF5 file matches a run of the
    same build without renumbering in every dataset (1e-9 relative, round-off of slot sums)."""
    short = ["machine.spinup=0.005", "time.duration=0.0045", "time.record_every=50"]
    cfg = scenes.load_config("configs/pin_machine_2d.toml", short)
    setup = scenes.build(cfg)
    assert setup.sim.scene.reorder  # "auto" in a flowing scene
    off = setup._replace(
        sim=make_simulation(setup.sim.scene.replace(reorder=False)),
        system=setup.system._replace(order=None),
    )
    run_config(cfg, str(tmp_path / "on.h5"), setup=setup)
    run_config(cfg, str(tmp_path / "off.h5"), setup=off)
    with h5py.File(tmp_path / "on.h5") as a, h5py.File(tmp_path / "off.h5") as b:
        names = []
        a.visititems(lambda k, v: names.append(k) if isinstance(v, h5py.Dataset) else None)
        assert "frames/positions" in names and any(k.startswith("machine/") for k in names)
        for k in names:
            x, y = np.asarray(a[k]), np.asarray(b[k])
            if x.dtype.kind in "iub":
                np.testing.assert_array_equal(x, y, err_msg=k)
            else:
                scale = max(float(np.abs(y).max()), 1e-300)
                np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-9 * scale, err_msg=k)


def test_reorder_needs_the_explicit_cell_search():
    base = ["neighbors.reorder=true", "time.duration=0.01", "lattice.counts=[3, 3, 3]"]
    for extra in (["time.integrator=quasistatic"], ["neighbors.method=all_pairs"]):
        cfg = scenes.load_config("configs/lattice_creep.toml", base + extra)
        with pytest.raises(ConfigError, match="neighbors.reorder"):
            scenes.build(cfg)
    cfg = scenes.load_config("configs/lattice_creep.toml", base[1:])
    assert not scenes.build(cfg).sim.scene.reorder  # "auto": a creep sample keeps its order
    pin = scenes.load_config("configs/pin_machine_2d.toml", ["neighbors.reorder=false"])
    assert not reorder_for(pin, flowing=True)
