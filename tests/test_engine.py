"""DEM engine: the contact recurrence inside the step, conservation laws, history, overflow."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dem_jax import creep
from dem_jax.rollout import CapacityError, make_rollout, run
from dem_jax.simulate import Material, Scene, check_dt, energies, make_simulation

R, RHO = 1e-3, 1000.0
P_N = creep.CreepParams(k_maxwell=1e3, c_maxwell=1e3, k_kelvin=[2e3, 5e3], c_kelvin=[20.0, 500.0])
P_T = creep.CreepParams(k_maxwell=5e2, c_maxwell=5e2, k_kelvin=[1e3, 2.5e3], c_kelvin=[10.0, 250.0])


def _bodies(p, dim=3, density=RHO, radius=R):
    r = np.full(p, radius)
    m = density * 4 / 3 * np.pi * r**3
    return r, m, 0.4 * m * r**2


def _scene(pos, box, periodic, dim=3, density=RHO, **kw):
    r, m, i = _bodies(len(pos), dim, density)
    kw.setdefault("dt", 1e-5)
    return Scene(
        dim=dim, box=tuple(box), periodic=tuple(periodic), radius=r, mass=m, inertia=i, **kw
    )


def _records(sim, mat, sys, steps, every, measure):
    fn = jax.jit(make_rollout(sim, measure, every, steps // every))
    return fn(mat, sys)


@pytest.mark.parametrize("scheme", ["trapezoid", "exponential"])
def test_two_spheres_head_on_reproduce_the_recurrence(scheme):
    """The overlap history of a head-on collision, fed to force_history, gives the same force."""
    pos = np.array([[0.01, 0.01, 0.01], [0.01 + 2 * R + 1e-6, 0.01, 0.01]])
    vel = np.array([[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0]])
    scene = _scene(
        pos,
        (0.02, 0.02, 0.02),
        (False,) * 3,
        scheme=scheme,
        shear=False,
        rotation=False,
        capacity=4,
        skin=0.2 * R,
    )
    mat = Material(normal=P_N)
    sim = make_simulation(scene)
    sys0 = sim.init(pos, vel, mat)

    def measure(m, s):
        return {
            "delta": jnp.max(s.contacts.delta[:, 0]),
            "f": s.contacts.normal.f[:, 0].sum(),
            "fx": s.force[0, 0],
        }

    _, rec = _records(sim, mat, sys0, 400, 1, measure)
    delta, f = np.asarray(rec["delta"]), np.asarray(rec["f"])
    assert delta.max() > 1e-6  # they did collide
    # contact exists over a contiguous window; the recurrence sees overlap history from 0
    on = np.nonzero(delta > 0)[0]
    first, last = on[0], on[-1]
    assert np.all(delta[first : last + 1] > 0)
    u = np.concatenate([[0.0], delta[first : last + 1]])
    ref = np.asarray(creep.force_history(P_N, u, scene.dt, scheme))[1:]
    # Same recurrence; only floating-point contraction differs (XLA fuses the overlap into the
    # step). Overlaps come from coordinates ~1e-2 m: a few ulp there (1e-17 m) times k_M
    # (1e3 N/m) bounds the absolute force difference: atol 1e-13 N.
    np.testing.assert_allclose(f[first : last + 1], ref, rtol=1e-10, atol=1e-13)
    # the applied force on sphere 0 is -max(f, 0) along x
    np.testing.assert_allclose(
        np.asarray(rec["fx"])[first : last + 1], -np.maximum(ref, 0), rtol=1e-10, atol=1e-13
    )


def _gas(n_side=4, spacing=2.3 * R, seed=0, v=0.3):
    g = (np.arange(n_side) + 0.5) * spacing
    pos = np.stack([x.ravel() for x in np.meshgrid(g, g, g, indexing="ij")], -1)
    rng = np.random.default_rng(seed)
    pos = pos + rng.uniform(-0.1 * R, 0.1 * R, pos.shape)
    vel = rng.uniform(-v, v, pos.shape)
    return pos, vel, n_side * spacing


def test_elastic_contacts_conserve_energy():
    """Dashpots -> infinity: total energy conserved to O(dt^2) (velocity Verlet).

    Normal contacts only: a shear spring that is still stretched when its contact opens loses
    its energy with the dropped history (the contact-loss rule), so shear is not conservative.
    Measured drift at dt = 2e-6 s: 9e-5 of the energy over 1e4 steps (64 spheres, 28 contacts at
    most); the bound is 5x that, and halving dt must cut the drift by more than 3x.
    """
    big = 1e30
    pn = creep.CreepParams(k_maxwell=1e3, c_maxwell=big, k_kelvin=[2e3], c_kelvin=[big])
    pos, vel, side = _gas()
    drift = []
    for dt in (2e-6, 1e-6):
        scene = _scene(
            pos,
            (side,) * 3,
            (True,) * 3,
            dt=dt,
            capacity=12,
            skin=0.3 * R,
            shear=False,
            rotation=False,
        )
        mat = Material(normal=pn)
        check_dt(scene, mat)
        sim = make_simulation(scene)
        s0 = sim.init(pos, vel, mat)

        def measure(m, s, scene=scene):
            e = energies(scene, m, s)
            return {
                "e": e["kinetic"] + e["elastic"],
                "contacts": jnp.sum(s.contacts.delta > 0),
                "builds": s.nbrs.n_builds,
            }

        _, rec = _records(sim, mat, s0, int(round(0.02 / dt)), 100, measure)
        assert np.max(rec["contacts"]) > 4 and rec["builds"][-1] > 5  # collisions, rebuilds
        e = np.asarray(rec["e"])
        e0 = float(energies(scene, mat, s0)["kinetic"])
        drift.append(np.max(np.abs(e - e0)) / e0)
    assert drift[0] < 5e-4, drift
    assert drift[0] / drift[1] > 3.0, drift


def test_momentum_conserved_with_full_physics():
    """Creep normal + shear, rotation, Coulomb slip, periodic box: linear momentum to round-off."""
    pos, vel, side = _gas()
    scene = _scene(pos, (side,) * 3, (True,) * 3, dt=5e-6, capacity=12, skin=0.3 * R, friction=True)
    mat = Material(normal=P_N, shear=P_T, mu=0.3)
    sim = make_simulation(scene)
    s0 = sim.init(pos, vel, mat)
    mass = jnp.asarray(scene.mass)

    def measure(m, s):
        return {
            "p": jnp.sum(mass[:, None] * s.vel, axis=0),
            "contacts": jnp.sum(s.contacts.delta > 0),
        }

    _, rec = _records(sim, mat, s0, 2000, 100, measure)
    assert np.max(rec["contacts"]) > 4
    p0 = np.asarray(jnp.sum(mass[:, None] * s0.vel, axis=0))
    scale = float(np.sum(scene.mass[:, None] * np.abs(vel)))
    assert np.max(np.abs(np.asarray(rec["p"]) - p0)) / scale < 1e-12


def test_angular_momentum_conserved_for_an_isolated_cluster():
    pos, vel, side = _gas(n_side=3)
    pos = pos + 0.01  # away from the faces of a large periodic box
    scene = _scene(pos, (0.05,) * 3, (True,) * 3, dt=2e-6, capacity=12, skin=0.3 * R, friction=True)
    mat = Material(normal=P_N, shear=P_T, mu=0.5)
    sim = make_simulation(scene)
    s0 = sim.init(pos, vel * 0.3, mat)
    m = jnp.asarray(scene.mass)
    inertia = jnp.asarray(scene.inertia)

    def ang(s):
        return jnp.sum(m[:, None] * jnp.cross(s.pos, s.vel), 0) + jnp.sum(
            inertia[:, None] * s.omega, 0
        )

    _, rec = _records(
        sim, mat, s0, 4000, 100, lambda mm, s: {"L": ang(s), "w": jnp.max(jnp.abs(s.omega))}
    )
    assert float(rec["w"].max()) > 0  # friction spun the particles
    l0 = np.asarray(ang(s0))
    scale = float(jnp.sum(m * jnp.linalg.norm(s0.pos, axis=1) * jnp.linalg.norm(s0.vel, axis=1)))
    assert np.max(np.abs(np.asarray(rec["L"]) - l0)) / scale < 1e-11


def test_history_survives_rebuilds():
    """A sustained contact drifting across a periodic box through many neighbour rebuilds keeps
    its creep state: its force follows force_history of its own overlap history."""
    pos = np.array([[0.002, 0.005, 0.005], [0.002 + 2 * R - 2e-6, 0.005, 0.005]])
    vel = np.array([[0.5, 0.3, 0.0], [0.5, 0.3, 0.0]])
    scene = _scene(
        pos,
        (0.01,) * 3,
        (True,) * 3,
        density=1e9,
        shear=False,
        rotation=False,
        capacity=4,
        skin=0.1 * R,
        dt=1e-5,
    )
    mat = Material(normal=P_N)
    sim = make_simulation(scene)
    s0 = sim.init(pos, vel, mat)

    def measure(m, s):
        return {
            "delta": s.contacts.delta[:, 0].max(),
            "f": s.contacts.normal.f[:, 0].sum(),
            "builds": s.nbrs.n_builds,
        }

    _, rec = _records(sim, mat, s0, 3000, 1, measure)
    assert rec["builds"][-1] > 20
    delta = np.asarray(rec["delta"])
    assert np.all(delta > 0)
    ref = np.asarray(creep.force_history(P_N, np.concatenate([[0.0], delta]), scene.dt))[1:]
    np.testing.assert_allclose(np.asarray(rec["f"]), ref, rtol=1e-10)


def _converging(capacity):
    """A sparse lattice (no neighbour candidates at t = 0) whose particles converge on its centre,
    so the neighbour count rises during the run."""
    pos, _, side = _gas(n_side=4, spacing=2.6 * R, v=0.0)
    centre = pos.mean(axis=0)
    vel = -60.0 * (pos - centre)  # m/s: ~0.4 m/s at the corners
    scene = _scene(
        pos,
        (side,) * 3,
        (True,) * 3,
        capacity=capacity,
        skin=0.4 * R,
        shear=False,
        rotation=False,
        dt=5e-6,
    )
    return pos, vel, scene


def test_overflow_is_an_error_or_is_grown():
    pos, vel, scene = _converging(capacity=2)
    mat = Material(normal=P_N)
    sim = make_simulation(scene)
    s0 = sim.init(pos, vel, mat)

    def measure(m, s):
        return {"f": jnp.sum(jnp.maximum(s.contacts.normal.f, 0))}

    with pytest.raises(CapacityError, match="neighbors.capacity"):
        run(sim, mat, s0, 600, 50, measure, on_overflow="error")
    with pytest.raises(CapacityError, match=r"at least \d+ \(still overflowing after 0 growths"):
        run(sim, mat, s0, 600, 50, measure, max_grow=0)  # the retries spent: the one type
    _, rec, sim2 = run(sim, mat, s0, 600, 50, measure, on_overflow="grow")
    assert sim2.scene.capacity > 2
    assert rec["f"][-1] > 0  # the converging particles are in contact by the end
    pos, vel, big = _converging(capacity=16)
    simb = make_simulation(big)
    _, ref, _ = run(simb, mat, simb.init(pos, vel, mat), 600, 50, measure)
    np.testing.assert_allclose(rec["f"], ref["f"], rtol=1e-12)


def _count_eqns(jaxpr) -> int:
    """Equations of a jaxpr and its sub-jaxprs, leaving out ``cond`` (the neighbour rebuild,
    the same code in both scenes)."""
    n = 0
    for eq in jaxpr.eqns:
        if eq.primitive.name == "cond":
            continue
        n += 1
        for p in eq.params.values():
            subs = p if isinstance(p, list | tuple) else [p]
            for sp in subs:
                if hasattr(sp, "jaxpr"):
                    n += _count_eqns(sp.jaxpr if hasattr(sp.jaxpr, "eqns") else sp.jaxpr.jaxpr)
                elif hasattr(sp, "eqns"):
                    n += _count_eqns(sp)
    return n


def test_unused_physics_compiles_away():
    """A normal-only scene traces to a smaller step than the full-physics scene of the same size."""
    pos, vel, side = _gas(n_side=3)
    sizes = {}
    for name, kw, mat in [
        ("normal", dict(shear=False, rotation=False), Material(normal=P_N)),
        ("full", dict(friction=True), Material(normal=P_N, shear=P_T, mu=0.5)),
    ]:
        scene = _scene(pos, (side,) * 3, (True,) * 3, capacity=12, skin=0.2 * R, **kw)
        sim = make_simulation(scene)
        s0 = sim.init(pos, vel, mat)
        from dem_jax.simulate import prepare

        jaxpr = jax.make_jaxpr(sim.step)(prepare(scene, mat), s0)
        sizes[name] = _count_eqns(jaxpr.jaxpr)
        if name == "normal":
            assert s0.contacts.shear is None and s0.omega is None  # nothing allocated
    assert sizes["normal"] < 0.7 * sizes["full"], sizes


def test_background_damping_decays_a_free_particle_exponentially():
    """Drag -gamma m v, trapezoidal in time: v_n = v_0 ((1 - g dt/2) / (1 + g dt/2))^n, which
    is e^(-gamma t) to O((gamma dt)^3) per step; without contacts nothing else acts."""
    pos = np.array([[0.005, 0.005, 0.005], [0.015, 0.015, 0.015]])
    vel = np.array([[0.1, -0.2, 0.05], [0.0, 0.0, 0.0]])
    gamma, dt = 50.0, 1e-4
    scene = _scene(
        pos,
        (0.02,) * 3,
        (True,) * 3,
        dt=dt,
        capacity=4,
        skin=0.1 * R,
        shear=False,
        rotation=False,
        damping=gamma,
    )
    mat = Material(normal=P_N)
    sim = make_simulation(scene)
    _, rec = _records(sim, mat, sim.init(pos, vel, mat), 400, 100, lambda m, s: {"v": s.vel[0]})
    n = np.arange(1, 5) * 100
    factor = ((1 - 0.5 * gamma * dt) / (1 + 0.5 * gamma * dt)) ** n
    np.testing.assert_allclose(np.asarray(rec["v"]), factor[:, None] * vel[0], rtol=1e-12)
    np.testing.assert_allclose(factor, np.exp(-gamma * dt * n), rtol=1e-4)


def test_gravity_free_fall_is_exact():
    """Velocity Verlet integrates a constant acceleration exactly: x = x0 + v0 t + g t^2 / 2."""
    pos = np.array([[0.005, 0.005, 0.015], [0.015, 0.015, 0.005]])
    vel = np.array([[0.01, 0.0, 0.02], [0.0, 0.0, 0.0]])
    g = (0.0, 0.0, -9.81)
    scene = _scene(
        pos,
        (0.02, 0.02, 0.04),
        (True, True, False),
        dt=1e-4,
        capacity=4,
        skin=0.1 * R,
        shear=False,
        rotation=False,
        gravity=g,
    )
    mat = Material(normal=P_N)
    sim = make_simulation(scene)
    _, rec = _records(sim, mat, sim.init(pos, vel, mat), 100, 50, lambda m, s: {"x": s.pos})
    t = np.array([50, 100])[:, None, None] * 1e-4
    expect = pos[None] + vel[None] * t + 0.5 * np.asarray(g)[None, None] * t**2
    np.testing.assert_allclose(np.asarray(rec["x"]), expect, rtol=0, atol=1e-15)
