"""Stability at the extremes, through the engine (issue 5, tests part; docs/stability.md).

1. The explicit-integration limit: a dt above :func:`simulate.stable_dt` is rejected (API,
   config, ``dem-jax run``); at 0.9 of it a loaded column of creep contacts between walls stays
   bounded over 1e5 steps, and at 1.5 of it (with the override) the same run blows up.
2. Gradients of short rollouts w.r.t. contact parameters and initial positions / velocities are
   finite at contact onset (zero overlap, and crossing it), at zero tangential velocity, through
   Coulomb slip and for wall contacts; at zero tangential velocity they match finite
   differences (the shear-history projection used to drop them there).
3. Contact parameters at the extremes (dashpots 1e-12 .. 1e12 of k tau, stiffness ratios
   1e-6 .. 1e6, loads over 12 decades) give the limit model's answer in a loaded column, or are
   rejected at setup (coefficients that overflow / underflow the run's float type).
4. The trapezoid's ringing regime is announced when a creep_test scene is set up.

The single-contact law at the extremes is in tests/test_creep_extremes.py; validation and law
gradients in tests/test_creep.py; conservation laws in tests/test_engine.py.
"""

import warnings
from functools import cache

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dem_jax import creep, scenes
from dem_jax import walls as wl
from dem_jax.rollout import make_rollout
from dem_jax.simulate import (
    Material,
    Scene,
    check_dt,
    check_material,
    energies,
    make_simulation,
    stable_dt,
)
from dem_jax_cli import main

# --------------------------------------------------------------------------- 1. the dt limit

LATTICE = "configs/lattice_creep.toml"
# 2 x 8 columns of discs (2D) between a fixed floor and a load-controlled platen, lateral gap
# 0.2 d (no lateral contact and no lateral neighbour candidate), so 2 neighbour slots suffice
# and stable_dt's Gershgorin bound (capacity + walls = 4 contacts per particle) is within
# sqrt(8 / 3.9) = 1.43 of the column's highest mode (4 k / m sin^2(...) for 9 masses).
COLUMN = [
    "scene.dim=2",
    "lattice.counts=[2, 8]",
    "lattice.gap=0.2",
    "neighbors.capacity=2",
    "time.record_every=1000",
]


def _column(dt, steps, *extra):
    cfg = scenes.load_config(LATTICE, COLUMN + [f"time.dt={dt!r}", f"time.steps={steps}", *extra])
    return cfg, scenes.build(cfg)


def test_dt_above_the_limit_is_rejected_with_the_limit():
    """API: check_dt raises above stable_dt, naming the limit; passes at 0.999 of it and with
    allow_unstable; through a config (scenes.build) the same error names the override."""
    _, s = _column(1e-5, 1000)
    scene, mat = s.sim.scene, s.material
    limit = stable_dt(scene, mat)
    assert 1e-5 < limit < 1e-3  # the column's contacts and discs: ~4.6e-5 s
    hi = scene.replace(dt=1.01 * limit)
    lim_hi = stable_dt(hi, mat)  # the step stiffness depends a little on dt (trapezoid 1/C)
    with pytest.raises(ValueError, match=rf"above the stable explicit step {lim_hi:.4g} s"):
        check_dt(hi, mat)
    assert check_dt(hi, mat, allow_unstable=True) == lim_hi
    check_dt(scene.replace(dt=0.999 * stable_dt(scene.replace(dt=0.999 * limit), mat)), mat)
    with pytest.raises(ValueError, match=r"time\.allow_unstable_dt"):
        _column(1.01 * limit, 1000)


def test_dt_above_the_limit_is_rejected_by_the_cli(tmp_path, capsys):
    out = tmp_path / "never.h5"
    args = ["run", LATTICE, "--out", str(out)]
    for s in COLUMN + ["time.steps=1000", "time.dt=1e-3"]:
        args += ["--set", s]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "time.dt = 0.001 s is above the stable explicit step" in err
    assert "Traceback" not in err and not out.exists()


