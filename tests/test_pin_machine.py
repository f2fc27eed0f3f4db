"""The pin-machine scene: configs, filling, rigid pins through the spin-up, torque balance at
scene level, containment, material from a fit file, zones, and the errors for bad input."""

import math
from pathlib import Path

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_rigid_walls import _rot  # rotation about e_z, shared with the rigid-wall tests

from dem_jax import scenes
from dem_jax import walls as wl
from dem_jax.config import ConfigError, load_toml
from dem_jax.rollout import make_rollout
from dem_jax.scenes import pin_machine as pm
from dem_jax.scenes.common import apply_zones, material_from_cfg

ROOT = Path(__file__).resolve().parents[1]
CFG2 = ROOT / "configs" / "pin_machine_2d.toml"
CFG3 = ROOT / "configs" / "pin_machine.toml"
# a short run that turns the pins by ~0.15 rad (tips ~2.5 mm, more than a particle radius)
SHORT = ["machine.spinup=0.005", "time.duration=0.027", "time.record_every=15"]


@pytest.fixture(scope="module")
def setup2d():
    return scenes.build(scenes.load_config(CFG2, SHORT))


def _pair_overlaps(pos, radius):
    i, j = np.triu_indices(len(pos), 1)
    d = np.sqrt(np.sum((pos[j] - pos[i]) ** 2, -1))
    return (radius[i] + radius[j] - d) / np.minimum(radius[i], radius[j])


