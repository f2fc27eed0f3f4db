"""Compensated (double-float) positions: ``Scene.compensated`` / ``numerics.compensated``.

float32 positions ~1 cm from the origin are spaced by ~1e-9 m, more than the creep of a step
(3e-10 m in the creep test): ``pos + dt v`` rounds the increment away. The compensated drift
carries the rounding error in a low part (``System.pos_lo``, ``WallState.origin_lo``). What is
checked here: the error-free sum under jit, a free particle creeping at a sub-spacing velocity
(with and without a periodic crossing), a float32 two-sphere creep column against float64, the
float64 default being the uncompensated program, the config key, gradients and vmap.
"""

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_stability import COLUMN, LATTICE

from dem_jax import creep, scenes
from dem_jax import walls as wl
from dem_jax.config import ConfigError
from dem_jax.ensemble import ensemble_rollout, stack
from dem_jax.rollout import make_rollout
from dem_jax.scenes.common import compensated_for
from dem_jax.simulate import Material, Scene, make_simulation, positions
from dem_jax.space import two_sum

LAW = creep.CreepParams(1e3, 1e3, [2e3, 5e3], [20.0, 500.0])
R = 2.0**-10  # m; radius and coordinates below are dyadic: exact in float32
DT = 2.0**-17  # s (7.6e-6 s): the float32 clock n dt is exact, so records align with float64


def test_two_sum_is_error_free_under_jit():
    """s + e == a + b exactly (checked in float64) for float32 pairs of every relative size,
    jitted as the step is."""
    rng = np.random.default_rng(0)
    a = (rng.uniform(-1, 1, 4000) * 10.0 ** rng.uniform(-12, 0, 4000)).astype(np.float32)
    b = (rng.uniform(-1, 1, 4000) * 10.0 ** rng.uniform(-12, 0, 4000)).astype(np.float32)
    with jax.enable_x64(False):
        s, e = jax.jit(two_sum)(jnp.asarray(a), jnp.asarray(b))
    s, e = np.asarray(s, np.float64), np.asarray(e, np.float64)
    exact = a.astype(np.float64) + b.astype(np.float64)  # exact: 24 + 24 bits fit in 53
    np.testing.assert_array_equal(s + e, exact)
    np.testing.assert_array_equal(s, (a + b).astype(np.float64))


# --------------------------------------------------------------------------- a free particle


def _free_run(compensated, periodic, x0, v, steps):
    """Particle 0 moving at v along x from x0 (no contact), float32; returns hi, lo of x."""
    m = 1000 * 4 / 3 * np.pi * R**3
    scene = Scene(
        dim=3,
        box=(2.0**-6,) * 3,
        periodic=(periodic,) * 3,
        radius=np.full(2, R),
        mass=np.full(2, m),
        inertia=np.full(2, 0.4 * m * R * R),
        dt=1e-5,
        rotation=False,
        shear=False,
        neighbor_method="all_pairs",
        capacity=2,
        skin=0.1 * R,
        compensated=compensated,
    )
    mat = Material(normal=LAW)
    sim = make_simulation(scene)
    pos = np.array([[x0, 5e-3, 5e-3], [3e-3, 1.2e-2, 1.2e-2]])
    vel = np.array([[v, 0.0, 0.0], [0.0, 0.0, 0.0]])
    with jax.enable_x64(False):
        s0 = sim.init(jnp.asarray(pos, jnp.float32), jnp.asarray(vel, jnp.float32), mat)
        s, _ = jax.jit(make_rollout(sim, lambda _m, s: {"t": s.time}, steps, 1))(mat, s0)
    lo = 0.0 if s.pos_lo is None else float(s.pos_lo[0, 0])
    return float(s.pos[0, 0]), lo


