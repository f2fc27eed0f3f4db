"""The quasi-static creep integrator (dem_jax/quasistatic.py, docs/quasistatic.md)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dem_jax import creep, quasistatic, rollout, scenes
from dem_jax.config import ConfigError
from dem_jax.rollout import make_rollout
from dem_jax.scenes import creep_test as ctm
from dem_jax.simulate import Material, Scene, make_simulation, prepare
from dem_jax.walls import PlaneWall

QS = ["time.integrator=quasistatic"]


def lattice(overrides):
    return scenes.build(scenes.load_config("configs/lattice_creep.toml", QS + overrides))


def run_creep(setup):
    sysf, rec, _ = rollout.run(
        setup.sim, setup.material, setup.system, setup.steps, setup.record_every, setup.measure
    )
    return sysf, setup.post(rec)["creep"]


@pytest.mark.parametrize("scheme", ["trapezoid", "exponential"])
def test_lattice_follows_closed_form_at_25x_the_explicit_step(scheme):
    # configs/lattice_creep.toml steps explicitly at 2e-5 s; 5e-4 s is 25x that, 300 steps.
    # No inertia: the curve follows the closed form (Boltzmann superposition of the contact
    # compliance) from the end of the ramp on, to the schemes' accuracy (dt / tau_min = 0.05:
    # trapezoid ~ (dt/tau)^2 / 12 = 2e-4 of the fast unit's share, measured 4e-5).
    setup = lattice([f"contact.scheme={scheme}", "time.dt=5e-4", "time.duration=0.15"])
    assert setup.steps <= 1000
    _, c = run_creep(setup)
    after = c["time"] >= setup.cfg["load"]["ramp"]
    rel = np.abs(c["compliance"] / c["analytic_compliance"] - 1.0)[after]
    assert rel.max() < 1e-3, rel.max()
    assert np.all(c["residual"] <= setup.cfg["time"]["tolerance"])
    assert np.all(c["solver_iterations"] > 0)


def test_two_spheres_under_a_held_load_follow_the_contact_compliance():
    # Two discs between the plates (2D, two such columns side by side, a periodic cell needs
    # two): three identical contacts in series (wall law = particle law), each carrying the
    # column force F from the first step on (no ramp). The trapezoid
    # step inverted for a force history is creep.displacement_history: the equilibrium solve
    # must reproduce it to the solver tolerance (1e-10 of the load: rtol 1e-7 leaves room for
    # the residual's spread over the three contacts); and that history converges to F J(t) with the
    # load applied over the first step (J(t - dt/2) up to O(dt^2)).
    dt = 1e-3
    setup = lattice(
        ["scene.dim=2", "lattice.counts=[2, 2]", "lattice.gap=0.2", "neighbors.capacity=2"]
        + ["load.ramp=0", f"time.dt={dt}", "time.duration=0.2", "time.record_every=1"]
        + ["time.tolerance=1e-10"]
    )
    _, c = run_creep(setup)
    r = setup.cfg["particles"]["radius"]
    height = 4.0 * r
    area = 2.0 * r * (1.0 + setup.cfg["lattice"]["gap"]) * 2.0 * r  # spacing x disc thickness
    force = setup.cfg["load"]["stress"] * area
    per_contact = c["strain"] * height / 3.0  # m
    f_hist = np.full(len(per_contact) + 1, force)
    f_hist[0] = 0.0
    u = np.asarray(creep.displacement_history(setup.material.normal, f_hist, dt, "trapezoid"))
    np.testing.assert_allclose(per_contact, u[1:], rtol=1e-7)
    t = c["time"]
    j_shift = np.asarray(creep.compliance(setup.material.normal, t - dt / 2))
    late = t >= 0.02
    # second order: (dt / tau_fast)^2 = 1e-2 of the fast unit (1/3 of J early on), decaying
    assert np.max(np.abs(per_contact / force / j_shift - 1.0)[late]) < 2e-3


def test_unconverged_step_raises_the_documented_error():
    setup = lattice(["time.dt=5e-4", "time.steps=10", "time.max_newton=1", "time.max_krylov=2"])
    with pytest.raises(quasistatic.ConvergenceError, match=r"step 0 \(t = 0.0005 s\).*residual"):
        run_creep(setup)


def test_pin_machine_refuses_the_quasistatic_integrator():
    cfg = scenes.load_config("configs/pin_machine.toml", QS)
    with pytest.raises(ConfigError, match="time.integrator"):
        scenes.build(cfg)


def test_geometric_time_grid():
    assert quasistatic.steps_to_cover(1.0, 0.1, 1.0) == 10
    n = quasistatic.steps_to_cover(3.0, 1e-3, 1.1, 0.1)
    t = quasistatic.time_grid(1e-3, 1.1, 0.1, n)
    assert t[-1] >= 3.0 > t[-2]
    assert np.isclose(np.diff(t).max(), 0.1)


# --------------------------------------------------------------------------- tiny 2D scenes

R = 1e-3
LAW = creep.CreepParams(1e3, 1e3, [2e3, 5e3], [20.0, 500.0])
SHEAR = creep.CreepParams(5e2, 5e2, [1e3, 2.5e3], [10.0, 250.0])
G = (0.0, -981.0)  # 100 g: a weight of 6e-3 N on a 1 mm disc (overlap ~6e-6 m)


def disc_scene(walls, friction=False, rotation=False, dt=1e-3):
    mass = np.array([1000.0 * np.pi * R**2 * 2 * R])
    return Scene(
        dim=2,
        box=(20 * R, 20 * R),
        periodic=(False, False),
        radius=np.array([R]),
        mass=mass,
        inertia=0.5 * mass * R**2,
        dt=dt,
        scheme="exponential",
        rotation=rotation,
        shear=True,
        wall_friction=friction,
        gravity=G,
        walls=walls,
        capacity=1,
        skin=0.1 * R,
        neighbor_method="all_pairs",
        integrator="quasistatic",
        tolerance=1e-9,
    )


def material(mu=None):
    return Material(normal=LAW, shear=SHEAR, wall_normal=LAW, wall_shear=SHEAR, wall_mu=mu)


def one_step(scene, mat, pos, wall_delta=None):
    sim = make_simulation(scene)
    sys0 = sim.init(jnp.asarray(pos), jnp.zeros((1, 2)), mat)
    if wall_delta is not None:  # contacts at rest at this overlap (no stored force)
        sys0 = sys0._replace(wall_contacts=sys0.wall_contacts._replace(delta=wall_delta))
    sys1 = jax.jit(sim.step)(prepare(scene, mat), sys0)
    quasistatic.check(sys1)
    return sys0, sys1


def test_a_contact_opens_in_a_step_and_the_force_balance_holds():
    # A disc on a floor, pressed at rest (force-free reference overlap 2e-6 m) by a lid that
    # lifts by 5e-6 m in the step: the lid contact opens (state dropped), the disc's weight
    # goes to the floor contact, which forms in the same step (it starts touching).
    ov = 2e-6
    floor = PlaneWall(normal=(0.0, 1.0), origin=(0.0, 0.0))
    lid = PlaneWall(normal=(0.0, -1.0), origin=(0.0, 2 * R - ov), velocity=(0.0, 5e-3))
    scene = disc_scene((floor, lid))
    _, s1 = one_step(scene, material(), [[5 * R, R]], jnp.asarray([[0.0], [ov]]))
    weight = scene.mass[0] * 981.0
    assert float(s1.wall_contacts.delta[1, 0]) == 0.0  # the lid contact is gone
    assert float(s1.wall_contacts.normal.f[1, 0]) == 0.0
    # the floor carries the weight: net force on the disc zero to the tolerance
    np.testing.assert_allclose(np.asarray(s1.wall_force)[0], [0.0, -weight], atol=1e-9 * weight)
    assert float(s1.solver.residual) <= 1e-9


def test_a_contact_slides_in_a_step_and_the_force_balance_holds():
    # A disc on a floor under its weight is pushed sideways by a wall moving 1e-5 m in the step
    # (without spin, so it cannot roll): the floor contact reaches the Coulomb cap and slides;
    # the pushing wall carries mu times the floor's normal force.
    mu = 0.3
    floor = PlaneWall(normal=(0.0, 1.0), origin=(0.0, 0.0))
    pusher = PlaneWall(normal=(1.0, 0.0), origin=(4 * R, 0.0), velocity=(1e-2, 0.0))
    scene = disc_scene((floor, pusher), friction=True)
    _, s1 = one_step(scene, material(mu), [[5 * R, R]], jnp.asarray([[0.0], [0.0]]))
    wf = np.asarray(s1.wall_force)
    weight = scene.mass[0] * 981.0
    f_n = float(s1.wall_contacts.normal.f[0, 0])
    f_t = np.asarray(s1.wall_contacts.shear.f[:, 0, 0])
    assert np.isclose(np.linalg.norm(f_t), mu * f_n, rtol=1e-9)  # sliding at the cap
    np.testing.assert_allclose(wf.sum(0), [0.0, -weight], atol=1e-9 * weight)  # balance
    assert float(s1.solver.residual) <= 1e-9
    assert float(s1.pos[0, 0] - 5 * R) > 5e-6  # it moved with the pusher


def test_a_contact_in_tension_that_its_own_shear_force_opens_converges():
    # The 1000-sphere stall in miniature (docs/quasistatic.md). A disc on a floor sinks under its
    # weight W in the step and slides along an inclined wall C (45 degrees, above and right of
    # it) whose contact is in tension (previous overlap far above the current one: element
    # normal force < 0, applied 0), so C acts by its shear spring alone. The disc's motion
    # along the normal of C is linear in the forces: open (no C) it would end with C's overlap
    # d0 - a, closed (C's shear spring acting) d0 - b with b > a (the spring pushes the disc
    # away from C). With d0 between a and b neither state is an equilibrium when C's shear
    # force jumps to zero at opening: at 0edcc23 Newton cycles and the step fails
    # (ConvergenceError). With the shear force faded over overlaps below FADE r, the
    # equilibrium sits at the opening, inside the band, and the force balance holds.
    dt = 1e-3
    kn = float(creep.step_stiffness(creep.coefficients(LAW, dt, "exponential")))
    kt = float(creep.step_stiffness(creep.coefficients(SHEAR, dt, "exponential")))
    h = np.sqrt(0.5)
    n_c, t_c = np.array([-h, -h]), np.array([h, -h])  # C's normal into the domain, tangent
    weight = 1000.0 * np.pi * R**2 * 2 * R * 981.0
    k_open = np.diag([kt, kn])  # the floor's shear and normal springs
    a, b = (
        -n_c @ np.linalg.solve(k, [0.0, -weight])
        for k in (k_open, k_open + kt * np.outer(t_c, t_c))
    )
    assert b < a < 0  # both states open C; closed further (b - a = -6.4e-7 m)
    d0 = -0.5 * (a + b)
    p0 = np.array([5 * R, R])
    floor = PlaneWall(normal=(0.0, 1.0), origin=(0.0, 0.0))
    wall_c = PlaneWall(normal=tuple(n_c), origin=tuple(p0 - (R - d0) * n_c))
    scene = disc_scene((floor, wall_c))
    _, s1 = one_step(scene, material(), [p0], jnp.asarray([[0.0], [d0 + 1e-5]]))
    assert float(s1.solver.residual) <= 1e-9
    assert 0.0 < float(s1.wall_contacts.delta[1, 0]) <= quasistatic.FADE * R
    wf = np.asarray(s1.wall_force)
    assert abs(wf[1] @ n_c) <= 1e-12 * weight  # C in tension: no normal force
    assert np.linalg.norm(wf[1]) > 0.05 * weight  # ... but a partly faded shear force
    np.testing.assert_allclose(wf.sum(0), [0.0, -weight], atol=1e-9 * weight)


def test_a_rattler_gives_a_finite_converged_solve_and_the_regularisation_moves_nothing(
    monkeypatch,
):
    # A disc between a floor and a load-controlled lid, and a smaller disc in the gap with no
    # contact (a rattler: a zero row of the tangent). The solve is finite and converged, the
    # rattler stays put, and the loaded disc's equilibrium does not depend on the operator
    # regularisation (it enters the Newton operator, not the residual).
    load = 6e-3  # N
    floor = PlaneWall(normal=(0.0, 1.0), origin=(0.0, 0.0))
    lid = PlaneWall(
        normal=(0.0, -1.0), origin=(0.0, 2 * R), controlled=(False, True), load=(0.0, -load)
    )
    radius = np.array([R, 0.5 * R])
    mass = 1000.0 * np.pi * radius**2 * 2 * R

    def solve(reg):
        monkeypatch.setattr(quasistatic, "REG", reg)
        scene = disc_scene((floor, lid)).replace(
            radius=radius, mass=mass, inertia=0.5 * mass * radius**2, gravity=None
        )
        return one_step(scene, material(), [[5 * R, R], [12 * R, R]])[1]

    a, b = solve(1e-9), solve(1e-2)
    for s in (a, b):
        assert np.all(np.isfinite(np.asarray(s.pos)))
        assert int(s.solver.failure) == 0 and float(s.solver.residual) <= 1e-9
        np.testing.assert_array_equal(np.asarray(s.pos[1]), [12 * R, R])
    k = 1.0 / float(creep.compliance(LAW, 0.0))
    # both converge to one equilibrium: positions agree to the tolerance's displacement scale
    # (1e-9 load / k), while the regularisation alone would shift it by reg / k ~ 1e-2
    assert abs(float(a.walls.origin[1, 1] - b.walls.origin[1, 1])) < 10 * 1e-9 * load / k
    np.testing.assert_allclose(np.asarray(a.wall_force)[1, 1], load, rtol=1e-8)


# --------------------------------------------------------------------------- gradients


def test_gradients_reverse_and_forward_match_central_differences():
    # d(final compliance)/d(normal parameters) of a 2D column of 3 discs, 20 quasi-static
    # steps: reverse mode (one adjoint solve per step) and forward mode (jacfwd, what the LM
    # fit uses) against central differences of relative step 1e-4 (the response is smooth:
    # no contact changes status). Solved to 1e-12 of the load: at the default 1e-6 the
    # solutions' own error (~1e-6 relative, not smooth in theta) spoils the differences.
    setup = lattice(
        ["scene.dim=2", "lattice.counts=[2, 3]", "lattice.gap=0.2", "time.dt=2e-3"]
        + ["time.steps=20", "time.tolerance=1e-12"]
        + ["time.record_every=20", "neighbors.capacity=2"]
    )
    roll = make_rollout(setup.sim, setup.measure, 20, 1)
    base = setup.material
    theta0 = jnp.asarray([1e3, 1e3, 2e3, 5e3, 20.0, 500.0])

    def loss(theta):
        law = creep.CreepParams(theta[0], theta[1], theta[2:4], theta[4:6])
        _, rec = roll(base._replace(normal=law, wall_normal=law), setup.system)
        return setup.compliance(rec)[-1] * 1e3  # 1/kPa, order 1

    vg = jax.jit(jax.value_and_grad(loss))  # its values are the differences' (one compile)
    g_rev = np.asarray(vg(theta0)[1])
    g_fwd = np.asarray(jax.jit(jax.jacfwd(loss))(theta0))
    g_fd = []
    for i in range(6):
        h = 1e-4 * float(theta0[i])
        e = jnp.zeros(6).at[i].set(h)
        g_fd.append((float(vg(theta0 + e)[0]) - float(vg(theta0 - e)[0])) / (2 * h))
    g_fd = np.asarray(g_fd)
    scale = np.abs(g_fd)
    np.testing.assert_allclose(g_rev, g_fd, rtol=1e-5, atol=1e-5 * scale.max() * 1e-3)
    np.testing.assert_allclose(g_fwd, g_rev, rtol=1e-8)


def test_geometric_time_grid_follows_the_closed_form():
    # dt = 5e-4 s growing by 5 % per step to 0.02 s: 1 s of creep in 107 steps. The fast
    # Kelvin unit (tau 0.01 s) has relaxed (e^-5) before the steps pass tau/5 = 2e-3 s (at
    # t ~ 0.04 s), the accuracy rule of docs/quasistatic.md; measured 2.9e-4 after the ramp.
    setup = lattice(
        ["contact.scheme=exponential", "time.dt=5e-4", "time.dt_growth=1.05"]
        + ["time.dt_max=0.02", "time.duration=1.0", "time.record_every=1"]
    )
    assert setup.steps == quasistatic.steps_to_cover(1.0, 5e-4, 1.05, 0.02) == 107
    _, c = run_creep(setup)
    t = c["time"]
    np.testing.assert_allclose(t, quasistatic.time_grid(5e-4, 1.05, 0.02, setup.steps))
    after = t >= setup.cfg["load"]["ramp"]
    assert np.max(np.abs(c["compliance"] / c["analytic_compliance"] - 1.0)[after]) < 1e-3


@pytest.mark.parametrize(
    "mode", ["compression", pytest.param("shear", marks=pytest.mark.slow)]
)  # fmt: skip
def test_creep_test_follows_the_correspondence_principle(mode):
    # The 60-disc 2D creep test without spin (spin needs time.inertia:
    # docs/quasistatic.md), quasi-statically at 1 ms (125x the shipped explicit step). Every
    # contact has the same law shape, so J_creep(t) / J_elastic = k_M U(t) (linear
    # viscoelastic correspondence, U the one-contact response to the ramp), as the explicit
    # test (tests/test_creep_test.py) checks to 1 % in compression and 5 % in shear.
    from tests.test_creep_test import _load_integral, elastic_material

    ramp = 0.02
    cfg = scenes.load_config(
        "configs/creep_test.toml",
        QS
        + ["scene.dim=2", f"load.mode={mode}", "packing.n_particles=60", "load.stress=25"]
        + ["contact.rotation=false", "time.dt=1e-3", "time.duration=0.05", f"load.ramp={ramp}"]
        + ["time.record_every=1"],
    )
    setup = scenes.build(cfg)
    run = ctm.make_runner(setup)
    m = setup.material
    c, e = run(), run(elastic_material(m))
    assert np.max(c["residual"]) <= cfg["time"]["tolerance"]
    t = c["time"]
    late = t > 0.04
    predicted = float(m.normal.k_maxwell) * _load_integral(m.normal, t[late], ramp)
    ratio = c["compliance"][late] / e["compliance"][late].mean()
    np.testing.assert_allclose(ratio, predicted, rtol=0.01 if mode == "compression" else 0.05)


def test_inertia_option_is_backward_euler():
    # time.inertia: a free disc under gravity has no static equilibrium (the solve fails) but a
    # backward-Euler one: from rest, m (v' - 0) / dt = m g, so v' = g dt and dx = g dt^2.
    dt = 1e-4  # dx = 1e-5 m, inside the skin
    scene = disc_scene(()).replace(qs_inertia=True, dt=dt)
    _, s1 = one_step(scene, material(), [[5 * R, 5 * R]])
    np.testing.assert_allclose(np.asarray(s1.vel[0]), np.asarray(G) * dt, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(s1.pos[0]), [5 * R, 5 * R + G[1] * dt**2], rtol=1e-12)
    with pytest.raises(quasistatic.ConvergenceError):
        one_step(scene.replace(qs_inertia=False), material(), [[5 * R, 5 * R]])


def test_lattice_creep_then_recovery_follows_the_superposed_closed_form():
    """Issue 16 with the quasi-static integrator: creep to 0.1 s, unloading to a 1 % holding
    stress (a platen cannot pull), piecewise-linear segments; no inertia, so the strain follows
    the closed form by Boltzmann superposition (creep.history_response) within 1e-3 on the
    hold and in the recovery, right from the end of each ramp (measured 6e-6 and 2e-5; the
    explicit run needs 2 ramps and 1 %: tests/test_load.py)."""
    hold = 5.0
    history = "load.history=[[0.0, 0.0], [0.02, 500.0], [0.1, 500.0], [0.12, 5.0]]"
    sets = ["scene.dim=2", "lattice.counts=[3, 8]", "contact.scheme=exponential"]
    sets += [history, "time.dt=5e-4", "time.duration=0.2", "time.record_every=4"]
    from dem_jax.config import apply_overrides, load_toml

    base = load_toml("configs/lattice_creep.toml")
    base["load"] = {}
    setup = scenes.build(scenes.resolve_config(apply_overrides(base, QS + sets)))
    _, c = run_creep(setup)
    t, e, a = c["time"], c["strain"], c["analytic_strain"]
    for w in ((t >= 0.02) & (t <= 0.1), t >= 0.12):
        assert w.sum() > 20
        err = np.max(np.abs(e[w] / a[w] - 1.0))
        assert err < 1e-3, err
    assert e[-1] < 0.2 * np.max(e)  # it recovers
    np.testing.assert_allclose(c["stress"][t >= 0.12], hold, rtol=1e-12)


def test_line_search_stops_at_the_energy_minimum_across_a_contact_that_forms():
    # A body pushed by F towards a contact a gap g away, the contact not yet in the tangent
    # (the Newton operator is the regularisation alone, so dz = F / reg overshoots by 1e4):
    # R(z) = F - k max(z - g, 0) is -dE/dz of a convex C1 energy. The search (capped at
    # max_move) lands at the minimum z* = g + F / k to its slope tolerance, where a search on
    # |R| (the old rule) took 2^-8 of the capped step, stopping short of the contact.
    f, k, g = 1.0, 1e3, 1e-4
    res = lambda z: f - k * jnp.maximum(z - g, 0.0)  # noqa: E731
    z0 = jnp.zeros(1)
    dz = res(z0) / (1e-4 * k)
    step = quasistatic.line_search(res, z0, dz, res(z0), max_move=1e-2)
    z_star = g + f / k
    assert abs(float(step[0]) - z_star) <= quasistatic.SLOPE * f / k
    assert abs(float(res(z0 + step)[0])) <= quasistatic.SLOPE * f


def test_line_search_backtracks_on_the_residual_where_dz_is_not_a_descent_direction():
    # E = (z1^2 + 100 z2^2) / 2, R = -grad E; at z = (1, 0.01), R = (-1, -1). dz = (1, -0.02)
    # climbs E (phi'(0) = -R . dz = 0.98 >= 0: an inexact solve of a non-symmetric tangent), so
    # the search halves alpha until |R| drops by the Armijo margin: |R| = 2.24, 1.50, 1.35 at
    # alpha = 1, 1/2, 1/4 against |R(z)| = 1.414, so alpha = 1/4, and the residual it hands
    # back is R at that point
    res = lambda z: -jnp.asarray([1.0, 100.0]) * z  # noqa: E731
    z0, dz = jnp.asarray([1.0, 0.01]), jnp.asarray([1.0, -0.02])
    step, r = quasistatic.search(res, z0, dz, res(z0))
    np.testing.assert_allclose(np.asarray(step), 0.25 * np.asarray(dz), rtol=1e-15)
    np.testing.assert_allclose(np.asarray(r), np.asarray(res(z0 + step)), rtol=1e-15)


def test_bicgstab_solves_a_nonsymmetric_system_to_its_tolerance():
    # a well-conditioned nonsymmetric 40 x 40 system (eigenvalues 1-10, a strict upper part):
    # the Jacobi-preconditioned solve stops at |b - A x| <= 1e-10 |b| (the recursive residual
    # it reports is the true one to 1e-3 of that) in fewer than n iterations
    rng = np.random.default_rng(1)
    n = 40
    a = np.diag(np.linspace(1.0, 10.0, n)) + 0.3 * np.triu(rng.normal(size=(n, n)), 1)
    a, b = jnp.asarray(a), jnp.asarray(rng.normal(size=n))
    bn = float(jnp.linalg.norm(b))
    x, k, r = quasistatic.bicgstab(lambda v: a @ v, b, 1.0 / jnp.diag(a), 1e-10 * bn, 200)
    true = float(jnp.linalg.norm(b - a @ x))
    assert true <= 1.001e-10 * bn and 0 < int(k) < n
    assert true == pytest.approx(float(r), abs=1e-13 * bn)


@pytest.mark.slow
def test_compression_creep_with_spin_converges_through_the_load_ramp():
    # 40 spheres, compression, spin and time.inertia (rolling particles have no static
    # equilibrium: docs/quasistatic.md), 1 ms steps through the first 20 ms of the 0.05 s
    # ramp: contacts form, open and go into tension. At a7c9b36 (residual-norm line search,
    # the whole step's shear increment on a contact that forms in it, springs of the contacts
    # about to form in the Newton operator) Newton stalls at step 16 (7e-4 of the load after
    # 20 systems); now every step converges to the tolerance.
    cfg = scenes.load_config(
        "configs/creep_test.toml",
        QS
        + ["load.mode=compression", "packing.n_particles=40", "contact.rotation=true"]
        + ["time.inertia=true", "time.dt=1e-3", "time.duration=0.02", "time.record_every=1"],
    )
    setup = scenes.build(cfg)
    _, c = run_creep(setup)
    assert np.all(c["residual"] <= cfg["time"]["tolerance"])
    assert np.mean(c["newton_iterations"]) < 4


# the explicit PEG 1500 DEM fit's law (docs/fitting.md), shear = 0.5 x normal
PEG_LAW = [
    "contact.normal.k_maxwell=229.0",
    "contact.normal.c_maxwell=9.5e5",
    "contact.normal.k_kelvin=[153.0, 280.0]",
    "contact.normal.c_kelvin=[6.7e4, 1.6e4]",
    "contact.shear.k_maxwell=114.5",
    "contact.shear.c_maxwell=4.75e5",
    "contact.shear.k_kelvin=[76.5, 140.0]",
    "contact.shear.c_kelvin=[3.35e4, 8.0e3]",
]


@pytest.mark.slow
def test_forward_derivative_of_a_spinning_packing_at_large_dt_matches_central_differences():
    # 30 spheres, compression, the PEG 1500 fit's law, spin with time.inertia at steps of 20 s:
    # m / dt^2 ~ 1e-8 N/m against ~200 N/m contacts, so the rolling modes are nearly free (as in
    # the PEG fit's scene at its 60 s steps: docs/quasistatic.md). With the derivative-solve
    # rule for shear scenes (tolerance 1e-2 x time.tolerance, regularisation 100 x
    # time.tolerance, best iterate) d J(t_end) / d log k_maxwell agrees with central
    # differences of the same runs (step 1e-3, solutions to 1e-9 of the load). Not a
    # reproduction of the failure that rule fixes: at 30 spheres and 4 steps the old 1e-12 /
    # 1e-12 settings pass too (checked); the failure needed the 120-sphere PEG scene over
    # 129 steps (minutes per Jacobian). One compiled program (value and tangent by jax.jvp)
    # serves both.
    cfg = scenes.load_config(
        "configs/creep_test.toml",
        QS
        + ["load.mode=compression", "packing.n_particles=30", "contact.rotation=true"]
        + ["time.inertia=true", "time.dt=20.0", "time.duration=80.0", "time.record_every=4"]
        + ["load.ramp=20.0", "contact.scheme=exponential", "time.tolerance=1e-9"]
        + PEG_LAW,
    )
    setup = scenes.build(cfg)
    roll = make_rollout(setup.sim, setup.measure, setup.record_every, 1)
    base = setup.material

    def j_end(log_k):
        s = jnp.exp(log_k)

        def stiffer(p):
            return creep.CreepParams(p.k_maxwell * s, p.c_maxwell, p.k_kelvin, p.c_kelvin)

        law, shear = stiffer(base.normal), stiffer(base.shear)
        wall_n = law if base.wall_normal is not None else None  # else: the particle laws
        wall_s = shear if base.wall_shear is not None else None
        mat = base._replace(normal=law, shear=shear, wall_normal=wall_n, wall_shear=wall_s)
        _, rec = roll(mat, setup.system)
        return setup.compliance(rec)[-1] * 1e3  # 1/kPa, order 1

    both = jax.jit(lambda x: jax.jvp(j_end, (x,), (jnp.ones_like(x),)))
    h = 1e-3
    _, g = both(jnp.asarray(0.0))
    g_fd = (float(both(jnp.asarray(h))[0]) - float(both(jnp.asarray(-h))[0])) / (2 * h)
    assert np.isfinite(float(g)) and float(g) < 0  # a stiffer Maxwell spring: less compliance
    assert float(g) == pytest.approx(g_fd, rel=1e-3)


def test_bicgstab_best_iterate_is_the_smallest_residual_it_saw():
    # a nonsymmetric 60 x 60 system with three near-null eigenvalues (1e-12 of the largest):
    # BiCGStab cannot reach 1e-14 of |b| in 300 iterations; with best=True it returns the
    # iterate of smallest recursive residual, which is <= |b| and <= the last iterate's, and
    # the reported norm is that iterate's true residual to 1e-6 relative (measured: best
    # 8.55e-3 |b|, last 8.96e-3 |b|, recursive and true residual equal to 2e-9 relative)
    rng = np.random.default_rng(0)
    n = 60
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    ev = np.geomspace(1.0, 1e4, n)
    ev[:3] = 1e-8
    a = q @ np.diag(ev) @ q.T + 0.05 * np.triu(rng.normal(size=(n, n)), 1)
    a, b = jnp.asarray(a), jnp.asarray(rng.normal(size=n))
    bn = float(jnp.linalg.norm(b))
    args = (lambda v: a @ v, b, jnp.ones(n), 1e-14 * bn, 300)
    x_last, k_last, r_last = quasistatic.bicgstab(*args)
    x_best, k_best, r_best = quasistatic.bicgstab(*args, best=True)
    assert int(k_best) == int(k_last) == 300
    assert float(r_best) <= min(float(r_last), bn)
    true_best = float(jnp.linalg.norm(b - a @ x_best))
    assert true_best == pytest.approx(float(r_best), rel=1e-6, abs=1e-10 * bn)