def _free_area_grid(machine, h):
    """Free area of the 2D cross-section on a midpoint grid of spacing h over the whole
    barrel (independent of filling.free_volume's per-pin grids)."""
    c, rs, rb = machine.center, machine.region.r_in, machine.region.r_out
    ax = np.arange(-rb, rb, h) + 0.5 * h
    x, y = np.meshgrid(ax + c[0], ax + c[1], indexing="ij")
    pts = np.stack([x.ravel(), y.ravel()], 1)
    rho = np.hypot(pts[:, 0] - c[0], pts[:, 1] - c[1])
    free = (rho > rs) & (rho < rb)
    for w in machine.walls:
        if isinstance(w, wl.Pin):
            a, b = np.asarray(w.a), np.asarray(w.b)
            t = np.clip((pts - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
            dist = np.hypot(*(a + t[:, None] * (b - a) - pts).T)
            free &= dist >= w.radius
    return np.count_nonzero(free) * h * h


def test_2d_filling_fraction_and_overlaps(setup2d):
    machine, info = pm.machine_of(setup2d)
    fill = info["fill"]
    cfg = setup2d.cfg
    # the fill fraction is met to round-off against the scene's free area...
    assert fill.fraction == pytest.approx(cfg["machine"]["fill_fraction"], rel=1e-12)
    # ...and within 0.5% against an independent grid estimate of the free area (h = r/10: the
    # grid's boundary error is at most ~h x perimeter / area ~ 5e-3, and partly cancels)
    area = _free_area_grid(machine, cfg["particles"]["radius"] / 10)
    solid = float(np.sum(np.pi * fill.radius**2))
    assert solid / area == pytest.approx(cfg["machine"]["fill_fraction"], rel=5e-3)
    # no overlap beyond filling.tolerance (1e-3 of a radius), pairs and walls (the engine's
    # own wall geometry at t = 0)
    tol = cfg["filling"]["tolerance"]
    assert _pair_overlaps(fill.pos, fill.radius).max() < tol
    state = wl.init_walls(machine.walls, jnp.float64)
    ov, _, _ = wl.geometry(machine.walls, state, jnp.asarray(fill.pos.T), jnp.asarray(fill.radius))
    assert float(jnp.max(ov / fill.radius)) < tol


def test_3d_config_builds_and_fills():
    # the shipped 3D config at a lower fill (0.2: random sequential addition alone, no
    # inflation) to keep the test short; the shipped fill (0.55, ~1900 spheres) is built by
    # the documented run (docs/pin_machine.md) and the 2D test covers the inflation
    cfg = scenes.load_config(CFG3, ["machine.fill_fraction=0.2", "filling.rsa_fraction=0.2"])
    setup = scenes.build(cfg)
    machine, info = pm.machine_of(setup)
    fill = info["fill"]
    assert setup.sim.scene.dim == 3 and setup.sim.scene.periodic == (False, False, True)
    assert fill.info["shrink"] == 1.0
    assert fill.fraction == pytest.approx(0.2, rel=1e-12)
    # the pins' volume in the gap: every capsule part outside shaft and barrel; bounded by
    # whole capsules (pi r^2 l + 4/3 pi r^3) and by their cylinders alone (l = axis length)
    vol = machine.region.measure() - fill.free_volume
    pins = [w for w in machine.walls if isinstance(w, wl.Pin)]
    ell = np.asarray([np.linalg.norm(np.subtract(w.b, w.a)) for w in pins])
    rp = pins[0].radius
    assert (
        0.5 * np.pi * rp**2 * ell.sum() < vol < np.sum(np.pi * rp**2 * ell + 4 / 3 * np.pi * rp**3)
    )
    tol = setup.cfg["filling"]["tolerance"]
    state = wl.init_walls(machine.walls, jnp.float64)
    ov, _, _ = wl.geometry(machine.walls, state, jnp.asarray(fill.pos.T), jnp.asarray(fill.radius))
    assert float(jnp.max(ov / fill.radius)) < tol
    z = fill.pos[:, 2]
    assert z.min() >= 0 and z.max() < machine.region.length


def test_short_2d_run_rigid_pins_torque_balance_containment(setup2d):
    s = setup2d
    machine, _ = pm.machine_of(s)
    walls, c = machine.walls, np.asarray(machine.center)
    pins = [k for k, w in enumerate(walls) if isinstance(w, wl.Pin)]

    def measure(mat, st):
        m = s.measure(mat, st)
        ends = jnp.stack([jnp.stack(wl.pin_segment(walls[k], st.walls, k)) for k in pins])
        m.update(
            pos=st.pos,
            force=st.force,
            spin_torque=st.torque,
            wall_torque=st.walls.torque,
            wall_delta=st.wall_contacts.delta,
            wall_ft=st.wall_contacts.shear.f,
            ends=ends,
        )
        return m

    n_rec = s.steps // s.record_every
    _, rec = jax.jit(make_rollout(s.sim, measure, s.record_every, n_rec))(s.material, s.system)
    rec = {k: np.asarray(v) for k, v in rec.items()}
    g = s.post(rec)["machine"]
    t = rec["time"]
    r = np.asarray(s.sim.scene.radius)

    # the prescribed motion: omega(t) = omega * smoothstep(t / T); the angle its integral,
    # here by the trapezoid rule on 2e5 points (error ~1e-12 rad, independent of the closed
    # form in walls.spin)
    om, big_t = machine.omega, machine.spinup
    x = np.clip(t / big_t, 0, 1)
    np.testing.assert_allclose(g["omega"], om * x * x * (3 - 2 * x), rtol=1e-12, atol=1e-12)
    fine = np.linspace(0, t[-1], 200_001)
    xf = np.clip(fine / big_t, 0, 1)
    rate = om * xf * xf * (3 - 2 * xf)
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(fine))])
    theta = np.interp(t, fine, integral)
    assert theta[-1] > 0.1  # it turned (tips moved ~2.5 mm > a radius)
    for n_k, k in enumerate(pins):
        w = walls[k]
        p0 = np.asarray([w.a, w.b])
        want = np.stack([_rot(p0, c, th if w.omega else 0.0) for th in theta])
        np.testing.assert_allclose(rec["ends"][:, n_k], want, rtol=0, atol=1e-12)

    # torque balance at scene level: the particle-particle forces cancel in the total axial
    # torque on the particles (orbital + spin), which is minus the walls' (all of them)
    tw = rec["wall_torque"]
    scale = np.abs(tw).max()
    assert np.abs(g["torque"]).max() > 1e-5  # the pins push particles (N m)
    rel = rec["pos"] - c
    orbital = rel[..., 0] * rec["force"][..., 1] - rel[..., 1] * rec["force"][..., 0]
    on_particles = np.sum(orbital + rec["spin_torque"], axis=-1)
    np.testing.assert_allclose(on_particles, -tw.sum(axis=1), rtol=0, atol=1e-9 * scale)
    # the shaft cylinder: its torque is the lever (rs - delta/2) times the tangential forces
    rho = np.hypot(rel[..., 0], rel[..., 1])
    e_theta = np.stack([-rel[..., 1], rel[..., 0]], -1) / rho[..., None]
    ft_theta = np.einsum("tdp,tpd->tp", rec["wall_ft"][:, :, 0], e_theta)
    lever = machine.region.r_in - 0.5 * rec["wall_delta"][:, 0]
    np.testing.assert_allclose(tw[:, 0], -np.sum(lever * ft_theta, -1), rtol=0, atol=1e-9 * scale)
    # the recorded drive torque is minus the particles' torque on the rotor, power = torque omega
    np.testing.assert_allclose(g["torque"], -tw[:, machine.rotor].sum(1), rtol=1e-12, atol=0)
    np.testing.assert_allclose(g["power"], g["torque"] * g["omega"], rtol=1e-12, atol=1e-18)

    # no particle leaves the gap: overlaps with barrel and shaft stay below 0.2 r (a pin hit
    # at the tip speed gives ~v sqrt(m/k) ~ 0.03 r)
    assert np.max((rho + r - machine.region.r_out) / r) < 0.2
    assert np.max((machine.region.r_in - (rho - r)) / r) < 0.2

    # the records: strain is the running sum of the shear rate; ordered statistics; Lacey 0
    # at the start (each polar cell lies on one side of x = axis: the split is a cell edge)
    np.testing.assert_allclose(
        g["strain"], np.cumsum(rec["shear_rate"], 0) * s.record_every * s.sim.scene.dt
    )
    assert np.all(np.diff(g["strain"], axis=0) >= 0)
    for q in ("pressure", "von_mises", "contact_force"):
        st = np.stack([g[f"{q}_{n}"] for n in ("p50", "p90", "p99", "max")])
        assert np.all(np.diff(st, axis=0) >= -1e-12 * np.abs(st).max())
    assert g["pressure_max"].max() > 0
    assert abs(g["lacey"][0]) < 0.05
    assert g["field_velocity"].shape == (len(t), 6, 24, 2)


