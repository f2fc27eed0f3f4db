"""Rigid walls: planes (fixed, moving at a prescribed velocity, or platens driven by a prescribed
load) and curved walls with a prescribed rotation (cylinders, pins).

A plane wall w is the set {x : (x - origin_w) . normal_w = 0}; ``normal`` points into the
granular domain. Each velocity component of a wall is either prescribed (kept at its initial
value) or force-controlled: m_w dv/dt = load(t) - (force the particles exert on the wall), with
load(t) = load_target * ramp_factor(t / ramp), a smoothstep
(3x^2 - 2x^3) that reaches the target at t = ramp with zero slope, so the load excites little
elastic ringing. A wall is, for the contact law, a body of zero radius
and zero spin; wall contacts keep their creep history like particle contacts (one slot per
particle and wall). Every wall kind has the same ``geometry`` contract:
(overlap, unit normal from particle to wall, wall surface velocity) per particle.

Curved walls (:class:`Cylinder`, :class:`Pin`) turn rigidly about their axis (z in 3D; the
plane's normal in 2D) through their ``center`` at a prescribed angular velocity ``omega``
(rad/s, counter-clockwise about +z); the wall state carries the angle turned, so the geometry
is a pure function of the state. Their surface velocity is taken at the contact point the
step uses for the particle's spin (the middle of the overlap, x + (r - overlap/2) n):
v = v_origin + omega e_z x (point - axis), so the wall and the particle agree on the relative
velocity of one point. :func:`record_torque` stores, per wall, the torque the particles exert
on it about its axis, (point - axis) x (force on the wall) summed over its contacts
(``WallState.torque``); the drive that holds omega feeds the power -torque * omega
(:func:`drive_power`).

Spin-up: a curved wall with ``spinup`` T > 0 s turns at omega(t) = omega * ramp_factor(t / T)
(the smoothstep below: zero angular acceleration at both ends), so its angle is the exact
integral theta(t) = omega T (x^3 - x^4 / 2), x = t / T <= 1, and omega (t - T / 2) after. The
wall state then also carries the present angular velocity of every wall (``WallState.omega``),
which the surface velocity and :func:`drive_power` use. Without any spin-up the state has no
such leaf and the walls turn at their constant omega, as before.

Compensated scenes (``Scene.compensated``, :mod:`dem_jax.simulate`): the wall state also
carries ``origin_lo``, the low part of the origins (true origin ``origin + origin_lo``), advanced
by the same error-free drift as the particles, so a platen creeping by less than the spacing of
its coordinate moves; :func:`geometry` takes the particles' low parts and forms every
particle-wall difference from the high parts first, then adds the low parts.

2D pins: a disc (``b`` None) or a capsule in the plane (the points within ``radius`` of the
segment a-b), e.g. a radial pin of a pin machine's cross-section.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dem_jax.fusion import materialize
from dem_jax.load_history import load_factor, ramp_factor
from dem_jax.space import two_sum


@dataclass(frozen=True)
class PlaneWall:
    """Static description of one plane wall.

    normal: unit vector into the domain, length dim.
    origin: a point of the plane at t = 0, m.
    velocity: initial (and, for prescribed components, permanent) velocity, m/s.
    controlled: per component, True when the velocity follows the load instead.
    load: target load on the controlled components, N (applied to the wall, into the domain
      for a positive normal component).
    mass: kg, used for controlled components only.
    """

    normal: tuple
    origin: tuple
    velocity: tuple = ()
    controlled: tuple = ()
    load: tuple = ()
    mass: float = 1.0

    def __post_init__(self):
        d = len(self.normal)
        n = np.asarray(self.normal, float)
        if not np.isclose(np.linalg.norm(n), 1.0):
            raise ValueError(f"wall normal {self.normal} must be a unit vector")
        for name in ("velocity", "controlled", "load"):
            v = getattr(self, name)
            if v == ():
                object.__setattr__(self, name, (False,) * d if name == "controlled" else (0.0,) * d)
            elif len(v) != d:
                raise ValueError(f"wall {name} must have {d} components, got {v}")
        if any(self.controlled) and not self.mass > 0:
            raise ValueError(f"a load-controlled wall needs mass > 0, got {self.mass}")


class _Rotating:
    """Shared parts of the curved walls: prescribed translation and rotation, never load-driven
    (the attributes :func:`advance` reads of every wall)."""

    mass = 1.0

    @property
    def origin(self):
        return self.center

    @property
    def controlled(self):
        return (False,) * len(self.center)

    @property
    def load(self):
        return (0.0,) * len(self.center)

    def _check_vectors(self, dim):
        if dim not in (2, 3):
            raise ValueError(f"{type(self).__name__}: 2 or 3 components, got {dim}")
        for name in ("center", "velocity"):
            v = getattr(self, name)
            if v == ():
                object.__setattr__(self, name, (0.0,) * dim)
            elif len(v) != dim:
                kind = type(self).__name__
                raise ValueError(f"{kind} {name} must have {dim} components, got {v}")
        if not self.radius > 0:
            raise ValueError(f"{type(self).__name__} radius must be > 0, got {self.radius}")
        if not self.spinup >= 0:
            raise ValueError(f"{type(self).__name__} spinup must be >= 0 s, got {self.spinup}")


@dataclass(frozen=True)
class Cylinder(_Rotating):
    """A cylinder of axis e_z through ``center`` (3D; the z component of the centre is unused),
    or a circle about ``center`` (2D).

    radius: m. inside: True for a barrel (the particles are inside it), False for a shaft (the
    particles are outside). omega: rad/s about +z (the surface moves at omega e_z x r).
    center: (dim,) a point of the axis (its length sets the dimension). velocity: (dim,) m/s, a
    prescribed translation. spinup: s, smoothstep ramp of omega from 0 (0: omega from t = 0).
    """

    radius: float
    center: tuple
    inside: bool = True
    omega: float = 0.0
    velocity: tuple = ()
    spinup: float = 0.0

    def __post_init__(self):
        self._check_vectors(len(self.center))


@dataclass(frozen=True)
class Pin(_Rotating):
    """A capsule: the points within ``radius`` of the segment a-b (3D, or in the plane in 2D),
    or a sphere / disc of centre a (b None), fixed to a rotor that turns about e_z through
    ``center`` at ``omega`` rad/s: at angle theta its ends are center + R(theta) (a - center),
    likewise b.

    a, b: (dim,) m, the segment's ends at t = 0 (b None: a sphere in 3D, a disc in 2D).
    radius: m. omega: rad/s (0: a fixed pin). center: (dim,) a point of the rotor axis, default
    the origin. velocity: (dim,) m/s, a prescribed translation of the rotor. spinup: s, the
    smoothstep ramp of omega (module docstring; 0: omega from t = 0).
    """

    a: tuple
    radius: float
    b: tuple | None = None
    omega: float = 0.0
    center: tuple = ()
    velocity: tuple = ()
    spinup: float = 0.0

    def __post_init__(self):
        dim = len(self.a)
        if self.center == ():
            object.__setattr__(self, "center", (0.0,) * dim)
        self._check_vectors(dim)
        if self.b is not None:
            if len(self.b) != dim:
                raise ValueError(f"pin end b must have {dim} components, got {self.b}")
            if np.allclose(self.a, self.b, rtol=0.0, atol=0.0):
                object.__setattr__(self, "b", None)


class WallState(NamedTuple):
    """origin (W, dim) m (a curved wall's axis point), velocity (W, dim) m/s; with curved walls
    also angle (W,) rad, the angle turned since t = 0 (wrapped to [0, 2 pi)), and torque (W,)
    N m, the particles' torque on each wall about its axis at the last step (0 for planes);
    omega (W,) rad/s, the present angular velocity, only when some wall spins up (``spinup`` >
    0). Scenes of plane walls only carry None there (no extra leaf). origin_lo (W, dim) m: the
    low part of the origins in a compensated scene (module docstring), else None."""

    origin: jax.Array
    velocity: jax.Array
    angle: jax.Array | None = None
    torque: jax.Array | None = None
    omega: jax.Array | None = None
    origin_lo: jax.Array | None = None


def origins(state: WallState) -> jax.Array:
    """The wall origins (W, dim) m: ``origin + origin_lo`` rounded to the working dtype in a
    compensated scene, else ``origin``. What outputs write."""
    return state.origin if state.origin_lo is None else state.origin + state.origin_lo


def _curved(walls) -> bool:
    return any(not isinstance(w, PlaneWall) for w in walls)


def _omegas(walls) -> np.ndarray:
    return np.asarray([0.0 if isinstance(w, PlaneWall) else float(w.omega) for w in walls])


def _spinups(walls) -> np.ndarray:
    return np.asarray([0.0 if isinstance(w, PlaneWall) else float(w.spinup) for w in walls])


def spin(walls: tuple, t):
    """(angle turned (W,) rad, unwrapped; angular velocity (W,) rad/s) of every wall at time t
    (s) under its spin-up ramp (module docstring; planes: 0)."""
    om = jnp.asarray(_omegas(walls), jnp.result_type(t))
    big_t = _spinups(walls)
    ramped = big_t > 0
    safe = jnp.asarray(np.where(ramped, big_t, 1.0), om.dtype)
    x = jnp.clip(t / safe, 0.0, 1.0)
    during = om * safe * (x**3 - 0.5 * x**4)
    after = om * (t - 0.5 * safe)
    angle = jnp.where(ramped, jnp.where(t < safe, during, after), om * t)
    return angle, jnp.where(ramped, om * ramp_factor(t / safe), om)


def init_walls(walls: tuple, dtype, compensated: bool = False) -> WallState:
    """The walls' state at t = 0; ``compensated``: with ``origin_lo`` (zeros)."""
    origin = jnp.asarray([w.origin for w in walls], dtype).reshape(len(walls), -1)
    velocity = jnp.asarray([w.velocity for w in walls], dtype).reshape(len(walls), -1)
    lo = jnp.zeros_like(origin) if compensated else None
    if not _curved(walls):
        return WallState(origin, velocity, origin_lo=lo)
    z = jnp.zeros((len(walls),), dtype)
    if not np.any(_spinups(walls) > 0):
        return WallState(origin, velocity, z, z, origin_lo=lo)
    om0 = jnp.asarray(np.where(_spinups(walls) > 0, 0.0, _omegas(walls)), dtype)
    return WallState(origin, velocity, z, z, om0, lo)


def _low(pos_lo_t, origin_lo, c: int):
    """The low-part correction of particle coordinate c minus wall coordinate c, (W, P) or
    (P,) for one wall (``origin_lo`` (W, dim) or (dim,)); None in an uncompensated scene. A
    compensated scene carries both low parts (:func:`init_walls`, ``System.pos_lo``)."""
    if pos_lo_t is None:
        return None
    o = origin_lo[..., c]
    return pos_lo_t[c] - (o[..., None] if o.ndim else o)


def _plane_geometry(normals, origin, velocity, pos_t, radius, pos_lo_t=None, origin_lo=None):
    """Planes (W of them, static ``normals`` (W, dim)): see :func:`geometry`."""
    dim = pos_t.shape[0]
    s = 0.0
    for c in range(dim):
        if np.any(normals[:, c] != 0):
            nc = jnp.asarray(normals[:, c], pos_t.dtype)[:, None]
            d = pos_t[c][None, :] - origin[:, c][:, None]
            low = _low(pos_lo_t, origin_lo, c)
            if low is not None:  # high difference first (nearly exact), then the low parts
                d = d + low
            s = s + d * nc
    overlap = radius[None, :] - s
    shape = (dim,) + overlap.shape
    n = jnp.broadcast_to(jnp.asarray(-normals.T, pos_t.dtype)[:, :, None], shape)
    v = jnp.broadcast_to(velocity.T[:, :, None], shape)
    return overlap, n, v


def _rotate(x, y, angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    return c * x - s * y, s * x + c * y


def pin_segment(wall: Pin, state: WallState, w: int):
    """Ends (a, b) of pin ``w`` (its index in the walls) in ``state``, each (dim,); b is a for a
    sphere or a 2D disc."""
    origin = state.origin[w]
    dtype = origin.dtype

    def place(p0):
        rel = jnp.asarray(p0, dtype) - jnp.asarray(wall.center, dtype)
        x, y = _rotate(rel[0], rel[1], state.angle[w])
        return jnp.concatenate([jnp.stack([x, y]) + origin[:2], rel[2:] + origin[2:]])

    a = place(wall.a)
    return a, (a if wall.b is None else place(wall.b))


def _safe_unit(d, dist2):
    """d / |d| over the leading axis (0 where |d| = 0) and |d|."""
    ok = dist2 > 0
    inv = jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, dist2, 1.0)), 0.0)
    return [dc * inv for dc in d], dist2 * inv