def _bound_run(factor, steps=100_000):
    """The column at ``factor`` x its stable step for ``steps`` steps (override on), float64.
    Returns (records, energy bound J, overlap bound m)."""
    _, s0 = _column(1e-5, 1000)
    limit = stable_dt(s0.sim.scene, s0.material)
    dt = factor * limit
    cfg, s = _column(dt, steps, "time.allow_unstable_dt=true")
    scene, mat = s.sim.scene, s.material
    p = mat.normal

    def measure(m, st):
        e = energies(scene, m, st)
        return {
            "energy": e["kinetic"] + e["elastic"],
            "overlap": jnp.maximum(jnp.max(st.contacts.delta), jnp.max(st.wall_contacts.delta)),
            "finite": jnp.all(jnp.isfinite(st.pos)) & jnp.all(jnp.isfinite(st.vel)),
        }

    every = cfg["time"]["record_every"]
    _, rec = jax.jit(make_rollout(s.sim, measure, every, steps // every))(mat, s.system)
    rec = jax.tree_util.tree_map(np.asarray, rec)
    # Quasi-static bound. Each column carries F_c = sigma a t (a: lateral spacing, t: disc
    # thickness 2R) through n_z - 1 particle and 2 wall contacts; at a held force F a creep
    # element stores at most F^2 (1/k_M + sum 1/k_i) / 2 (every Kelvin spring at F / k_i) and
    # its overlap is F J(t). Measured at 0.9: energy 1.0000 x and overlap 0.9985 x these static
    # values (the smoothstep ramp excites almost no ringing); the bounds allow 2 x for a
    # dynamic overshoot. An unstable run grows exponentially past any such bound.
    r = cfg["particles"]["radius"]
    f_c = cfg["load"]["stress"] * 2 * r * (1 + cfg["lattice"]["gap"]) * 2 * r
    n_z, cols = cfg["lattice"]["counts"][-1], cfg["lattice"]["counts"][0]
    spring = 0.5 * (1 / p.k_maxwell + np.sum(1 / np.asarray(p.k_kelvin)))
    e_bound = 2.0 * cols * (n_z + 1) * f_c**2 * spring
    t_end = steps * dt
    ov_bound = 2.0 * f_c * float(creep.compliance(p, t_end))
    return rec, e_bound, ov_bound


def test_bounded_at_0p9_of_the_stable_step_and_blows_up_at_1p5():
    """1e5 steps of the loaded column at 0.9 x stable_dt stay finite, with energy and overlap
    below the quasi-static bounds; the same run at 1.5 x (allow_unstable_dt) exceeds them (the
    bound is conservative: measured, 1.4 x stays bounded; the column's own limit is ~1.43 x)."""
    rec, e_bound, ov_bound = _bound_run(0.9)
    assert np.all(rec["finite"])
    assert np.max(rec["energy"]) < e_bound and np.max(rec["overlap"]) < ov_bound
    assert np.max(rec["energy"]) > 0.25 * e_bound  # the load is carried: the bound is not slack
    rec, e_bound, ov_bound = _bound_run(1.5)
    blew_up = ~np.all(rec["finite"]) or np.nanmax(rec["energy"]) > 1e3 * e_bound
    assert blew_up, (np.nanmax(rec["energy"]), e_bound)


# --------------------------------------------------------------------------- 2. gradients

R = 2.0**-10  # m (~1 mm), a power of two: "touching" (distance 2R, wall gap R) is exact
RHO = 1000.0  # kg/m^3
C0 = 2.0**-6  # m, a coordinate inside the box
P_N = creep.CreepParams(k_maxwell=1e3, c_maxwell=1e3, k_kelvin=[2e3, 5e3], c_kelvin=[20.0, 500.0])
P_T = creep.CreepParams(k_maxwell=5e2, c_maxwell=5e2, k_kelvin=[1e3, 2.5e3], c_kelvin=[10.0, 250.0])
FLOOR = wl.PlaneWall(normal=(0.0, 0.0, 1.0), origin=(0.0, 0.0, 0.0))
STEPS = 400  # 8 ms: a whole collision at 5 cm/s (contact ~1.5 ms)
# The pair-gradient tests below (one compiled value_and_grad per scheme, ~25 s to compile) run
# the exponential scheme in the long tier: the guards they test (zero overlap, the Coulomb cap,
# the history's rescale) are in contacts.pair_law, the same for both schemes, and the
# exponential step's own derivatives are checked against differences in test_creep.py.
SCHEMES = ["trapezoid", pytest.param("exponential", marks=pytest.mark.slow)]


def _material(mu=0.3):
    return Material(normal=P_N, shear=P_T, mu=mu, wall_normal=P_N, wall_shear=P_T, wall_mu=mu)


@cache
def _pair(scheme):
    """Two spheres of radius R above a floor, creep normal + shear, rotation, Coulomb friction on
    particle and wall contacts; dt = 2e-5 s (0.4 of the stable step). Returns
    (init(pos, vel), value_and_grad of the rollout loss w.r.t. (material, pos0, vel0), with the
    records as aux), compiled once per scheme: every case below is a different initial state."""
    r = np.full(2, R)
    m = RHO * 4 / 3 * np.pi * r**3
    scene = Scene(
        dim=3,
        box=(2.0**-5,) * 3,
        periodic=(False,) * 3,
        radius=r,
        mass=m,
        inertia=0.4 * m * r**2,
        dt=2e-5,
        scheme=scheme,
        friction=True,
        wall_friction=True,
        walls=(FLOOR,),
        capacity=2,
        skin=0.2 * R,
    )
    sim = make_simulation(scene)

    def measure(m, s):
        c = s.contacts  # the first slot of sphere 0: its contact with sphere 1
        return {
            "x": s.pos,
            "w": s.omega,
            "f": s.force,
            "wf": s.wall_force,
            "fn": c.normal.f[0, 0],
            "ft": c.shear.f[:, 0, 0],
        }

    roll = make_rollout(sim, measure, 1, STEPS)

    def loss(mat, p, v, s0):
        """Positions (linear and squared terms), spins, velocities and forces of every step,
        each scaled to order one."""
        _, rec = roll(mat, s0._replace(pos=p, vel=v))
        x = (rec["x"] - C0) / R
        out = jnp.sum(x + x**2) + jnp.sum(rec["w"] * R / 1e-2) + jnp.sum((v / 1e-2) ** 2)
        return out + jnp.sum((rec["f"] / 1e-3) ** 2), rec

    vg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2), has_aux=True))

    def run(pos, vel, mu=0.3):
        mat = _material(mu)
        s0 = sim.init(pos, vel, mat)
        (val, rec), grads = vg(mat, s0.pos, s0.vel, s0)
        return float(val), jax.tree_util.tree_map(np.asarray, rec), grads

    return run


