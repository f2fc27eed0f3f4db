"""Curved rigid walls (cylinders, pins) with a prescribed rotation: rigid motion, the creep law
on a pin contact, the torque on the walls, containment in a barrel."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dem_jax import creep
from dem_jax import walls as wl
from dem_jax.rollout import make_rollout
from dem_jax.simulate import Material, Scene, check_dt, make_simulation

R, RHO = 1e-3, 1000.0
P_N = creep.CreepParams(k_maxwell=1e3, c_maxwell=1e3, k_kelvin=[2e3, 5e3], c_kelvin=[20.0, 500.0])
P_T = creep.CreepParams(k_maxwell=5e2, c_maxwell=5e2, k_kelvin=[1e3, 2.5e3], c_kelvin=[10.0, 250.0])
L = 0.03  # box side, m; the machine's axis is at its middle


def _scene(pos, walls, dim, periodic=None, **kw):
    p = len(pos)
    r = np.full(p, R)
    m = RHO * 4 / 3 * np.pi * r**3
    kw.setdefault("dt", 1e-5)
    kw.setdefault("capacity", 4)
    kw.setdefault("skin", 0.2 * R)
    periodic = (False,) * dim if periodic is None else periodic
    return Scene(
        dim=dim,
        box=(L,) * dim,
        periodic=periodic,
        radius=r,
        mass=m,
        inertia=0.4 * m * r**2,
        walls=tuple(walls),
        **kw,
    )


def _rollout(sim, mat, sys, steps, every, measure):
    return jax.jit(make_rollout(sim, measure, every, steps // every))(mat, sys)


def _c(dim):
    return (L / 2,) * dim


def _rot(p, c, angle):
    """Rotate points p (..., dim) about e_z through c by angle (...)."""
    x, y = p[..., 0] - c[0], p[..., 1] - c[1]
    co, si = np.cos(angle), np.sin(angle)
    out = np.array(p, float)
    out[..., 0] = c[0] + co * x - si * y
    out[..., 1] = c[1] + si * x + co * y
    return out


@pytest.mark.parametrize("dim", [2, 3])
def test_pins_and_shaft_move_rigidly_as_prescribed(dim):
    c = np.asarray(_c(dim))
    om = 37.0
    zc = c[2:]  # pins at the middle height in 3D

    def pt(x, y):
        return tuple(np.concatenate([[c[0] + x, c[1] + y], zc]))

    if dim == 3:
        rotating = wl.Pin(a=pt(3e-3, 0), b=pt(8e-3, 0), radius=0.5e-3, omega=om, center=tuple(c))
        fixed = wl.Pin(a=pt(0, 12e-3), b=pt(0, 9e-3), radius=0.5e-3, center=tuple(c))
    else:
        rotating = wl.Pin(a=pt(5e-3, 1e-3), radius=0.5e-3, omega=om, center=tuple(c))
        fixed = wl.Pin(a=pt(0, 11e-3), radius=0.5e-3, center=tuple(c))
    shaft = wl.Cylinder(radius=2e-3, center=tuple(c), inside=False, omega=om)
    barrel = wl.Cylinder(radius=14e-3, center=tuple(c))
    walls = (shaft, rotating, fixed, barrel)
    pos = np.asarray([pt(-7e-3, -6e-3)])  # one particle that touches nothing
    scene = _scene(pos, walls, dim, rotation=False, shear=False)
    mat = Material(normal=P_N, wall_normal=P_N)
    sim = make_simulation(scene)
    sys0 = sim.init(pos, np.zeros_like(pos), mat)

    def measure(m, s):
        a1, b1 = wl.pin_segment(rotating, s.walls, 1)
        a2, b2 = wl.pin_segment(fixed, s.walls, 2)
        return {"a1": a1, "b1": b1, "a2": a2, "b2": b2, "angle": s.walls.angle, "t": s.time}

    _, rec = _rollout(sim, mat, sys0, 400, 20, measure)
    t = np.asarray(rec["t"])
    theta = om * t
    for end, p0 in (("a1", rotating.a), ("b1", rotating.b or rotating.a)):
        want = _rot(np.broadcast_to(np.asarray(p0), (len(t), dim)), c, theta)
        np.testing.assert_allclose(np.asarray(rec[end]), want, rtol=0, atol=1e-15)
    for end, p0 in (("a2", fixed.a), ("b2", fixed.b or fixed.a)):
        np.testing.assert_array_equal(np.asarray(rec[end]), np.broadcast_to(p0, (len(t), dim)))
    angle = np.asarray(rec["angle"])
    np.testing.assert_allclose(
        angle[:, [0, 1]], np.mod(theta, 2 * np.pi)[:, None] * [1, 1], atol=1e-13
    )
    np.testing.assert_array_equal(angle[:, [2, 3]], 0.0)
    assert theta[-1] > 0.1  # it did turn

    # the shaft's surface moves at omega e_z x r; its normal is radial; the fixed barrel is still
    rng = np.random.default_rng(1)
    probe = c + np.concatenate([rng.uniform(-5e-3, 5e-3, (6, 2)), np.zeros((6, dim - 2))], 1)
    rad = jnp.full(6, R)
    pair = (shaft, barrel)
    state = wl.init_walls(pair, jnp.float64)
    ov, n, v = (np.asarray(a) for a in wl.geometry(pair, state, jnp.asarray(probe.T), rad))
    rel = probe - c
    rho = np.hypot(rel[:, 0], rel[:, 1])
    np.testing.assert_allclose(ov[0], 2e-3 + R - rho, rtol=1e-12)
    np.testing.assert_allclose(ov[1], rho + R - 14e-3, rtol=1e-12)
    e = rel[:, :2] / rho[:, None]
    np.testing.assert_allclose(n[:2, 0].T, -e, atol=1e-15)
    np.testing.assert_allclose(n[:2, 1].T, e, atol=1e-15)
    lever = rho[:, None] - R + 0.5 * ov[0][:, None]  # contact point: middle of the overlap
    want_v = om * lever * np.stack([-e[:, 1], e[:, 0]], 1)
    np.testing.assert_allclose(v[:2, 0].T, want_v, rtol=1e-12, atol=1e-18)
    np.testing.assert_array_equal(v[:, 1], 0.0)
    if dim == 3:
        np.testing.assert_array_equal(n[2], 0.0)
        np.testing.assert_array_equal(v[2], 0.0)


@pytest.mark.parametrize(("dim", "scheme"), [(3, "trapezoid"), (2, "exponential")])
def test_particle_hit_by_a_pin_gets_the_creep_force(dim, scheme):
    """The overlap history of a particle struck by a turning pin, fed to force_history, gives the
    wall contact's normal force; the applied force is -max(f, 0) n."""
    c = np.asarray(_c(dim))
    om, r_p = 10.0, 5e-3  # pin speed at the particle ~0.05 m/s
    rho_pin, gap = 0.5e-3, 1e-6
    phi = np.arcsin((rho_pin + R + gap) / r_p)  # the pin along +x, the particle just ahead

    def pt(x, y):
        return tuple(np.concatenate([[c[0] + x, c[1] + y], c[2:]]))

    if dim == 3:
        pin = wl.Pin(a=pt(2e-3, 0), b=pt(8e-3, 0), radius=rho_pin, omega=om, center=tuple(c))
        pos = np.asarray([pt(r_p * np.cos(phi), r_p * np.sin(phi))])
    else:  # a disc at radius r_p, the particle ahead of it on the same circle
        pin = wl.Pin(a=pt(r_p, 0), radius=rho_pin, omega=om, center=tuple(c))
        chord = rho_pin + R + gap
        ang = 2 * np.arcsin(chord / (2 * r_p))
        pos = np.asarray([pt(r_p * np.cos(ang), r_p * np.sin(ang))])
    shaft = wl.Cylinder(radius=1.5e-3, center=tuple(c), inside=False, omega=om)
    walls = (shaft, pin)
    scene = _scene(pos, walls, dim, scheme=scheme, rotation=False, shear=False)
    mat = Material(normal=P_N, wall_normal=P_N)
    check_dt(scene, mat)
    sim = make_simulation(scene)
    sys0 = sim.init(pos, np.zeros_like(pos), mat)
    rad = jnp.asarray(scene.radius)

    def measure(m, s):
        _, n, _ = wl.geometry(walls, s.walls, s.pos.T, rad)
        return {
            "delta": s.wall_contacts.delta[:, 0],
            "f": s.wall_contacts.normal.f[1, 0],
            "n": n[:, 1, 0],
            "force": s.force[0],
        }

    _, rec = _rollout(sim, mat, sys0, 400, 1, measure)
    delta, f = np.asarray(rec["delta"]), np.asarray(rec["f"])
    np.testing.assert_array_equal(delta[:, 0], 0.0)  # never touches the shaft
    d = delta[:, 1]
    assert d.max() > 1e-6  # the pin struck it (v sqrt(m/k) ~ 3e-6 m)
    on = np.nonzero(d > 0)[0]
    first, last = on[0], on[-1]
    assert np.all(d[first : last + 1] > 0) and last < len(d) - 1  # one contact, then released
    u = np.concatenate([[0.0], d[first : last + 1]])
    ref = np.asarray(creep.force_history(P_N, u, scene.dt, scheme))[1:]
    np.testing.assert_allclose(f[first : last + 1], ref, rtol=1e-10, atol=1e-13)
    applied = -np.maximum(ref, 0)[:, None] * np.asarray(rec["n"])[first : last + 1]
    np.testing.assert_allclose(
        np.asarray(rec["force"])[first : last + 1], applied, rtol=1e-10, atol=1e-13
    )
    # released, it flies free
    assert np.all(np.asarray(rec["force"])[last + 1 :] == 0.0)