@pytest.mark.parametrize("periodic", [False, True])
def test_sub_spacing_velocity_accumulates_with_compensation(periodic):
    """1e-10 m per step (v = 1e-5 m/s, dt = 1e-5 s) at x ~ 1.5 cm, where float32 positions are
    9.3e-10 m apart, for 10^4 steps (1e-6 m). Compensated: hi + lo ends where the float64 sum
    of the same float32 increments says, to 4 float32 ulps of the displacement (each step adds
    an error ~ eps * ulp(x) ~ 1e-16 m; 1e4 of them stay below 1e-12 m). Uncompensated: each
    increment rounds away and the particle does not move. Periodic: the particle starts 5e-7 m
    below the box side and crosses it half way (the wrap's own rounding goes to the low part)."""
    side = 2.0**-6
    x0, v, steps = (side - 5e-7 if periodic else 0.015), 1e-5, 10_000
    x0_32 = float(np.float32(x0))
    step = float(np.float32(np.float32(1e-5) * np.float32(v)))  # dt v as the step forms it
    want = x0_32 + steps * step - (side if periodic else 0.0)
    hi, lo = _free_run(True, periodic, x0, v, steps)
    ulp = float(np.spacing(np.float32(steps * step)))
    assert abs(hi + lo - want) <= 4 * ulp, (hi, lo, want)
    hi0, lo0 = _free_run(False, periodic, x0, v, steps)
    assert lo0 == 0.0 and hi0 == x0_32  # not moved at all: 1e-10 < half the spacing
    assert abs(hi0 - (want + (side if periodic else 0.0))) > 0.9 * steps * step


# --------------------------------------------------------------------------- a creep column

Z0 = 2.0**-5  # m: the floor at 3.1 cm, float32 spacing 3.7e-9 m up to 6.25 cm
F = 5e-4  # N on the platen: ~1e-10 m of creep per step late in the run


def _column(compensated, dtype, n_rec=50, every=128):
    """Two spheres stacked between a fixed floor at Z0 and a load-controlled platen pressed by
    F (0.005 s smoothstep), the creep-test laws on the three contacts in series. Returns record
    times (s) and J(t) = platen displacement / F (m/N)."""
    m = 1000 * 4 / 3 * np.pi * R**3
    top = Z0 + 4 * R
    walls = (
        wl.PlaneWall(normal=(0.0, 0.0, 1.0), origin=(0.0, 0.0, Z0)),
        wl.PlaneWall(
            normal=(0.0, 0.0, -1.0),
            origin=(0.0, 0.0, top),
            controlled=(False, False, True),
            load=(0.0, 0.0, -F),
            mass=m,
        ),
    )
    scene = Scene(
        dim=3,
        box=(2.0**-4,) * 3,
        periodic=(False,) * 3,
        radius=np.full(2, R),
        mass=np.full(2, m),
        inertia=np.full(2, 0.4 * m * R * R),
        dt=DT,
        rotation=False,
        shear=False,
        walls=walls,
        load_ramp=0.005,
        neighbor_method="all_pairs",
        capacity=2,
        skin=0.1 * R,
        compensated=compensated,
    )
    mat = Material(normal=LAW, wall_normal=LAW)
    sim = make_simulation(scene)
    pos = np.array([[2.0**-6, 2.0**-6, Z0 + R], [2.0**-6, 2.0**-6, Z0 + 3 * R]])

    def measure(_, s):  # the platen's displacement: high parts first, then the low part
        d = top - s.walls.origin[1, 2]
        if s.walls.origin_lo is not None:
            d = d - s.walls.origin_lo[1, 2]
        return {"t": s.time, "J": d / F}

    s0 = sim.init(jnp.asarray(pos, dtype), jnp.zeros((2, 3), dtype), mat)
    _, rec = jax.jit(make_rollout(sim, measure, every, n_rec))(mat, s0)
    return np.asarray(rec["t"], float), np.asarray(rec["J"], float)