def _curved_geometry(wall, state: WallState, w: int, pos_t, radius, pos_lo_t=None):
    """One cylinder or pin: overlap (P,), normal (dim, P), surface velocity (dim, P)."""
    dim = pos_t.shape[0]
    origin = state.origin[w]
    olo = None if state.origin_lo is None else state.origin_lo[w]

    def low(c):  # low part of (particle - wall point) along c, or None
        return _low(pos_lo_t, olo, c)

    if isinstance(wall, Cylinder):
        d = [pos_t[c] - origin[c] for c in range(2)]  # radial part, axis along z
        d = [dc if low(c) is None else dc + low(c) for c, dc in enumerate(d)]
        e, rho = _safe_unit(d, d[0] * d[0] + d[1] * d[1])
        if wall.inside:  # barrel: the wall lies outward
            overlap = rho + radius - wall.radius
            n = e
        else:  # shaft: the wall lies toward the axis
            overlap = wall.radius + radius - rho
            n = [-ec for ec in e]
        if dim == 3:
            n = n + [jnp.zeros_like(rho)]
    else:
        a, b = pin_segment(wall, state, w)
        if wall.b is None:
            q = [a[c] for c in range(dim)]
        else:
            ab = b - a
            ab2 = jnp.sum(ab * ab)
            t = sum((pos_t[c] - a[c]) * ab[c] for c in range(dim)) / ab2
            t = jnp.clip(t, 0.0, 1.0)
            q = [a[c] + t * ab[c] for c in range(dim)]
        d = [q[c] - pos_t[c] for c in range(dim)]  # particle -> axis of the capsule
        d = [dc if low(c) is None else dc - low(c) for c, dc in enumerate(d)]
        n, dist = _safe_unit(d, sum(dc * dc for dc in d))
        overlap = wall.radius + radius - dist
    lever = radius - 0.5 * overlap
    point = [pos_t[c] + lever * n[c] for c in range(2)]
    rx, ry = point[0] - origin[0], point[1] - origin[1]
    om = jnp.asarray(wall.omega, pos_t.dtype) if state.omega is None else state.omega[w]
    v = [origin_v + 0.0 * overlap for origin_v in state.velocity[w]]
    v[0] = v[0] - om * ry
    v[1] = v[1] + om * rx
    return overlap, jnp.stack(n), jnp.stack(v)