def _annulus(dim, n_part=4):
    """Particles squeezed between a turning shaft and a fixed barrel, and a pin on the shaft
    that sweeps the annulus."""
    c = np.asarray(_c(dim))
    rs, squeeze = 3e-3, 2e-5
    rb = rs + 2 * R - squeeze
    om = 20.0
    ang = 2 * np.pi * (np.arange(n_part) + 0.5) / n_part
    rm = rs + R - 0.5 * squeeze
    pos = np.stack([c[0] + rm * np.cos(ang), c[1] + rm * np.sin(ang)], 1)
    if dim == 3:
        pos = np.concatenate([pos, np.full((n_part, 1), c[2])], 1)
    behind = ang[0] - 2 * np.arcsin((1.4 * R + 1e-5) / (2 * rm))  # the pin just behind one
    pin_at = tuple(
        np.concatenate([[c[0] + rm * np.cos(behind), c[1] + rm * np.sin(behind)], c[2:]])
    )
    walls = (
        wl.Cylinder(radius=rs, center=tuple(c), inside=False, omega=om),
        wl.Cylinder(radius=rb, center=tuple(c)),
        wl.Pin(a=pin_at, radius=0.4 * R, omega=om, center=tuple(c)),
    )
    return c, rs, rb, om, pos, walls