def test_float32_creep_column_matches_float64_with_compensation():
    """J(t) of the column over 0.01..0.05 s (past the ramp), float32 against float64.

    Per step the platen creeps ~1e-10 m at z = 3.3 cm, where float32 positions are 3.7e-9 m
    apart. Compensated float32 is within 5e-4 of float64 (measured 2.5e-4). Its floor is
    float32 arithmetic, not the positions: the contact law alone, driven by the float64
    displacement history in float32 (creep.force_history), is 1.3e-4 off in force (the slow
    units' step coefficients round at eps / (dt / tau)), and each contact's overlap is formed
    from a distance ~2R rounded to ~1.2e-10 m (2.5e-5 of the 2.4e-6 m platen displacement per
    contact). Uncompensated float32 is > 1 % off (measured 2.1 %; 1.1 % with the column at
    1.6 cm, 0.4 % at 0.8 cm: the positions' spacing sets it)."""
    t, j64 = _column(False, np.float64)
    with jax.enable_x64(False):
        t32, jc = _column(True, np.float32)
        _, jp = _column(False, np.float32)
    np.testing.assert_array_equal(t32, t)  # dyadic dt: the float32 clock is exact
    late = t >= 0.01
    err_c = np.max(np.abs(jc[late] - j64[late]) / j64[late])
    err_p = np.max(np.abs(jp[late] - j64[late]) / j64[late])
    assert err_c < 5e-4, err_c
    assert err_p > 1e-2, err_p
    # float64 compensated is the float64 result to the plain float64 run's own position
    # round-off (spacing 3.5e-18 m at 3 cm, 6400 steps: measured 2e-16 m of 2.4e-6 m)
    _, j64c = _column(True, np.float64)
    np.testing.assert_allclose(j64c, j64, rtol=1e-8)


# --------------------------------------------------------------------------- the option

# the 2 x 8 disc column of test_stability.py, recorded every 500 steps
COLUMN = [*COLUMN[:-1], "time.record_every=500"]


def _lattice(*extra):
    cfg = scenes.load_config(LATTICE, COLUMN + list(extra))
    return cfg, scenes.build(cfg)