def geometry(walls: tuple, state: WallState, pos_t, radius, pos_lo_t=None):
    """Per wall and particle (structure of arrays, ``pos_t`` (dim, P)): overlap (W, P) m, unit
    normal from particle to wall (dim, W, P), wall surface velocity at the contact point
    (dim, W, P) m/s. ``pos_lo_t`` (dim, P): the particles' low parts (compensated scenes; the
    walls' own are ``state.origin_lo``)."""
    olo = state.origin_lo
    if not _curved(walls):
        normals = np.asarray([w.normal for w in walls], float)  # (W, dim), static
        return _plane_geometry(normals, state.origin, state.velocity, pos_t, radius, pos_lo_t, olo)
    planes = [i for i, w in enumerate(walls) if isinstance(w, PlaneWall)]
    rows = {}
    if planes:
        normals = np.asarray([walls[i].normal for i in planes], float)
        idx = np.asarray(planes)
        ov, n, v = _plane_geometry(
            normals,
            state.origin[idx],
            state.velocity[idx],
            pos_t,
            radius,
            pos_lo_t,
            None if olo is None else olo[idx],
        )
        for k, i in enumerate(planes):
            rows[i] = (ov[k], n[:, k], v[:, k])
    for i, w in enumerate(walls):
        if i not in rows:
            rows[i] = _curved_geometry(w, state, i, pos_t, radius, pos_lo_t)
    ov, n, v = (jnp.stack([rows[i][k] for i in range(len(walls))], axis=-2) for k in range(3))
    return ov, n, v


