"""dem_jax.geometry: the pair and wall contact geometry shared by the step and the scenes."""

import jax.numpy as jnp
import numpy as np
import pytest

from dem_jax import creep
from dem_jax.geometry import pair_geometry, slot_partners, wall_geometry
from dem_jax.scenes.creep_test import contacts_at_rest
from dem_jax.scenes.pin_machine import _contact_geometry
from dem_jax.simulate import Material, Scene, make_simulation, prepare
from dem_jax.space import displacement_fn
from dem_jax.walls import PlaneWall

R = 1e-3


def _cluster(dim, seed=0, n=6):
    """n overlapping particles (radius ~R, neighbours within ~1.8 R) near the box centre."""
    rng = np.random.default_rng(seed)
    pos = 0.01 + np.cumsum(rng.uniform(-0.6, 1.0, (n, dim)) * R, axis=0) * 0.9
    radius = R * (1.0 + 0.1 * rng.random(n))
    return pos, radius


def _all_slots(n):
    """Every other particle in a slot: idx (P, P - 1)."""
    return np.array([[k for k in range(n) if k != i] for i in range(n)])


@pytest.mark.parametrize("dim", [2, 3])
def test_rigid_motion_has_no_relative_velocity_at_any_contact(dim):
    """A rigid-body motion v = V + w x x, spin w, moves both surfaces at the contact point alike:
    v_rel = 0 (to round-off), whatever the lever arms; and the arms sum to the distance."""
    pos, radius = _cluster(dim)
    n = len(pos)
    rng = np.random.default_rng(1)
    lin = rng.normal(size=dim) * 0.1
    if dim == 3:
        w = rng.normal(size=3) * 20.0
        vel = lin + np.cross(w, pos)
        spin = np.tile(w, (n, 1))
    else:
        w = 20.0
        vel = lin + w * np.stack([-pos[:, 1], pos[:, 0]], axis=1)
        spin = np.full(n, w)
    j, valid = slot_partners(jnp.asarray(_all_slots(n)), n)
    g = pair_geometry(
        jnp.asarray(pos.T),
        j,
        valid,
        jnp.asarray(radius),
        np.full(dim, 1.0),
        (False,) * dim,
        vel_t=jnp.asarray(vel.T),
        spin=jnp.asarray(spin),
    )
    assert bool(jnp.any(g.active))  # some pairs touch, some do not
    assert not bool(jnp.all(g.active))
    speed = np.max(np.abs(vel))
    np.testing.assert_allclose(np.asarray(g.v_rel), 0.0, atol=1e-12 * speed)
    np.testing.assert_allclose(
        np.asarray(g.arm_i + g.arm_j), np.asarray(g.distance * g.normal), atol=1e-15
    )
    np.testing.assert_allclose(np.sum(np.asarray(g.normal) ** 2, axis=0), 1.0, rtol=1e-14)


def test_a_pair_across_the_periodic_boundary_is_the_pair_moved_inside():
    """Minimum image: a pair split by the boundary of a periodic axis has the geometry of the
    same pair translated into the box (and the displacement of space.displacement_fn)."""
    box = np.array([0.01, 0.02])
    per = (True, False)
    inside = np.array([[0.005, 0.01], [0.005 + 1.9 * R, 0.0105]])
    split = inside + np.array([0.005 - 0.0002, 0.0])  # particle 1 beyond x = L
    split[1, 0] -= box[0]  # ... wrapped to the left side
    radius = jnp.full(2, R)
    j, valid = slot_partners(jnp.asarray([[1], [0]]), 2)
    a = pair_geometry(jnp.asarray(inside.T), j, valid, radius, box, per)
    b = pair_geometry(jnp.asarray(split.T), j, valid, radius, box, per)
    np.testing.assert_allclose(np.asarray(b.overlap), np.asarray(a.overlap), atol=1e-15)
    np.testing.assert_allclose(np.asarray(b.normal), np.asarray(a.normal), atol=1e-12)
    np.testing.assert_allclose(float(a.overlap[0, 0]), 2 * R - np.hypot(1.9 * R, 0.0005))
    disp = displacement_fn(box, per)(jnp.asarray(split[0]), jnp.asarray(split[1]))
    np.testing.assert_allclose(np.asarray(jnp.stack(b.d))[:, 0, 0], np.asarray(disp), atol=1e-17)


