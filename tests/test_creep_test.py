"""The parallel-plate creep test (configs/creep_test.toml) on small samples, 2D and 3D.

Small samples (120 spheres, 60 discs), a 0.02 s ramp and 0.05 s of creep keep the whole file
near a minute on two busy cores; each setup compiles once and is reused for the creep and the
elastic material (the material is a leaf). "After the transient" is t >= 1.5 ramp.
"""

import dataclasses
from functools import cache

import h5py
import jax
import numpy as np
import pytest

from dem_jax import creep, scenes
from dem_jax.config import ConfigError
from dem_jax.driver import run_config
from dem_jax.scenes import creep_test as ctm

CONFIG = "configs/creep_test.toml"
RAMP = 0.02
SMALL = {
    3: ["packing.n_particles=120", "load.stress=50"],
    2: ["packing.n_particles=60", "load.stress=25"],
}
COMMON = ["time.duration=0.05", f"load.ramp={RAMP}"]
CASES = [(3, "shear"), (3, "compression"), (2, "shear"), (2, "compression")]


def config(dim, mode, *extra):
    return scenes.load_config(
        CONFIG, [f"scene.dim={dim}", f"load.mode={mode}", *SMALL[dim], *COMMON, *extra]
    )


@cache
def setup(dim, mode, *extra):
    return scenes.build(config(dim, mode, *extra))


def _elastic(p):
    """The same springs, dashpots 1e8 times stiffer: J = 1/k_M, no creep, no damping."""
    return creep.CreepParams(
        p.k_maxwell, p.c_maxwell * 1e8, p.k_kelvin, np.asarray(p.c_kelvin) * 1e8
    )


@cache
def curves(dim, mode, *extra):
    """(creep law, elastic contacts) /creep outputs of one setup."""
    s = setup(dim, mode, *extra)
    run = ctm.make_runner(s)
    return run(), run(elastic_material(s.material))


def elastic_material(m):
    """``m`` with every law made elastic (:func:`_elastic`)."""
    return m._replace(
        normal=_elastic(m.normal),
        shear=_elastic(m.shear),
        wall_normal=_elastic(m.wall_normal),
        wall_shear=_elastic(m.wall_shear),
    )


def _load_integral(params, t, ramp):
    """U(t) = int_0^t J(t - s) r'(s) ds for the smoothstep ramp r (single contact, m/N)."""
    x, w = np.polynomial.legendre.leggauss(64)
    upper = np.minimum(t, ramp)
    s = 0.5 * upper[:, None] * (x[None] + 1.0)
    xi = s / ramp
    jv = np.asarray(creep.compliance(params, np.maximum(t[:, None] - s, 0.0)))
    return np.sum(0.5 * upper[:, None] * w[None] * 6.0 * xi * (1.0 - xi) / ramp * jv, axis=1)


@pytest.mark.parametrize("dim, mode", CASES)
def test_creep_curve(dim, mode):
    c, _ = curves(dim, mode)
    t, j = c["time"], c["compliance"]
    assert c["mode"] == mode.encode()
    late = t >= 1.5 * RAMP
    assert late.sum() > 15 and np.all(np.isfinite(j))
    # creep: the compliance increases after the ramp (sampled every 5 ms)
    grid = j[late][::5]
    assert np.all(np.diff(grid) > 0), grid
    # force balance: the particles' force on the plate equals the applied load (few %)
    np.testing.assert_allclose(c["measured_stress"][late], c["stress"][late], rtol=0.03)
    # quasi-static: the kinetic energy (particles + plate) is a small fraction of the elastic
    assert np.max(c["kinetic_to_elastic"][late]) < 1e-2
    # no stored force at t = 0, and the load adds < 1% of the radius to the overlaps
    assert abs(c["measured_stress"][0]) < 0.02 * c["stress"][-1]
    assert np.max(c["max_relative_overlap"]) - c["reference_overlap"] < 0.01