def axial_torque(walls: tuple, state: WallState, pos_t, radius, overlap, normal, force):
    """Torque (W,) N m the particles exert on each wall about its axis (e_z through its origin;
    0 for planes): sum over particles of (contact point - axis) x (force on the wall), the
    contact point x + (r - overlap/2) n. ``overlap``, ``normal``: from :func:`geometry`;
    ``force`` (dim, W, P): the contact forces on the particles (their reaction acts on the
    wall; zero where there is no contact)."""
    lever = radius[None, :] - 0.5 * overlap
    rx = pos_t[0][None, :] + lever * normal[0] - state.origin[:, 0][:, None]
    ry = pos_t[1][None, :] + lever * normal[1] - state.origin[:, 1][:, None]
    # stored before the sum: fused into it, the lever arms ran inside a one-thread reduction
    # (110 us of a 1.7 ms pin-machine step; engine_profile.md, 2026-12-24)
    tq = jnp.sum(materialize(-(rx * force[1] - ry * force[0])), axis=-1)
    curved = jnp.asarray([not isinstance(w, PlaneWall) for w in walls])
    return jnp.where(curved, tq, 0.0)


def record_torque(walls: tuple, state: WallState, pos_t, radius, overlap, normal, force):
    """``state`` with ``torque`` from :func:`axial_torque` (unchanged for plane-only walls)."""
    if state.torque is None:
        return state
    tq = axial_torque(walls, state, pos_t, radius, overlap, normal, force)
    return state._replace(torque=tq)