def test_wall_geometry_contact_point_velocity():
    """A sphere spinning on a fixed floor: the floor's velocity relative to the sphere's
    surface at the contact point is -(v + w x arm), arm = (r - overlap / 2) n, n = -e_z."""
    walls = (PlaneWall(normal=(0.0, 0.0, 1.0), origin=(0.0, 0.0, 0.0)),)
    scene = Scene(
        dim=3,
        box=(0.01, 0.01, 0.01),
        periodic=(True, True, False),
        radius=np.array([R]),
        mass=np.array([1.0]),
        inertia=np.array([1.0]),
        dt=1e-6,
        walls=walls,
        capacity=1,
    )
    law = creep.CreepParams(1e3, 1e3, (1e3,), (1.0,))
    sim = make_simulation(scene)
    sys = sim.init(
        jnp.array([[0.005, 0.005, 0.9 * R]]), jnp.zeros((1, 3)), Material(law, law, law, law)
    )
    v, w = np.array([0.1, 0.0, 0.0]), np.array([0.0, 30.0, 0.0])
    g = wall_geometry(
        walls,
        sys.walls,
        sys.pos.T,
        jnp.asarray(v[:, None]),
        jnp.full(1, R),
        spin=jnp.asarray(w)[:, None, None],
    )
    np.testing.assert_allclose(float(g.overlap[0, 0]), 0.1 * R, rtol=1e-12)
    arm = (R - 0.05 * R) * np.array([0.0, 0.0, -1.0])
    np.testing.assert_allclose(np.asarray(g.v_rel)[:, 0, 0], -(v + np.cross(w, arm)), rtol=1e-12)


def _pair_scene(n, radius, box, **kw):
    return Scene(
        dim=2,
        box=tuple(box),
        periodic=(True, True),
        radius=radius,
        mass=np.ones(n),
        inertia=np.ones(n),
        dt=1e-6,
        capacity=n - 1,
        skin=0.1 * R,
        neighbor_method="all_pairs",
        **kw,
    )


def test_pin_machine_pair_geometry_adds_the_low_parts():
    """Compensated positions: the pin machine's measures see the true position pos + pos_lo,
    as the step does (on a7c9b36 they ignored pos_lo for pairs but not for walls). High and low
    parts are dyadic, so the split is exact and the two geometries agree to round-off."""
    pos, radius = _cluster(2)
    pos = np.round(pos * 2**16) / 2**16
    n = len(pos)
    scene = _pair_scene(n, radius, (0.04, 0.04), compensated=True)
    sim = make_simulation(scene)
    law = creep.CreepParams(1e3, 1e3, (1e3,), (1.0,))
    sys = sim.init(jnp.asarray(pos), jnp.zeros((n, 2)), Material(law, law))
    lo = np.arange(n * 2).reshape(n, 2) * 2.0**-24  # ~R / 20 apart
    split = sys._replace(pos=sys.pos + jnp.asarray(lo), pos_lo=-jnp.asarray(lo))
    d0, n0, dist0, *_ = _contact_geometry(scene, sys)
    d1, n1, dist1, *_ = _contact_geometry(scene, split)
    np.testing.assert_allclose(np.asarray(dist1), np.asarray(dist0), rtol=0, atol=1e-18)
    np.testing.assert_allclose(np.asarray(d1), np.asarray(d0), rtol=0, atol=1e-18)


def test_contacts_at_rest_leave_no_force_on_the_first_step():
    """After contacts_at_rest the step's own geometry meets du_n = 0 in every contact, so a
    step from rest gives exactly zero contact force (the overlaps are computed by the engine's
    function, not a host copy of it: any round-off in between would load the contacts)."""
    pos, radius = _cluster(2, seed=3, n=8)
    n = len(pos)
    scene = _pair_scene(n, radius, (0.05, 0.05))
    law = creep.CreepParams(1e3, 1e3, (2e3,), (20.0,))
    mat = Material(law, law, mu=0.5)
    sim = make_simulation(scene)
    sys = contacts_at_rest(sim, mat, sim.init(jnp.asarray(pos), jnp.zeros((n, 2)), mat))
    assert int(jnp.sum(sys.contacts.delta > 0)) >= 4
    pf = sim.parts.particle_forces(
        prepare(scene, mat),
        sys.contacts,
        sys.nbrs,
        sys.particles.radius,
        sys.pos,
        None,
        sys.vel,
        sys.omega,
    )
    assert bool(jnp.all(pf.result.state.delta == sys.contacts.delta))
    assert float(jnp.max(jnp.abs(pf.force))) == 0.0