def test_zones_scale_the_listed_parameters(setup2d):
    machine, info = pm.machine_of(setup2d)
    fill = info["fill"]
    cfg = dict(setup2d.cfg)
    zones = {"radii": [0.0175], "factors": [1.0, 3.0], "params": ["k_maxwell", "c_maxwell"]}
    cfg["contact"] = dict(cfg["contact"], zones=zones)
    zone, factor = pm._zone_index(cfg, fill.pos, machine)
    rho = np.hypot(*(fill.pos - np.asarray(machine.center)).T)
    np.testing.assert_array_equal(zone, (rho > 0.0175).astype(int))
    base = material_from_cfg(cfg, walls=True)
    mat = apply_zones(base, zones["params"], factor, "trapezoid", False)
    np.testing.assert_allclose(mat.normal.k_maxwell, 1e3 * np.where(zone == 1, 3.0, 1.0))
    np.testing.assert_allclose(mat.shear.c_maxwell, 5e2 * np.where(zone == 1, 3.0, 1.0))
    np.testing.assert_allclose(mat.normal.k_kelvin, np.broadcast_to([2e3, 5e3], (len(zone), 2)))
    assert mat.wall_normal is base.wall_normal  # wall laws unchanged
    bad = dict(cfg, contact=dict(cfg["contact"], zones=dict(zones, factors=[1.0])))
    with pytest.raises(ConfigError, match="contact.zones.factors"):
        pm._zone_index(bad, fill.pos, machine)


def _raw2d():
    return load_toml(CFG2)