def drive_power(walls: tuple, state: WallState):
    """Power (W,) W the drive of each wall feeds into the particles to hold its omega:
    -torque * omega (0 for planes and fixed walls; omega the present one during a spin-up)."""
    if state.omega is not None:
        return -state.torque * state.omega
    return -state.torque * jnp.asarray(_omegas(walls), state.torque.dtype)


def advance(walls: tuple, state: WallState, force_on_walls, t, dt, ramp, damping=0.0, history=None):
    """One step of the walls: positions by their velocity, controlled components by the load.

    The load is ``load * factor(t)``: the smoothstep ``ramp_factor(t / ramp)`` (ramp 0: 1), or,
    with ``history`` (a normalized :class:`dem_jax.load_history.LoadHistory`),
    ``stress_at(history, t)``.

    force_on_walls: (W, dim) N, the particles' push on each wall. Semi-implicit Euler (the
    velocity is updated first, then the position), consistent with the particles' leapfrog;
    ``damping`` (1/s) is the scene's background drag on the controlled components. With
    ``state.origin_lo`` (a compensated scene) the position update is the error-free drift of
    the particles (:func:`dem_jax.space.two_sum`).
    """
    ctrl = jnp.asarray([w.controlled for w in walls])
    if bool(np.any([w.controlled for w in walls])):
        load = jnp.asarray([w.load for w in walls], state.velocity.dtype)
        mass = jnp.asarray([w.mass for w in walls], state.velocity.dtype)[:, None]
        acc = (load * load_factor(t, ramp, history) + force_on_walls) / mass
        v = state.velocity + dt * acc
        if damping:  # the scene's background drag, implicit
            v = (v - 0.5 * dt * damping * state.velocity) / (1.0 + 0.5 * dt * damping)
        vel = jnp.where(ctrl, v, state.velocity)
    else:
        vel = state.velocity
    angle, omega = state.angle, state.omega
    if omega is not None:  # a spin-up: the exact angle of the ramp at t
        angle, omega = spin(walls, jnp.asarray(t, angle.dtype))
        angle = jnp.remainder(angle, 2.0 * np.pi)
    elif angle is not None:  # curved walls turn at their prescribed omega
        om = jnp.asarray(_omegas(walls), angle.dtype)
        angle = jnp.remainder(angle + dt * om, 2.0 * np.pi)
    if state.origin_lo is None:
        return WallState(state.origin + dt * vel, vel, angle, state.torque, omega)
    hi, lo = two_sum(state.origin, dt * vel + state.origin_lo)
    return WallState(hi, vel, angle, state.torque, omega, lo)