def _assert_finite(val, grads):
    assert np.isfinite(val)
    flat, _ = jax.tree_util.tree_flatten_with_path(grads)
    for path, g in flat:
        assert np.all(np.isfinite(np.asarray(g))), jax.tree_util.keystr(path)


def _spheres(gap, z=C0):
    """Two spheres on a line along x at height z, ``gap`` m apart (0: exactly touching)."""
    return np.array([[C0, C0, z], [C0 + 2 * R + gap, C0, z]])


@pytest.mark.parametrize("scheme", SCHEMES)
def test_gradients_finite_at_contact_onset(scheme):
    """d loss / d (contact parameters, positions, velocities) finite when the contacts start at
    exactly zero overlap (sphere-sphere and sphere-floor, moving in obliquely; and at rest), and
    through a collision that crosses zero overlap twice (forms, rebounds, opens)."""
    run = _pair(scheme)
    pos = _spheres(0.0, z=R)  # touching each other and the floor
    vel = np.array([[1e-2, 2e-3, -1e-2], [-1e-2, 0.0, 1e-3]])  # m/s
    val, rec, g = run(pos, vel)
    _assert_finite(val, g)
    assert np.max(np.abs(rec["wf"])) > 0  # the floor contact formed
    assert abs(float(g[0].normal.k_maxwell)) > 0 and abs(float(g[0].wall_shear.k_maxwell)) > 0
    val, rec, g = run(pos, np.zeros_like(vel))  # at rest: no contact ever forms
    _assert_finite(val, g)
    # gap 2^-16 m (0.016 R), 5 cm/s each: contact after ~0.15 ms, opens again within 8 ms
    val, rec, g = run(_spheres(2.0**-16), np.array([[5e-2, 0, 0], [-5e-2, 0, 0]]))
    _assert_finite(val, g)
    on = np.nonzero(np.abs(rec["f"][:, 0, 0]) > 0)[0]
    assert on[0] > 0 and on[-1] < STEPS - 1, "the contact must form and open in the rollout"
    assert abs(float(g[0].normal.c_kelvin[0])) > 0