@pytest.mark.parametrize("dim", [2, 3])
def test_wall_torque_balances_the_tangential_wall_forces(dim):
    c, rs, rb, om, pos, walls = _annulus(dim)
    scene = _scene(pos, walls, dim, rotation=True, shear=True, wall_friction=True)
    mat = Material(normal=P_N, shear=P_T, wall_normal=P_N, wall_shear=P_T, wall_mu=0.5)
    check_dt(scene, mat)
    sim = make_simulation(scene)
    sys0 = sim.init(pos, np.zeros_like(pos), mat)

    def measure(m, s):
        return {
            "pos": s.pos,
            "vel": s.vel,
            "force": s.force,
            "torque": s.torque if dim == 2 else s.torque[:, 2],
            "omega": s.omega if dim == 2 else s.omega[:, 2],
            "wall_torque": s.walls.torque,
            "power": wl.drive_power(walls, s.walls),
            "delta": s.wall_contacts.delta,
            "f_t": s.wall_contacts.shear.f,
        }

    _, rec = _rollout(sim, mat, sys0, 600, 1, measure)
    rec = jax.tree_util.tree_map(np.asarray, rec)
    init = jax.tree_util.tree_map(np.asarray, jax.jit(measure)(mat, sys0))
    rec = {k: np.concatenate([init[k][None], v]) for k, v in rec.items()}
    tw = rec["wall_torque"]  # (T, W)
    assert np.abs(tw[:, 0]).max() > 1e-6  # the shaft drags the particles
    assert np.abs(tw[:, 2]).max() > 1e-6  # the pin pushes one
    np.testing.assert_allclose(rec["power"], -tw * np.asarray([om, 0.0, om]))
    scale = np.abs(tw).max()

    # the reaction: the particles' torque about the axis (orbital + spin) is minus the walls'
    rel = rec["pos"] - c
    orbital = rel[..., 0] * rec["force"][..., 1] - rel[..., 1] * rec["force"][..., 0]
    on_particles = np.sum(orbital + rec["torque"], axis=-1)
    np.testing.assert_allclose(on_particles, -tw.sum(axis=1), rtol=0, atol=1e-9 * scale)

    # on the cylinders the normal force is radial: the torque is the lever at the contact point
    # (radius rs - delta/2 on the shaft, rb + delta/2 in the barrel) times the tangential force
    rho = np.hypot(rel[..., 0], rel[..., 1])
    e_theta = np.stack([-rel[..., 1], rel[..., 0]], -1) / rho[..., None]
    ft_theta = np.einsum("tdwp,tpd->twp", rec["f_t"][:, :2], e_theta)  # on the particles
    delta = rec["delta"]
    want = np.stack(
        [
            -np.sum((rs - 0.5 * delta[:, 0]) * ft_theta[:, 0], -1),
            -np.sum((rb + 0.5 * delta[:, 1]) * ft_theta[:, 1], -1),
        ],
        1,
    )
    np.testing.assert_allclose(tw[:, :2], want, rtol=0, atol=1e-9 * scale)

    # and it is the torque that changes the particles' angular momentum about the axis
    # (velocity Verlet: L^{n+1} - L^n = dt/2 (G^n + G^{n+1}), G the torque on the particles)
    m, inertia = scene.mass, scene.inertia
    ang = np.sum(m * (rel[..., 0] * rec["vel"][..., 1] - rel[..., 1] * rec["vel"][..., 0]), -1)
    ang = ang + np.sum(inertia * rec["omega"], -1)
    dl = np.diff(ang)
    want_dl = -0.5 * scene.dt * (tw.sum(1)[1:] + tw.sum(1)[:-1])
    np.testing.assert_allclose(dl, want_dl, rtol=0, atol=1e-9 * scene.dt * scale)
    assert np.abs(ang).max() > 0  # they are set turning