def test_material_from_a_fit_file(tmp_path):
    fit = tmp_path / "fit.h5"
    law = {
        "k_maxwell": 230.0,
        "c_maxwell": 9.5e5,
        "k_kelvin": [153.0, 280.0],
        "c_kelvin": [6.7e4, 1.6e4],
    }
    with h5py.File(fit, "w") as fh:
        fh.attrs["mode"] = "dem"
        g = fh.create_group("parameters/normal")
        for k, v in law.items():
            g[k] = np.asarray(v)
    raw = _raw2d()
    raw["contact"] = {"scheme": "exponential", "from_fit": str(fit)}
    cfg = scenes.resolve_config(raw)
    got = pm._with_fit_laws(cfg)
    mat = material_from_cfg(got, walls=True)
    assert mat.normal.k_maxwell == 230.0 and list(mat.normal.c_kelvin) == [6.7e4, 1.6e4]
    assert mat.shear is None and mat.wall_normal == mat.normal  # the file has no shear law
    # a bulk fit, a missing file, and laws given twice: errors naming the key
    bulk = tmp_path / "bulk.h5"
    with h5py.File(bulk, "w") as fh:
        fh.attrs["mode"] = "bulk"
    for path, msg in ((bulk, "bulk fit"), (tmp_path / "none.h5", "no such file")):
        raw["contact"]["from_fit"] = str(path)
        with pytest.raises(ConfigError, match=f"contact.from_fit.*{msg}"):
            scenes.build(scenes.resolve_config(raw))
    raw = _raw2d()
    raw["contact"]["from_fit"] = str(fit)
    with pytest.raises(ConfigError, match="remove contact.normal.k_maxwell"):
        scenes.build(scenes.resolve_config(raw))


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("machine.rotor_reach=0.016", "machine.rotor_reach"),  # longer than the 15 mm gap
        ("machine.stator_reach=0.0145", "machine.stator_reach"),
        ("machine.fill_fraction=0.95", "machine.fill_fraction"),
        ("machine.pin_radius=-1e-3", "machine.pin_radius"),
        ("machine.shaft_radius=-0.01", "machine.shaft_radius"),
        ("machine.pin_radiuss=1e-3", "machine.pin_radiuss"),  # unknown key
        ("machine.rotor_reach=0.008", "machine.rotor_reach \\+ machine.stator_reach"),  # 2D tips
        ("machine.shaft_radius=0.03", "machine.shaft_radius"),  # outside the barrel
        ("mixing.split=diagonal", "mixing.split"),
    ],
)
def test_bad_input_names_the_key(override, key):
    with pytest.raises(ConfigError, match=key):
        scenes.build(scenes.load_config(CFG2, [override]))


def test_3d_rows_must_stay_inside_the_period_and_apart():
    with pytest.raises(ConfigError, match="machine.rotor_rows_z\\[0\\].*periodic"):
        scenes.build(scenes.load_config(CFG3, ["machine.rotor_rows_z=[0.001]"]))
    with pytest.raises(ConfigError, match="would hit the fixed ones"):
        scenes.build(scenes.load_config(CFG3, ["machine.stator_rows_z=[0.007]"]))


def test_linear_scheme_builds_on_the_same_seeded_filling(setup2d):
    raw = _raw2d()
    raw["time"]["dt"] = 2e-5  # the linear dashpots lower the stable step (check_dt: 2.3e-5 s)
    raw["contact"]["scheme"] = "linear"
    raw["contact"]["normal"] = {"k": 1e3, "c": 0.05}  # damping ratio ~0.1 for a pair
    raw["contact"]["shear"] = {"k": 5e2, "c": 0.025}
    setup = scenes.build(scenes.resolve_config(raw))
    assert setup.sim.scene.scheme == "linear"
    assert float(setup.material.wall_normal.k) == 1e3
    # seeded: the same [filling] gives the same particles, whatever the contact law
    np.testing.assert_array_equal(np.asarray(setup.system.pos), np.asarray(setup2d.system.pos))
    np.testing.assert_array_equal(setup.sim.scene.radius, setup2d.sim.scene.radius)
    assert math.isfinite(float(setup.system.pos.sum()))