@pytest.mark.parametrize("scheme", SCHEMES)
def test_gradients_finite_through_coulomb_slip(scheme):
    """An oblique collision with mu = 0.1: the shear force reaches the cap (|f_t| = mu f_n, a
    division by |f_t|) for several steps; the gradient through it is finite and reaches mu."""
    mu = 0.1
    val, rec, g = _pair(scheme)(
        _spheres(2.0**-16), np.array([[5e-2, 3e-2, 0], [-5e-2, -3e-2, 0]]), mu
    )
    _assert_finite(val, g)
    f_n, f_t = rec["fn"], np.linalg.norm(rec["ft"], axis=1)  # the element forces, N
    slip = (f_n > 0) & np.isclose(f_t, mu * f_n, rtol=1e-9, atol=0)
    assert np.sum(slip) > 5, "no step slipped: the test must pass through the Coulomb cap"
    assert abs(float(g[0].mu)) > 0


@pytest.mark.parametrize("scheme", SCHEMES)
def test_gradient_at_zero_tangential_velocity_matches_finite_differences(scheme):
    """Head-on sphere pair resting on the floor, both contacts overlapping by 2^-18 m (0.004 R)
    from t = 0, at rest: the tangential velocity and the shear history are exactly zero, where
    the history's rescale onto the contact plane is undefined. d loss / d v_y of sphere 0
    (tangential to both contacts) must still carry the shear springs' response: before the fix
    in contacts._to_plane autodiff gave 1.46 against 0.865 by differences (a pair-only loss).
    Central differences with eps = 1e-7 m/s: the loss is smooth in v_y (the contact normals
    turn by O(eps) only), truncation O(eps^2), round-off ~1e-16 * loss / eps ~ 1e-6 absolute;
    rtol 1e-5."""
    run = _pair(scheme)
    ov = 2.0**-18
    pos = _spheres(-ov, z=R - ov)
    vel = np.zeros_like(pos)
    _, _, g = run(pos, vel)
    eps = 1e-7
    dv = np.zeros_like(vel)
    dv[0, 1] = eps
    fd = (run(pos, vel + dv)[0] - run(pos, vel - dv)[0]) / (2 * eps)
    ad = float(g[2][0, 1])
    assert abs(fd) > 1.0  # the shear coupling and spins contribute, not only drift
    np.testing.assert_allclose(ad, fd, rtol=1e-5)


# --------------------------------------------------------------------------- 3. parameter extremes

T_END = 0.05  # s: 2500 steps of the column, load ramp 0.01 s
EXTREME = COLUMN + ["contact.scheme=exponential", "load.ramp=0.01", f"time.duration={T_END}"]
K_M, C_M = 1e3, 1e3  # the column's normal law (configs/lattice_creep.toml)
K_K, C_K = np.array([2e3, 5e3]), np.array([20.0, 500.0])