def _records(cfg, s):
    every = cfg["time"]["record_every"]
    fn = jax.jit(make_rollout(s.sim, s.measure, every, s.steps // every))
    return fn, fn(s.material, s.system)


def test_float64_default_is_the_uncompensated_program():
    """In float64 "auto" is off: no low-part leaves, the same lowered program and bitwise the
    same results as numerics.compensated = false; true changes the program (and keeps the
    results to round-off). (The program text and final states of this and two other float64
    scenes were also compared with the tree before the option existed, b0f2f67: identical;
    benchmarks/results/compensated_positions.md.)"""
    cfg, s = _lattice("time.steps=2000")
    cfg_off, s_off = _lattice("time.steps=2000", "numerics.compensated=false")
    cfg_on, s_on = _lattice("time.steps=2000", "numerics.compensated=true")
    assert cfg["numerics"]["compensated"] == "auto"
    assert not s.sim.scene.compensated and s_on.sim.scene.compensated
    assert s.system.pos_lo is None and s.system.walls.origin_lo is None
    assert len(jax.tree_util.tree_leaves(s.system)) == len(jax.tree_util.tree_leaves(s_off.system))
    fn, (fin, rec) = _records(cfg, s)
    fn_off, (fin_off, rec_off) = _records(cfg_off, s_off)
    fn_on, (fin_on, rec_on) = _records(cfg_on, s_on)
    text = fn.lower(s.material, s.system).as_text()
    assert text == fn_off.lower(s_off.material, s_off.system).as_text()
    assert text != fn_on.lower(s_on.material, s_on.system).as_text()
    for a, b in zip(
        jax.tree_util.tree_leaves((fin, rec)),
        jax.tree_util.tree_leaves((fin_off, rec_off)),
        strict=True,
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_allclose(rec_on["height"], rec["height"], rtol=1e-13)
    assert fin_on.pos_lo is not None and fin_on.walls.origin_lo is not None


def test_auto_follows_the_working_dtype():
    assert compensated_for("auto", np.float32) is True
    assert compensated_for("auto", np.float64) is False  # x64 on (conftest)
    assert compensated_for(False, np.float32) is False
    assert compensated_for(True, np.float64) is True
    with jax.enable_x64(False):
        assert compensated_for("auto") is True  # float64 asked, float32 computed
        _, s = _lattice("time.steps=500")
        assert s.sim.scene.compensated and s.system.pos_lo.dtype == np.float32
        assert s.system.walls.origin_lo.dtype == np.float32
        _, s = _lattice("time.steps=500", "numerics.compensated=false")
        assert not s.sim.scene.compensated and s.system.pos_lo is None


@pytest.mark.parametrize(
    "override, needle",
    [
        ("numerics.compensated=yes", 'numerics.compensated must be true, false or "auto"'),
        ("numerics.compensated=1", 'numerics.compensated must be true, false or "auto"'),
        ("numerics.compensate=true", "unknown config key 'numerics.compensate'"),
    ],
)
def test_numerics_key_is_validated(override, needle):
    with pytest.raises(ConfigError) as err:
        scenes.load_config(LATTICE, COLUMN + [override])
    assert needle in str(err.value)


@pytest.mark.slow
def test_compensated_runs_do_not_warn_of_unresolved_creep():
    """The lattice column in float32 (0.1 s): the creep per step (~5e-10 m) is below the
    spacing of positions ~1.6 cm from the floor, so the uncompensated run warns after it
    (dem_jax.scenes.common.warn_unresolved_creep); the compensated one carries the increments
    and does not. Both records are rounded to float32 once, so the compensated curve is within
    5e-4 of float64 (measured 2e-4 over 0.3 s; the float32 contact law's own floor, see
    test_float32_creep_column_matches_float64_with_compensation)."""
    steps = ["time.steps=5000"]

    def creep_curve(*extra):
        cfg, s = _lattice(*steps, *extra)
        _, (_, rec) = _records(cfg, s)
        rec = jax.tree_util.tree_map(np.asarray, rec)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            out = s.post(rec)["creep"]
        named = [w for w in caught if "lattice_creep" in str(w.message)]
        return out, named

    ref, named = creep_curve()
    assert not named
    with jax.enable_x64(False):
        comp, named_c = creep_curve()
        plain, named_p = creep_curve("numerics.compensated=false")
    assert not named_c
    assert len(named_p) == 1 and "numerics.compensated" in str(named_p[0].message)
    late = ref["time"] >= 0.04
    err = np.abs(comp["compliance"][late] - ref["compliance"][late]) / ref["compliance"][late]
    assert np.max(err) < 5e-4


@pytest.mark.slow
def test_gradients_and_vmap_through_the_compensated_step():
    """float64 with compensation forced on: the gradient of the column's final platen
    displacement with respect to the Maxwell dashpot equals the uncompensated one (the low
    parts carry no derivative: d lo = 0 in two_sum), and a vmapped ensemble of two materials
    gives each member's single run."""
    out = {}
    for comp in (False, True):
        cfg, s = _lattice("time.steps=500", f"numerics.compensated={str(comp).lower()}")
        every = cfg["time"]["record_every"]
        roll = make_rollout(s.sim, s.measure, every, s.steps // every)

        def loss(c_m, s=s, roll=roll):
            mat = s.material._replace(normal=dataclasses.replace(s.material.normal, c_maxwell=c_m))
            return roll(mat, s.system)[1]["height"][-1]

        out[comp] = jax.jit(jax.grad(loss))(jnp.asarray(1e3))
        if comp:
            mats = [
                s.material._replace(normal=dataclasses.replace(s.material.normal, c_maxwell=c))
                for c in (5e2, 2e3)
            ]
            batch = jax.jit(ensemble_rollout(s.sim, s.measure, every, s.steps // every))
            sys_b, rec_b = batch(stack(mats), s.system)
            assert sys_b.pos_lo.shape == (2,) + s.system.pos.shape
            for i, m in enumerate(mats):
                _, rec_i = jax.jit(roll)(m, s.system)
                np.testing.assert_allclose(rec_b["height"][i], rec_i["height"], rtol=1e-13)
    assert np.isfinite(out[True]) and out[False] != 0
    np.testing.assert_allclose(out[True], out[False], rtol=1e-9)


def test_outputs_write_the_compensated_sum():
    """positions(system) and walls.origins(state): high + low parts."""
    with jax.enable_x64(False):
        _, s = _lattice("time.steps=500")
        sys = s.system._replace(pos_lo=jnp.full_like(s.system.pos, 2.0**-40))
        np.testing.assert_array_equal(positions(sys), sys.pos + sys.pos_lo)
        st = sys.walls._replace(origin_lo=jnp.full_like(sys.walls.origin, 2.0**-40))
        np.testing.assert_array_equal(wl.origins(st), st.origin + st.origin_lo)
    _, s64 = _lattice("time.steps=500")
    assert positions(s64.system) is s64.system.pos