@pytest.mark.parametrize("dim", [2, 3])
def test_a_fast_particle_cannot_leave_the_barrel(dim):
    c = np.asarray(_c(dim))
    rb = 5e-3
    walls = (wl.Cylinder(radius=rb, center=tuple(c), omega=-30.0),)
    speed = 1.5
    direction = np.asarray([0.8, 0.6, 0.3][:dim])
    vel = (speed * direction / np.linalg.norm(direction))[None]
    pos = np.asarray([c + np.concatenate([[1e-3, -2e-3], np.zeros(dim - 2)])])
    periodic = (False,) * 2 + (True,) * (dim - 2)  # the barrel is open along its axis
    scene = _scene(
        pos, walls, dim, periodic=periodic, rotation=True, shear=True, wall_friction=True
    )
    mat = Material(normal=P_N, shear=P_T, wall_normal=P_N, wall_shear=P_T, wall_mu=0.3)
    check_dt(scene, mat)
    sim = make_simulation(scene)
    sys0 = sim.init(pos, vel, mat)

    def measure(m, s):
        d = s.pos[0, :2] - jnp.asarray(c[:2])
        return {"rho": jnp.sqrt(jnp.sum(d * d)), "v_r": jnp.sum(d * s.vel[0, :2])}

    _, rec = _rollout(sim, mat, sys0, 3000, 1, measure)
    rho, v_r = np.asarray(rec["rho"]), np.asarray(rec["v_r"])
    overlap = rho + R - rb
    assert overlap.max() > 0.02 * R  # it hit the wall hard
    assert overlap.max() < 0.3 * R  # and the wall held it
    assert np.count_nonzero(np.diff(np.sign(v_r)) < 0) >= 2  # bounced back at least twice


def test_plane_rows_unchanged_beside_curved_walls():
    """Planes among curved walls give exactly the geometry they give alone; plane-only wall
    states carry no angle or torque leaf."""
    rng = np.random.default_rng(3)
    pos_t = jnp.asarray(rng.uniform(0, L, (3, 7)))
    rad = jnp.full(7, R)
    planes = (
        wl.PlaneWall(normal=(0.0, 0.0, 1.0), origin=(0.0, 0.0, 1e-3), velocity=(0.0, 0.0, 0.1)),
        wl.PlaneWall(normal=(0.0, -1.0, 0.0), origin=(0.0, L, 0.0)),
    )
    alone = wl.init_walls(planes, jnp.float64)
    assert alone.angle is None and alone.torque is None
    mixed = (wl.Cylinder(radius=5e-3, center=_c(3), omega=3.0), planes[0], planes[1])
    ref = wl.geometry(planes, alone, pos_t, rad)
    got = wl.geometry(mixed, wl.init_walls(mixed, jnp.float64), pos_t, rad)
    np.testing.assert_array_equal(got[0][1:], ref[0])
    np.testing.assert_array_equal(got[1][:, 1:], ref[1])
    np.testing.assert_array_equal(got[2][:, 1:], ref[2])