def _law(k_m=K_M, c_m=C_M, k_k=K_K, c_k=C_K):
    return creep.CreepParams(k_m, c_m, np.asarray(k_k, float), np.asarray(c_k, float))


@cache
def _strain_runner(n_units: int):
    """strain(params) -> (records,) of the loaded column (exponential scheme), one compile per
    number of Kelvin units; wall contacts use the particle law."""
    kk = "[" + ", ".join(["2e3"] * n_units) + "]"
    ck = "[" + ", ".join(["20.0"] * n_units) + "]"
    extra = [f"contact.normal.k_kelvin={kk}", f"contact.normal.c_kelvin={ck}"]
    cfg = scenes.load_config(LATTICE, EXTREME + extra)
    s = scenes.build(cfg)
    every = cfg["time"]["record_every"]
    roll = jax.jit(make_rollout(s.sim, s.measure, every, s.steps // every))
    h0 = float(s.measure(s.material, s.system)["height"])

    def strain(p):
        mat = s.material._replace(normal=p, wall_normal=p)
        check_material(s.sim.scene, mat)  # extremes pass the setup checks
        assert check_dt(s.sim.scene, mat) > s.sim.scene.dt
        _, rec = roll(mat, s.system)
        return (h0 - np.asarray(rec["height"])) / h0

    return strain


def _series(a, b):
    return 1.0 / (1.0 / a + 1.0 / b)


# (label, extreme law, limit-model law, rtol). Scales: k tau = c of each unit; "-> inf" is
# 1e12 x (k T_END) for a dashpot, 1e6 x k_M for a spring; "-> 0" is 1e-6 x (k dt) for a
# dashpot (dt/tau = 1e6; at 1e-12 x (k dt) the exponential scheme's eigen-decomposition, whose
# round-off is eps times the fastest rate, misplaces the slow modes by 1%: docs/stability.md)
# and 1e-6 x k_M for a spring. rtol: the first neglected term relative to the compliance
# ~ 1e-3 m/N at T_END (e.g. 1/k_K = 1e-9 m/N for k_K = 1e6 k_M: 1e-6) with a factor 10, and
# not below 1e-9 (round-off of the exponential coefficients, a few 1e-13, grown along 2500
# steps of a dynamic column); 1e-6 for the c -> 0 cases (measured 1.1e-7: the round-off of the
# fast rate, eps x 1e6, shifts the slow modes).
DT = 2e-5
EXTREMES = [
    (
        "c_kelvin[0] -> inf: unit 0 locked",
        _law(c_k=[1e12 * 2e3 * T_END, 500.0]),
        _law(k_k=[5e3], c_k=[500.0]),
        1e-9,
    ),
    (
        "c_kelvin[1] -> inf: unit 1 locked",
        _law(c_k=[20.0, 1e12 * 5e3 * T_END]),
        _law(k_k=[2e3], c_k=[20.0]),
        1e-9,
    ),
    (
        "c_maxwell -> inf: standard linear solid",
        _law(c_m=1e12 * K_M * T_END),
        _law(c_m=1e300),
        1e-9,
    ),
    (
        "c_kelvin[0] -> 0: unit 0 a spring in series",
        _law(c_k=[1e-6 * 2e3 * DT, 500.0]),
        _law(k_m=_series(K_M, 2e3), k_k=[5e3], c_k=[500.0]),
        1e-6,
    ),
    (
        "c_kelvin[1] -> 0: unit 1 a spring in series",
        _law(c_k=[20.0, 1e-6 * 5e3 * DT]),
        _law(k_m=_series(K_M, 5e3), k_k=[2e3], c_k=[20.0]),
        1e-6,
    ),
    (
        "k_kelvin[0] / k_M = 1e6: unit 0 rigid",
        _law(k_k=[1e9, 5e3]),
        _law(k_k=[5e3], c_k=[500.0]),
        1e-5,
    ),
    (
        "k_kelvin[1] / k_M = 1e6: unit 1 rigid",
        _law(k_k=[2e3, 1e9]),
        _law(k_k=[2e3], c_k=[20.0]),
        1e-5,
    ),
    # a vanishing Kelvin spring leaves its dashpot in series with the Maxwell dashpot; the
    # neglected spring relaxes over c / k = 2e4 s (unit 0): relative error ~ T_END / 2e4
    (
        "k_kelvin[0] / k_M = 1e-6: unit 0 a dashpot",
        _law(k_k=[1e-3, 5e3]),
        _law(c_m=_series(C_M, 20.0), k_k=[5e3], c_k=[500.0]),
        1e-5,
    ),
    (
        "k_kelvin[1] / k_M = 1e-6: unit 1 a dashpot",
        _law(k_k=[2e3, 1e-3]),
        _law(c_m=_series(C_M, 500.0), k_k=[2e3], c_k=[20.0]),
        1e-5,
    ),
]


@pytest.mark.parametrize("label, extreme, limit, rtol", EXTREMES, ids=[e[0] for e in EXTREMES])
def test_extreme_parameters_give_the_limit_model(label, extreme, limit, rtol):
    """The loaded column's creep strain with one parameter at an extreme equals the strain of
    the limit model (one unit fewer, or units combined), run through the same engine."""
    got = _strain_runner(2)(extreme)
    want = _strain_runner(limit.n_kelvin)(limit)
    assert np.all(np.isfinite(got)) and want[-1] > 0
    np.testing.assert_allclose(got, want, rtol=rtol, atol=rtol * np.max(np.abs(want)))


def test_compliance_independent_of_the_load_over_seven_decades():
    """Linear contacts: strain / stress of the column is the same for 5e-4 .. 5e3 Pa (500 Pa
    x 1e-6 .. 10; overlaps from 4e-12 m to 4e-5 m = 0.04 R). Tolerance: the positions' round-off
    (eps |x| ~ 2e-18 m) over the smallest overlap, x 10: 5e-6."""
    out = {}
    for sigma in (5e-4, 500.0, 5e3):
        c2 = scenes.load_config(LATTICE, EXTREME + [f"load.stress={sigma}"])
        s2 = scenes.build(c2)
        every = c2["time"]["record_every"]
        h0 = float(s2.measure(s2.material, s2.system)["height"])
        _, rec = jax.jit(make_rollout(s2.sim, s2.measure, every, s2.steps // every))(
            s2.material, s2.system
        )
        out[sigma] = (h0 - np.asarray(rec["height"])) / h0 / sigma
    np.testing.assert_allclose(out[5e-4], out[500.0], rtol=5e-6)
    np.testing.assert_allclose(out[5e3], out[500.0], rtol=1e-9)


@pytest.mark.parametrize(
    "override, x64, needle",
    [
        ("contact.normal.c_kelvin=[20.0, 1e39]", False, r"c_kelvin .* outside .* float32"),
        ("contact.normal.k_kelvin=[2e3, 1e-39]", False, r"k_kelvin .* outside .* float32"),
        ("contact.normal.c_kelvin=[20.0, 1e308]", True, r"step coefficients .* not finite"),
    ],
)
def test_unrepresentable_parameters_are_rejected_at_setup(override, x64, needle):
    """Values that overflow / underflow the run's float type (float32 when x64 is off, as with
    dem-jax run --dtype float32), or whose step coefficients do (2 c = inf in float64), are
    refused when the scene is built, naming the key and what to change, instead of NaN forces
    from the first step (float32 c_kelvin = 1e39: NaN kinetic energy, measured)."""
    with jax.enable_x64(x64):
        cfg = scenes.load_config(LATTICE, COLUMN + ["time.steps=1000", override])
        with pytest.raises(ValueError, match=needle) as err:
            scenes.build(cfg)
    assert "contact.normal" in str(err.value)
    assert "float64" in str(err.value) or "rescale" in str(err.value)


def test_float32_keeps_extreme_but_representable_parameters_finite():
    """float32 near the edge of what the check admits (c_kelvin = 1e30 N s/m, k_kelvin =
    1e-30 N/m, both inside float32's normal range) builds and runs with every record finite."""
    with jax.enable_x64(False):
        cfg = scenes.load_config(
            LATTICE,
            COLUMN
            + [
                "time.steps=2000",
                "contact.normal.c_kelvin=[20.0, 1e30]",
                "contact.normal.k_kelvin=[2e3, 1e-30]",
            ],
        )
        s = scenes.build(cfg)
        every = cfg["time"]["record_every"]
        _, rec = jax.jit(make_rollout(s.sim, s.measure, every, s.steps // every))(
            s.material, s.system
        )
        assert s.system.pos.dtype == np.float32
        for k, v in rec.items():
            assert np.all(np.isfinite(np.asarray(v))), k


# --------------------------------------------------------------------------- 4. ringing at setup

CREEP_TEST = "configs/creep_test.toml"
# the 120-sphere packing of tests/test_creep_test.py (cached per process when run together)
SMALL_PACKING = ["packing.n_particles=120", "load.stress=50", "time.duration=0.001"]


def test_trapezoid_ringing_is_announced_when_a_creep_test_is_set_up():
    """dt = 8e-6 s against a Kelvin time 1e-4 / 2e3 = 5e-8 s (dt/tau = 160): the build warns,
    naming the law and the unit and pointing to the exponential scheme; the exponential
    scheme on the same parameters builds without that warning."""
    ring = SMALL_PACKING + ["contact.normal.c_kelvin=[1e-4, 500.0]"]
    with pytest.warns(UserWarning) as rec:
        scenes.build(scenes.load_config(CREEP_TEST, ring))
    msgs = [str(w.message) for w in rec if "rings" in str(w.message)]
    assert any(m.startswith("contact.normal:") and "kelvin[0] (dt/tau = 160)" in m for m in msgs)
    assert any(m.startswith("contact.wall.normal:") for m in msgs)  # walls use the same law
    assert all("contact.scheme = 'exponential'" in m and "dt below" in m for m in msgs)
    with warnings.catch_warnings(record=True) as quiet:
        warnings.simplefilter("always")
        scenes.build(scenes.load_config(CREEP_TEST, ring + ["contact.scheme=exponential"]))
    assert not [w for w in quiet if "rings" in str(w.message)]


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_creep_below_the_position_resolution_is_announced(dtype):
    """The float32 creep test of the trade study (benchmarks/results/tradeoff.md): 3e-10 m of
    creep per step in a 1 cm sample, where float32 positions are spaced by ~1e-9 m, gave J(t)
    14-15 % off. Such a run warns after it (the ratio is < 10 spacings); the same record in
    float64 (spacing 1.7e-18 m) does not. The scenes call the check for uncompensated runs only
    (numerics.compensated = false): compensated float32, the default, resolves such creep and
    does not warn (tests/test_compensated.py)."""
    from dem_jax.scenes.common import warn_unresolved_creep

    every, h0 = 50, 0.01
    plate = (3e-10 * every * np.arange(40)).astype(dtype)  # 3e-10 m per step, creeping
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ratio = warn_unresolved_creep(plate, every, h0, "creep_test")
    # float32 rounds the record itself, so the measured per-step creep is 3e-10 to ~1 %
    assert ratio == pytest.approx(3e-10 / np.spacing(dtype(h0)), rel=0.02)
    named = [w for w in caught if "creep_test" in str(w.message) and "float64" in str(w.message)]
    assert len(named) == (1 if dtype is np.float32 else 0)
