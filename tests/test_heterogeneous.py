"""Per-particle parameter fields: mixing, uniform equivalence, per-particle gradients."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from dem_jax import creep, scenes
from dem_jax.rollout import make_rollout
from dem_jax.simulate import make_simulation


def _setup():
    cfg = scenes.load_config(
        "configs/lattice_creep.toml",
        [
            "lattice.counts=[3, 3, 3]",
            "time.duration=0.02",
            "time.record_every=50",
            "load.ramp=0.005",
        ],
    )
    return cfg, scenes.build(cfg)


def _per_particle(p: creep.CreepParams, n: int) -> creep.CreepParams:
    return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(jnp.asarray(a), (n,) + np.shape(a)), p)


def _roll(setup, scene):
    sim = make_simulation(scene)

    def measure(mat, s):
        return {"h": s.walls.origin[1, -1], "f": s.contacts.normal.f}

    roll = make_rollout(sim, measure, setup.record_every, setup.steps // setup.record_every)
    return sim, roll


def test_uniform_field_equals_uniform_contacts():
    cfg, setup = _setup()
    n = setup.sim.scene.n
    _, roll_u = _roll(setup, setup.sim.scene)
    _, rec_u = jax.jit(roll_u)(setup.material, setup.system)
    het = setup.sim.scene.replace(heterogeneous=True)
    _, roll_h = _roll(setup, het)
    mat_h = setup.material._replace(normal=_per_particle(setup.material.normal, n))
    _, rec_h = jax.jit(roll_h)(mat_h, setup.system)
    np.testing.assert_allclose(rec_h["h"], rec_u["h"], rtol=1e-13)
    np.testing.assert_allclose(rec_h["f"], rec_u["f"], rtol=1e-9, atol=1e-15)


def test_softer_particles_creep_more_and_gradients_split_by_the_mixing_rule():
    cfg, setup = _setup()
    n = setup.sim.scene.n
    het = setup.sim.scene.replace(heterogeneous=True)
    roll_h = jax.jit(_roll(setup, het)[1])
    roll_u = jax.jit(_roll(setup, setup.sim.scene)[1])  # test_uniform_field_equals_...'s
    h0 = float(setup.system.walls.origin[1, -1])

    def strain(mat, roll):  # final strain
        return (h0 - float(roll(mat, setup.system)[1]["h"][-1])) / h0

    def central(roll, mat, leaf, index, rel=1e-4):
        """d(strain)/d(mat.normal.<leaf>[index]) by central differences (step rel x value)."""
        a = getattr(mat.normal, leaf)
        eps = rel * (a if index is None else a[index])
        out = []
        for sign in (1.0, -1.0):
            if index is None:  # a Python float stays one (its weak type: the same program)
                b = a + sign * eps
            else:
                b = np.array(a, float)
                b[index] += sign * eps
            out.append(
                strain(mat._replace(normal=dataclasses.replace(mat.normal, **{leaf: b})), roll)
            )
        return (out[0] - out[1]) / (2.0 * eps)

    field = jax.tree_util.tree_map(np.asarray, _per_particle(setup.material.normal, n))
    mat_h = setup.material._replace(normal=field)
    g_h = jax.jit(jax.grad(lambda m: (h0 - roll_h(m, setup.system)[1]["h"][-1]) / h0))(mat_h)
    # d(strain)/d(k_maxwell) < 0 for every particle (stiffer -> less strain), and the per-particle
    # sensitivities add up to the uniform one (the harmonic mean of equal values has d/da = 1/2
    # for each of the two particles of a contact), here against central differences of the
    # uniform-contact program: truncation ~(1e-4)^2 and round-off ~1e-16 / 1e-4 of the strain
    gk = np.asarray(g_h.normal.k_maxwell)
    assert gk.shape == (n,) and np.all(gk < 0)
    mat_u = setup.material
    np.testing.assert_allclose(gk.sum(), central(roll_u, mat_u, "k_maxwell", None), rtol=1e-6)
    gc = np.asarray(g_h.normal.c_kelvin).sum(axis=0)
    for u in range(gc.size):
        np.testing.assert_allclose(gc[u], central(roll_u, mat_u, "c_kelvin", u), rtol=1e-6)
    # one particle softer -> larger final strain; finite difference agrees with its gradient
    i = n // 2
    np.testing.assert_allclose(gk[i], central(roll_h, mat_h, "k_maxwell", i), rtol=1e-5)


def test_energies_accept_a_per_particle_field():
    from dem_jax.simulate import energies

    cfg, setup = _setup()
    n = setup.sim.scene.n
    het = setup.sim.scene.replace(heterogeneous=True)
    sim, roll = _roll(setup, het)
    mat_h = setup.material._replace(normal=_per_particle(setup.material.normal, n))
    s_h, _ = jax.jit(roll)(mat_h, setup.system)
    _, roll_u = _roll(setup, setup.sim.scene)
    s_u, _ = jax.jit(roll_u)(setup.material, setup.system)
    e_h = energies(het, mat_h, s_h)
    e_u = energies(setup.sim.scene, setup.material, s_u)
    assert float(e_u["elastic"]) > 0
    np.testing.assert_allclose(float(e_h["elastic"]), float(e_u["elastic"]), rtol=1e-9)