@pytest.mark.parametrize("dim, mode", CASES)
def test_elastic_constant_and_creep_follows_the_contact_law(dim, mode):
    """Elastic contacts: the compliance is constant after the transient (the means of the last
    two 10 ms windows within 1%). Creep law: it grows, and since every contact (particle or
    wall, normal or shear) has the same creep function shape (shear = half the normal law),
    linear viscoelastic correspondence predicts J_creep(t) / J_elastic = k_M U(t), U the
    single-contact response to the load ramp: within 1% in compression, 5% in shear (contacts
    turn and open under shear)."""
    c, e = curves(dim, mode)
    t = c["time"]
    w1, w2 = (t > 0.03) & (t <= 0.04), t > 0.04
    je = e["compliance"]
    assert je[w2].mean() == pytest.approx(je[w1].mean(), rel=0.01)
    assert e["compliance"][-1] > 0
    jc = c["compliance"]
    assert jc[w2].mean() > 1.02 * jc[w1].mean()
    law = setup(dim, mode).material.normal
    predicted = float(law.k_maxwell) * _load_integral(law, t[w2], RAMP)
    ratio = jc[w2] / je[w2].mean()
    tol = 0.01 if mode == "compression" else 0.05
    np.testing.assert_allclose(ratio, predicted, rtol=tol)


@pytest.mark.parametrize("mode", ["shear", "compression"])
def test_linear_in_the_stress(mode):
    """Doubling the stress leaves the compliance unchanged (2D: 25 -> 50 Pa): within 3% in
    shear, 0.5% in compression, after the transient."""
    c1, _ = curves(2, mode)
    s2 = setup(2, mode, "load.stress=50")
    c2 = ctm.make_runner(s2)()
    late = c1["time"] >= 1.5 * RAMP
    tol = 0.03 if mode == "shear" else 0.005
    np.testing.assert_allclose(c2["compliance"][late], c1["compliance"][late], rtol=tol)


def test_mass_scaling_shows_in_the_inertia_indicator():
    """100 x the mass (and 10 x the step) makes the slowest mode 10 x slower: the 0.02 s ramp
    is no longer quasi-static and the kinetic/elastic ratio after it is orders of magnitude
    above that of the unscaled run."""
    c1, _ = curves(2, "compression")
    s = setup(2, "compression", "time.mass_scaling=100", "time.dt=8e-5", "time.record_every=13")
    c = ctm.make_runner(s)()
    late1, late = c1["time"] >= 1.5 * RAMP, c["time"] >= 1.5 * RAMP
    assert np.max(c["kinetic_to_elastic"][late]) > 100 * np.max(c1["kinetic_to_elastic"][late1])


def test_build_takes_a_given_packing():
    """``build(cfg, packing=...)`` runs that packing instead of making the config's (what the
    trade study uses to run float32 on the float64 sample): the config's own packing gives the
    same setup; a shifted copy moves the particles with it."""
    cfg = config(2, "compression")
    pack = ctm.packing_from_cfg(cfg)  # cached in memory: the packing of setup(2, ...)
    same = ctm.build(cfg, packing=pack)
    np.testing.assert_array_equal(
        np.asarray(same.system.pos), np.asarray(setup(2, "compression").system.pos)
    )
    up = 1e-6 * np.eye(2)[-1]  # along the free axis (no wrap)
    moved = ctm.build(cfg, packing=dataclasses.replace(pack, pos=pack.pos + up))
    np.testing.assert_allclose(
        np.asarray(moved.system.pos), np.asarray(same.system.pos) + up, atol=1e-15
    )


def test_float32_run_creeps_the_float64_sample():
    """The packing is made in float64 whatever the run's dtype (made in float32 the random
    compression ends in another sample, 15 % stiffer in the trade study): with x64 off, the
    config's packing and the float32 setup's positions are the float64 packing's."""
    cfg = config(2, "compression")
    pack = ctm.packing_from_cfg(cfg)
    with jax.enable_x64(False):
        pack32 = ctm.packing_from_cfg(cfg)
        s32 = ctm.build(cfg, dtype=np.float32)
        pos32 = np.asarray(s32.system.pos)
    np.testing.assert_array_equal(pack32.pos, pack.pos)
    assert pos32.dtype == np.float32
    np.testing.assert_array_equal(pos32, pack.pos.astype(np.float32))


