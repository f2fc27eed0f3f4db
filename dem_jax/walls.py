"""Plane walls: fixed, moving at a prescribed velocity, or platens driven by a prescribed load.

A plane wall w is the set {x : (x - origin_w) . normal_w = 0}; ``normal`` points into the
granular domain. Each velocity component of a wall is either prescribed (kept at its initial
value) or force-controlled: m_w dv/dt = load(t) - (force the particles exert on the wall), with
load(t) = load_target * ramp_factor(t / ramp), a smoothstep
(3x^2 - 2x^3) that reaches the target at t = ramp with zero slope, so the load excites little
elastic ringing. A wall is, for the contact law, a body of zero radius
and zero spin; wall contacts keep their creep history like particle contacts (one slot per
particle and wall). Curved walls (cylinders, pins) slot in with the same ``geometry`` contract:
(overlap, unit normal from particle to wall, wall surface velocity) per particle.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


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


class WallState(NamedTuple):
    """origin (W, dim) m, velocity (W, dim) m/s."""

    origin: jax.Array
    velocity: jax.Array


def init_walls(walls: tuple[PlaneWall, ...], dtype) -> WallState:
    return WallState(
        jnp.asarray([w.origin for w in walls], dtype).reshape(len(walls), -1),
        jnp.asarray([w.velocity for w in walls], dtype).reshape(len(walls), -1),
    )


def geometry(walls: tuple[PlaneWall, ...], state: WallState, pos_t, radius):
    """Per wall and particle (structure of arrays, ``pos_t`` (dim, P)): overlap (W, P) m, unit
    normal from particle to wall (dim, W, P), wall velocity (dim, W, P) m/s."""
    normals = np.asarray([w.normal for w in walls], float)  # (W, dim), static
    dim = pos_t.shape[0]
    s = 0.0
    for c in range(dim):
        if np.any(normals[:, c] != 0):
            nc = jnp.asarray(normals[:, c], pos_t.dtype)[:, None]
            s = s + (pos_t[c][None, :] - state.origin[:, c][:, None]) * nc
    overlap = radius[None, :] - s
    shape = (dim,) + overlap.shape
    n = jnp.broadcast_to(jnp.asarray(-normals.T, pos_t.dtype)[:, :, None], shape)
    v = jnp.broadcast_to(state.velocity.T[:, :, None], shape)
    return overlap, n, v


def ramp_factor(x):
    """Smoothstep: 0 for x <= 0, 3x^2 - 2x^3 on [0, 1], 1 beyond (works on NumPy and JAX)."""
    x = jnp.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def advance(
    walls: tuple[PlaneWall, ...], state: WallState, force_on_walls, t, dt, ramp, damping=0.0
):
    """One step of the walls: positions by their velocity, controlled components by the load.

    force_on_walls: (W, dim) N, the particles' push on each wall. Semi-implicit Euler (the
    velocity is updated first, then the position), consistent with the particles' leapfrog;
    ``damping`` (1/s) is the scene's background drag on the controlled components.
    """
    ctrl = jnp.asarray([w.controlled for w in walls])
    if bool(np.any([w.controlled for w in walls])):
        load = jnp.asarray([w.load for w in walls], state.velocity.dtype)
        mass = jnp.asarray([w.mass for w in walls], state.velocity.dtype)[:, None]
        factor = ramp_factor(t / ramp) if ramp > 0 else 1.0
        acc = (load * factor + force_on_walls) / mass
        v = state.velocity + dt * acc
        if damping:  # the scene's background drag, implicit
            v = (v - 0.5 * dt * damping * state.velocity) / (1.0 + 0.5 * dt * damping)
        vel = jnp.where(ctrl, v, state.velocity)
    else:
        vel = state.velocity
    return WallState(state.origin + dt * vel, vel)