def test_driver_writes_the_creep_group(tmp_path):
    """``dem-jax run`` path: a short compression run on a packing without overlaps
    (packing.overlaps = 'remove', the same packing as tests/test_packing.py)."""
    cfg = scenes.load_config(
        CONFIG,
        [
            "scene.dim=2",
            "packing.n_particles=60",
            "packing.overlaps=remove",
            "load.mode=compression",
            "load.stress=25",
            "time.duration=0.005",
            "load.ramp=0.002",
        ],
    )
    out = tmp_path / "creep.h5"
    res = run_config(cfg, out=str(out))
    with h5py.File(out) as fh:
        g = fh["creep"]
        assert g["mode"][()] == b"compression"
        assert g["reference_overlap"][()] == 0.0  # no overlaps: no contact at t = 0
        for k in ("time", "strain", "stress", "compliance", "measured_stress"):
            assert g[k].shape == res["groups"]["creep"]["time"].shape
        assert np.all(g["compliance"][-5:] > 0)


def test_config_errors_name_the_key():
    with pytest.raises(ConfigError, match="packing.overlaps"):
        scenes.build(config(2, "shear", "packing.overlaps=remove"))
    with pytest.raises(ConfigError, match="load.mode"):
        config(2, "torsion")


@pytest.mark.parametrize("mode", ["compression", "shear"])
def test_interior_strain_is_the_slab_gradient_of_an_affine_field(mode):
    """load.strain = "interior": the recorded interior_strain of positions moved by an affine
    field u = e z (along z in compression, x in shear) plus a rigid shift is e (the sign of
    the plate strain: compressed positive), to round-off; the particles within a diameter of
    a plate do not enter (moving them changes nothing), and a lateral shift across the
    periodic side is seen through the minimum image."""
    s = setup(2, mode, "load.strain=interior")
    axis = 0 if mode == "shear" else 1
    pos0 = np.asarray(s.system.pos)
    z0, h0 = pos0[:, 1], s.sim.scene.box[-1]
    d = 2 * np.mean(s.sim.scene.radius)
    e = 1e-4
    u = np.zeros_like(pos0)
    u[:, axis] = (e if mode == "shear" else -e) * z0 + 3e-7
    near = (z0 < d) | (z0 > h0 - d)
    u[near, axis] += 1e-5  # the plates' layers: ignored
    moved = pos0 + u
    if mode == "shear":  # a particle carried across the periodic side
        moved[0, 0] += s.sim.scene.box[0]
    rec = s.measure(s.material, s.system._replace(pos=jax.numpy.asarray(moved)))
    assert float(rec["interior_strain"]) == pytest.approx(e, rel=1e-9)
    assert near.any() and (~near).sum() >= ctm.MIN_INTERIOR
    rest = s.measure(s.material, s.system)
    assert abs(float(rest["interior_strain"])) < 1e-15


@pytest.mark.slow
def test_interior_strain_of_a_creep_run_is_under_the_plate_strain():
    """The interior strain of a compression creep run: positive, and under the plate strain
    (the plates' boundary layers, with fewer contacts, are the softer part of the gap)."""
    out = curves(2, "compression", "load.strain=interior")[0]
    t = out["time"]
    late = t >= 1.5 * RAMP
    assert np.all(out["strain"][late] > 0)
    assert np.all(out["strain"][late] < out["plate_strain"][late])


def test_interior_strain_is_refused_on_a_thin_sample():
    """A sample too thin for a central slab is refused naming the key and what to do."""
    with pytest.raises(ConfigError, match="load.strain = 'interior'.*raise packing.n_particles"):
        scenes.build(config(2, "compression", "load.strain=interior", "packing.n_particles=12"))


def test_interior_weights_leave_out_the_rattlers_and_the_plate_layers():
    """The slab weights are a least-squares slope (sum c = 0, sum c z0 = 1) over the held
    particles of the central slab only: a rattler (no contact at t = 0: no contact sets its
    position) and the particles within a diameter of a plate get 0."""
    s = setup(2, "compression")
    pack = ctm.packing_from_cfg(config(2, "compression"))
    h0 = s.sim.scene.box[-1]
    held = ctm.held_particles(s.system)
    held[np.argsort(np.abs(pack.pos[:, -1] - h0 / 2))[:2]] = False  # two mid-slab "rattlers"
    c = ctm.interior_weights(pack, h0, held)
    z0 = pack.pos[:, -1]
    d = 2 * np.mean(pack.radius)
    assert np.all(c[~held] == 0) and np.all(c[(z0 < d) | (z0 > h0 - d)] == 0)
    assert abs(np.sum(c)) < 1e-9 * np.max(np.abs(c)) and np.sum(c * z0) == pytest.approx(1.0)
