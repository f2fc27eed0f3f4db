"""The quasi-static creep integrator: every step an equilibrium solve (docs/quasistatic.md).

Over one step of length dt the creep law's own step (:func:`dem_jax.creep.step`, either
scheme) makes every contact force affine in the contact's displacement increment,
f' = h_n + k_step du, so a step of a creep test is an incremental elastic problem
(docs/quasistatic.md). Unknowns ``z`` (one flat vector): the particles' displacement
increments dx (P, dim) m, their rotation increments times the mean radius r dtheta ((P, 3) in
3D, (P,) in 2D; only with rotation) and the displacement of every load-controlled component of
a plane wall (the platen) m. Residual ``R(z)`` (N): the force on every particle (contacts,
walls, gravity), its torque / r, and the net force on every controlled wall component
(prescribed load: target times :func:`dem_jax.load_history.load_factor` + the particles'
push). The contact forces come from the explicit engine's own contact functions
(:class:`dem_jax.simulate.StepParts`) with the increment as the drift of the step, so the
tension rule, the Coulomb cap (Kelvin displacements kept on slip), contacts that open (dropped)
and form (through the neighbour list, rebuilt at the predicted positions when needed) are those
of the explicit engine. Scaling the rotations and torques by r makes R the negative gradient
of the step's elastic energy in one unit, so the tangent is symmetric where the law is
(normal-only contacts: exactly).

Solve: semi-smooth Newton on R with the matrix-free tangent J = dR/dz of the active piece
(``jax.linearize``; the active set is re-read at every iterate), each Newton system
(-J + reg) dz = R solved by Jacobi-preconditioned CG (normal-only scenes: J symmetric) or
BiCGStab (shear: the turning of the shear history makes J slightly non-symmetric). The Jacobi
diagonal is built from the contacts' step stiffnesses (:func:`dem_jax.creep.step_stiffness`)
and normals. Warm start: the previous step's increment scaled by the ratio of the steps.
Each Newton step is damped by a line search on the step's energy (:func:`line_search`: the
kinks of the contact rules keep it convex and C1; |R| is not monotone across them), and a
contact that closes a gap within the step starts at rest in shear (``touching`` in
:func:`make_step`), which keeps R continuous where it forms.
Convergence: max |R| <= ``tolerance`` * the largest prescribed load (torques / r counted as
forces); at most ``max_newton`` Newton systems per step, ``max_krylov`` Krylov iterations each.

Regularisation: ``reg`` (``REG`` times the mean Jacobi diagonal, on every unknown) enters the
Newton *operator only*, never the residual, so a rattler (no contact: zero row), a sphere's
spin about its only contact normal or a free lateral translation gets a finite increment (zero
where its residual is zero) and the converged state is the equilibrium of the unregularised
network: the regularisation changes the path of Newton, not its fixed point.

Gradients: the step's solution is differentiated implicitly (``jax.lax.custom_root``): forward
mode solves J dz = -dR/dtheta theta_dot and reverse mode one transposed system per step
(``lax.custom_linear_solve`` with the same Krylov method), never the Newton or Krylov
iterations.

Failures are never silent: the solver state carries the first failed step (Newton budget spent
above the tolerance, a non-finite residual, or a solution that left the neighbour list's skin);
the host drivers call :func:`check`, which raises :class:`ConvergenceError` naming the step,
time and residual.

Time grid: dt_k = min(dt * growth^k, dt_max) (``time.dt``, ``time.dt_growth``,
``time.dt_max``); with a growing grid the creep coefficients are computed in the step.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dem_jax import creep
from dem_jax import walls as wl
from dem_jax.load_history import load_factor
from dem_jax.neighbors import slot_sum

GAP = 1e-6  # contacts within GAP * mean radius of touching count in the Newton operator
REG = 1e-4  # operator regularisation relative to the mean Jacobi diagonal (module docstring)
ETA = 1e-3  # Krylov tolerance of a Newton system relative to its right-hand side (inexact)
LINE_SEARCH = 8  # most residual evaluations of a line search (:func:`line_search`)
MOVE = 0.25  # line search: most distance an unknown moves per Newton iteration, x skin
SLOPE = 0.1  # line search: stop at |energy slope| <= SLOPE x its value at the Newton iterate
REBUILD_MARGIN = 0.25  # the list is rebuilt where the warm start moved a particle 0.25 skin
FADE = 1e-6  # shear force faded over overlaps below FADE * mean radius (docs: the 1000-sphere fix)
TANGENT_REG = 1e-12  # the same for the implicit-derivative solves: O(TANGENT_REG) error there,
TANGENT_REG_TOL = 100.0  # ... or this times time.tolerance, at most REG, where that is larger:
# modes softer than that are not resolved by the forward solve either (its residual is only
# converged to time.tolerance); at 1e-12 the derivative solves of the spinning PEG 1500 scene
# (inertia m / dt^2 ~ 1e-9 N/m at dt = 60 s against 229 N/m contacts) never converged
TANGENT_RTOL = 1e-12  # Krylov tolerance of the implicit-derivative solves, relative to |rhs|,
TANGENT_FRACTION = 1e-2  # ... or this fraction of time.tolerance where that is larger: the
# derivative needs no more accuracy than the solution it differentiates (that is converged to
# time.tolerance only); 1e-12 at the default 1e-6 did not converge on the PEG 1500 fit's scene

FAILURES = {
    1: "the Newton iteration did not reach the tolerance within time.max_newton systems "
    "(with particle spin, set time.inertia = true: a rolling particle has no static "
    "equilibrium, docs/quasistatic.md)",
    2: "the residual is not finite",
    3: "the solution left the neighbour list's skin (raise neighbors.skin or lower time.dt)",
}


class ConvergenceError(RuntimeError):
    """A quasi-static step failed (:func:`check`); the message names the step, time, residual."""


class SolverState(NamedTuple):
    """The quasi-static integrator's part of :class:`dem_jax.simulate.System`.

    step: steps done (int32). dt: length of the last step, s. increment: the last step's
    solution ``z`` (warm start). newton, krylov: Newton systems and Krylov iterations of the
    last step; krylov_total: Krylov iterations since t = 0 (int32). residual: max |R| of the
    last step / the applied load. failure: 0, or the :data:`FAILURES` code of the first failed
    step, whose index, end time (s) and relative residual are failed_step, failed_time,
    failed_residual.
    """

    step: jax.Array
    dt: jax.Array
    increment: jax.Array
    newton: jax.Array
    krylov: jax.Array
    krylov_total: jax.Array
    residual: jax.Array
    failure: jax.Array
    failed_step: jax.Array
    failed_time: jax.Array
    failed_residual: jax.Array


class Problem(NamedTuple):
    """One step's equilibrium problem (``make_step(...).problem(prepared, system)``): the
    residual ``R(z)``, ``operator_at(z, lin)`` (the Newton operator, inverse
    Jacobi diagonal and regularisation at an iterate), the warm start ``z0``, and the step's
    coefficients, neighbour list, contact states, dt and end time; ``evaluate(z)`` every force
    of a state, ``residual_aux(z)`` the residual with the preconditioner (inverse diagonal, reg)
    as auxiliary output."""

    residual: object
    operator_at: object
    z0: jax.Array
    prep: object
    nbrs: object
    contacts: object
    dt: jax.Array
    time: jax.Array
    evaluate: object = None
    residual_aux: object = None


# --------------------------------------------------------------------------- time grid


def dt_at(dt: float, growth: float, dt_max: float, k):
    """Length (s) of step k (0-based) of the grid dt_k = min(dt growth^k, dt_max)."""
    if growth == 1.0:
        return dt
    return jnp.minimum(dt * jnp.power(growth, jnp.asarray(k, jnp.result_type(float))), dt_max)


def steps_to_cover(duration: float, dt: float, growth: float, dt_max: float = math.inf) -> int:
    """Fewest steps of the grid :func:`dt_at` whose end time reaches ``duration`` (s)."""
    if duration <= 0:
        return 0
    t, k = 0.0, 0
    while t < duration * (1.0 - 1e-12):
        t += min(dt * growth**k, dt_max)
        k += 1
    return k


def time_grid(dt: float, growth: float, dt_max: float, steps: int) -> np.ndarray:
    """End times (s) of the first ``steps`` steps of the grid (host side, for checks)."""
    return np.cumsum([min(dt * growth**k, dt_max) for k in range(steps)])


# --------------------------------------------------------------------------- layout


def _controlled(walls) -> list[tuple[int, int]]:
    """(wall, component) of every load-controlled wall component, in order."""
    return [(w, c) for w, wall in enumerate(walls) for c, on in enumerate(wall.controlled) if on]


def _sizes(scene) -> tuple[int, int, int]:
    rot = 0
    if scene.rotation:
        rot = scene.n * (3 if scene.dim == 3 else 1)
    return scene.n * scene.dim, rot, len(_controlled(scene.walls))


def init_solver(scene, pos, dtype) -> SolverState:
    """The solver state at t = 0 (no previous increment: the first step starts from zero)."""
    size = sum(_sizes(scene))
    i0 = jnp.zeros((), jnp.int32)
    f0 = jnp.zeros((), dtype)
    return SolverState(
        i0, jnp.asarray(scene.dt, dtype), jnp.zeros((size,), dtype), i0, i0, i0, f0, i0,
        i0 - 1, f0, f0,
    )  # fmt: skip


def reference_load(scene) -> float:
    """The force scale of the tolerance (N): the largest prescribed wall load component, else
    the largest particle weight. Raises ValueError when the scene has neither."""
    loads = [
        abs(float(v)) for w in scene.walls for v, on in zip(w.load, w.controlled, strict=True) if on
    ]
    if loads and max(loads) > 0:
        return max(loads)
    if scene.gravity is not None and np.any(np.asarray(scene.gravity) != 0):
        return float(np.max(scene.mass) * np.max(np.abs(scene.gravity)))
    raise ValueError(
        "time.integrator = 'quasistatic' needs a load to set its tolerance against: a "
        "load-controlled wall (a creep test's platen) or gravity"
    )


def check_scene(scene) -> None:
    """Refuse what the quasi-static step does not integrate, naming the key."""
    if any(not isinstance(w, wl.PlaneWall) for w in scene.walls):
        raise ValueError(
            "time.integrator = 'quasistatic' supports plane walls only (prescribed or "
            "load-controlled); rotating cylinders and pins drive inertial flows: use "
            "time.integrator = 'explicit'"
        )
    if scene.damping:
        raise ValueError(
            "time.damping is a drag of the explicit integrator; the quasi-static one has no "
            "inertia to damp: set time.damping = 0 with time.integrator = 'quasistatic'"
        )
    if scene.compensated:
        raise ValueError(
            "time.integrator = 'quasistatic' does not carry compensated positions: run in "
            "float64 (dem-jax run --dtype float64) or set numerics.compensated = false"
        )
    if scene.dt_growth < 1.0 or not scene.dt_max > 0:
        raise ValueError(
            f"time.dt_growth must be >= 1 and time.dt_max > 0, got {scene.dt_growth}, "
            f"{scene.dt_max}"
        )
    reference_load(scene)


# --------------------------------------------------------------------------- Krylov solvers


def _dot(a, b):
    return jnp.sum(a * b)


def pcg(matvec, b, minv, atol, maxiter):
    """Preconditioned CG for a symmetric positive (semi-)definite ``matvec`` from x = 0:
    (x, iterations, |r|_2). Stops at |r|_2 <= atol or after ``maxiter`` iterations."""
    z = minv * b
    init = (jnp.zeros_like(b), b, z, z, _dot(b, z), jnp.zeros((), jnp.int32))

    def cond(c):
        return (jnp.sqrt(_dot(c[1], c[1])) > atol) & (c[5] < maxiter)

    def body(c):
        x, r, _, p, rz, k = c
        ap = matvec(p)
        pap = _dot(p, ap)
        alpha = jnp.where(pap > 0, rz / jnp.where(pap > 0, pap, 1.0), 0.0)
        x, r = x + alpha * p, r - alpha * ap
        z = minv * r
        rz_new = _dot(r, z)
        beta = jnp.where(rz > 0, rz_new / jnp.where(rz > 0, rz, 1.0), 0.0)
        return x, r, z, z + beta * p, rz_new, k + 1

    x, r, *_, k = jax.lax.while_loop(cond, body, init)
    return x, k, jnp.sqrt(_dot(r, r))


def bicgstab(matvec, b, minv, atol, maxiter, best=False):
    """Right-preconditioned BiCGStab for a general ``matvec`` from x = 0: (x, iterations,
    |r|_2); same stopping rule as :func:`pcg`. Two operator products per iteration, made as two
    passes of one loop body (phase 0: v = A M p; phase 1: t = A M s), so that the program holds
    one copy of the operator (the linearised residual: the largest piece of the step to
    compile).

    ``best``: return the iterate of smallest residual seen (and that residual) instead of the
    last. BiCGStab's residual is not monotone; on a nearly singular operator that it cannot
    solve to ``atol`` (the implicit-derivative solves of a spinning packing at large dt, where
    the backward-Euler inertia no longer holds the rolling modes) it can grow without bound
    (measured: 340 x |b| after 1000 iterations on the PEG 1500 fit's scene at 1e-12)."""
    one = jnp.ones((), b.dtype)
    zero = jnp.zeros_like(b)
    i0 = jnp.zeros((), jnp.int32)
    # x, r, r_hat, p, v, s, M s, rho, alpha, omega, iterations, phase, best x, best |r|
    init = (zero, b, b, zero, zero, zero, zero, one, one, one, i0, i0, zero, jnp.sqrt(_dot(b, b)))

    def safe(num, den):
        ok = den != 0
        return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)

    def cond(c):
        return (c[11] == 1) | ((jnp.sqrt(_dot(c[1], c[1])) > atol) & (c[10] < maxiter))

    def body(c):
        x, r, r_hat, p, v, s, sh, rho, alpha, omega, k, phase, x_best, rn_best = c
        first = phase == 0
        rho_new = _dot(r_hat, r)
        p_new = r + safe(rho_new, rho) * safe(alpha, omega) * (p - omega * v)
        u = jnp.where(first, minv * p_new, sh)
        w = matvec(u)
        # phase 0: w = v
        alpha_n = safe(rho_new, _dot(r_hat, w))
        s_n = r - alpha_n * w
        # phase 1: w = t
        omega_n = safe(_dot(w, s), _dot(w, w))
        r_n = s - omega_n * w
        x_n = jnp.where(first, x + alpha_n * u, x + omega_n * sh)
        rn = jnp.sqrt(_dot(r_n, r_n))
        better = ~first & (rn < rn_best)
        return (
            x_n,
            jnp.where(first, r, r_n),
            r_hat,
            jnp.where(first, p_new, p),
            jnp.where(first, w, v),
            jnp.where(first, s_n, s),
            jnp.where(first, minv * s_n, sh),
            jnp.where(first, rho_new, rho),
            jnp.where(first, alpha_n, alpha),
            jnp.where(first, omega, omega_n),
            k + (~first).astype(jnp.int32),
            1 - phase,
            jnp.where(better, x_n, x_best) if best else x_best,
            jnp.where(better, rn, rn_best) if best else rn_best,
        )

    out = jax.lax.while_loop(cond, body, init)
    if best:
        return out[12], out[10], out[13]
    return out[0], out[10], jnp.sqrt(_dot(out[1], out[1]))


# --------------------------------------------------------------------------- the step


def line_search(res, z, dz, r, max_move=jnp.inf):
    """The step alpha dz along the Newton direction: :func:`search` without the residual."""
    return search(res, z, dz, r, max_move)[0]


def search(res, z, dz, r, max_move=jnp.inf):
    """(alpha dz, R(z + alpha dz)): the step alpha dz along the Newton direction dz from z
    (residual r = R(z)): a line search on the step's energy E (R = -grad E: module docstring),
    whose slope along the line is phi'(a) = -R(z + a dz) . dz. The tension rule, contacts that
    open and contacts that form are kinks of R but E stays convex and C1 across them (each
    contact's energy is the integral of max(f, 0)), so phi' is continuous and increasing: alpha
    = 1 when phi'(1) <= 0 (the full step does not overshoot the minimum), else the root of phi'
    in (0, 1) by regula falsi (Illinois), stopped at |phi'| <= SLOPE |phi'(0)| or after
    LINE_SEARCH evaluations. A search on |R|_2 instead (the earlier rule) stalls where a step
    crosses a kink: |R|_2 jumps there although E decreases (measured: the 100-sphere compression
    test with spin, Newton stuck at 1e-5 of the load while the full step changed two contacts).
    Where dz is not a descent direction (phi'(0) >= 0: an inexact BiCGStab solve of a
    non-symmetric tangent) it backtracks instead: alpha = 1, 1/2, ... (at most 2^-LINE_SEARCH),
    the first to lower |R|_2 by the Armijo margin (the last tried otherwise). The residual at
    the accepted point is the last one evaluated: Newton's next convergence check reuses it (one
    residual fewer per Newton iteration).

    Both rules run in one loop with one residual evaluation in its body (the residual is the
    bulk of the step's program: every copy of it is compiled again).

    ``max_move`` (m): the search runs on [0, a_max], a_max = min(1, max_move / max|dz|), so no
    unknown moves more than that per Newton iteration. Where a contact is about to form (or
    every contact of the lattice at t = 0 is touching) the tangent does not see it, and dz moves
    the free body by load / regularisation, far beyond the contact: the cap keeps such an
    iterate inside the neighbour list's skin and away from bodies it does not touch."""
    dtype = z.dtype
    big = jnp.max(jnp.abs(dz))
    dz = dz * jnp.minimum(1.0, max_move / jnp.where(big > 0, big, 1.0))
    g0 = -_dot(r, dz)
    r2 = jnp.sqrt(_dot(r, r))
    descent = g0 < 0

    def cond(c):
        _, _, _, _, a, g, _, i, _, n = c
        full = (i == 1) & (g <= 0)  # the full step stays short of the minimum: take it
        falsi = ~full & (jnp.abs(g) > SLOPE * jnp.abs(g0)) & (i < LINE_SEARCH)
        armijo = ~(n < (1.0 - 1e-4 * a) * r2) & (i <= LINE_SEARCH)
        return (i == 0) | jnp.where(descent, falsi, armijo)

    def body(c):
        lo, g_lo, hi, g_hi, a, _, _, i, side, _ = c
        w = hi - lo
        a_f = lo - g_lo * w / jnp.where(jnp.isfinite(g_hi), g_hi - g_lo, jnp.inf)
        a_f = jnp.where(jnp.isfinite(g_hi), a_f, 0.5 * (lo + hi))
        a_f = jnp.clip(a_f, lo + 0.01 * w, hi - 0.01 * w)
        a = jnp.where(i == 0, 1.0, jnp.where(descent, a_f, 0.5 * a))
        ra = res(z + a * dz)
        s = -_dot(ra, dz)
        g = jnp.where(jnp.isfinite(s), s, jnp.inf)  # a non-finite residual: overshoot
        right = g > 0
        # Illinois: halve the kept end's slope when the same end moved twice in a row
        g_lo_n = jnp.where(right & (side > 0), 0.5 * g_lo, g)
        g_hi_n = jnp.where(~right & (side < 0), 0.5 * g_hi, g)
        first = i == 0  # the full step: the bracket's right end
        lo = jnp.where(right | first, lo, a)
        g_lo = jnp.where(first, g_lo, jnp.where(right, g_lo_n, g))
        hi = jnp.where(right | first, a, hi)
        g_hi = jnp.where(right | first, g, g_hi_n)
        side = jnp.where(first, 0, jnp.where(right, 1, -1)).astype(jnp.int32)
        return lo, g_lo, hi, g_hi, a, g, ra, i + 1, side, jnp.sqrt(_dot(ra, ra))

    zero, one, inf = (jnp.asarray(v, dtype) for v in (0.0, 1.0, jnp.inf))
    i0 = jnp.zeros((), jnp.int32)
    init = (zero, g0, one, inf, one, inf, r, i0, i0, inf)
    _, _, _, _, a, _, ra, _, _, _ = jax.lax.while_loop(cond, body, init)
    return a * dz, ra


def _step_coeffs(scene, prep, dt_n):
    """``prep`` with the creep coefficients of a step of ``dt_n`` (growing grids only)."""
    if scene.dt_growth == 1.0:
        return prep

    def c(p, uniform=True):
        if p is None or (scene.heterogeneous and not uniform):
            return p
        return creep.coefficients(p, dt_n, scene.scheme)

    return prep._replace(
        normal=c(prep.normal, False),
        shear=c(prep.shear, False),
        wall_normal=c(prep.wall_normal),
        wall_shear=c(prep.wall_shear),
    )


def make_step(scene, parts):
    """``step(prepared, system) -> system``: one quasi-static step (module docstring)."""
    check_scene(scene)
    dim, p_count = scene.dim, scene.n
    walls = scene.walls
    n_x, n_r, n_w = _sizes(scene)
    ctrl = _controlled(walls)
    ctrl_w = np.asarray([w for w, _ in ctrl], int)
    ctrl_c = np.asarray([c for _, c in ctrl], int)
    ctrl_mask = np.asarray([w.controlled for w in walls], bool) if walls else None
    # a length scale of the rotation unknowns and of the gap of contacts about to form: static
    # (the scene's mean radius; in a batch of packings, the first member's), not the state's
    r_ref = float(np.mean(scene.radius))
    f_ref = reference_load(scene)
    tol_abs = scene.tolerance * f_ref
    krylov = bicgstab if scene.shear else pcg
    # the implicit-derivative solves: BiCGStab keeps its best iterate (see :func:`bicgstab`)
    tangent_krylov = functools.partial(bicgstab, best=True) if scene.shear else pcg
    # ... with the tolerance and regularisation tied to time.tolerance where it needs them (shear:
    # the rolling modes); normal-only scenes (CG) keep TANGENT_RTOL and TANGENT_REG
    tol = float(scene.tolerance) if scene.shear else 0.0
    tangent_rtol = max(TANGENT_RTOL, TANGENT_FRACTION * tol)
    tangent_reg = max(TANGENT_REG, min(REG, TANGENT_REG_TOL * tol))
    gravity = None if scene.gravity is None else np.asarray(scene.gravity, float)
    fade = FADE * r_ref if scene.shear and FADE > 0 else None

    def split(z):
        dx = z[:n_x].reshape(p_count, dim)
        dth = None
        if n_r:
            r = z[n_x : n_x + n_r] / r_ref
            dth = r.reshape(p_count, 3) if dim == 3 else r
        return dx, dth, z[n_x + n_r :]

    def moved_walls(wst, dw, dt_n):
        """Walls at the end of the step: controlled components moved by ``dw``, the others by
        their prescribed velocity; velocity = increment / dt_n."""
        inc = dt_n * wst.velocity
        if n_w:
            inc = jnp.where(ctrl_mask, inc.at[ctrl_w, ctrl_c].set(dw), inc)
        return wst._replace(origin=wst.origin + inc, velocity=inc / dt_n)

    def touching(prep, sys, nbrs, cs, dt_n):
        """The contacts touching (overlap >= 0) at the start of the step, (S, P) and (W, P):
        only those get a shear increment in it. A contact that closes a gap within the step
        starts at rest in shear (its tangential motion before touching is not its own), so its
        shear force grows from zero with the overlap, as its normal force does: the residual
        stays continuous where a contact forms (with the whole step's tangential increment it
        jumped there, and Newton stalled at the jump: the 100-sphere compression test with
        spin, contacts forming in the ramp). The explicit step's dt makes the difference
        negligible there; it keeps its rule."""
        zero = jnp.zeros_like(sys.pos)
        w0 = None if sys.omega is None else jnp.zeros_like(sys.omega)
        rad = sys.particles.radius
        pf0 = parts.particle_forces(prep, cs, nbrs, rad, sys.pos, None, zero, w0, dt_n)
        touch_w = None
        if walls:
            touch_w = wl.geometry(walls, sys.walls, sys.pos.T, rad)[0] >= 0
        return pf0.overlap >= 0, touch_w

    def evaluate(prep, sys, nbrs, cs, touch, z, dt_n, t_new):
        """Every force of the state ``z``: (residual R (flat, N), particle forces, wall
        results, walls)."""
        dx, dth, dw = split(z)
        pos = parts.wrap(sys.pos + dx)
        w = None if dth is None else dth / dt_n
        bodies = sys.particles
        pf = parts.particle_forces(
            prep, cs, nbrs, bodies.radius, pos, None, dx / dt_n, w, dt_n, touch[0], fade
        )
        force, torque, wall = pf.force, pf.torque, None
        wst, wf = None, None
        if walls:
            wst = moved_walls(sys.walls, dw, dt_n)
            force, torque, wcs, wst, wf, rw, geo = parts.wall_forces(
                prep, sys.wall_contacts, wst, pf, dt_n, touch[1], fade
            )
            wall = (wcs, wf, rw, geo)
        f = force.T  # (P, dim)
        mass = bodies.mass[:, None]
        if gravity is not None:
            f = f + mass * jnp.asarray(gravity, f.dtype)
        if scene.qs_inertia:  # backward Euler: m (v' - v) / dt with v' = dx / dt
            f = f - mass * (dx / dt_n - sys.vel) / dt_n
        parts_r = [f.reshape(-1)]
        if n_r:
            tq = torque.T if dim == 3 else torque
            if scene.qs_inertia:
                inertia = bodies.inertia
                inertia = inertia[:, None] if dim == 3 else inertia
                tq = tq - inertia * (dth / dt_n - sys.omega) / dt_n
            parts_r.append(tq.reshape(-1) / r_ref)
        if n_w:
            load = jnp.asarray([w.load for w in walls], f.dtype)
            factor = load_factor(t_new, scene.load_ramp, scene.load_history)
            parts_r.append((load * factor + wf)[ctrl_w, ctrl_c])
        return jnp.concatenate(parts_r), pf, f, torque, wall, wst, pos

    def near_contacts(prep, pf, wall):
        """The contacts about to form (overlap in (-GAP r, 0]), as their normal step stiffness
        (S, P) and (W, P), 0 elsewhere: counted in the Jacobi diagonal (preconditioner and the
        regularisation's scale: at the lattice's first step every contact is touching and the
        exact diagonal is zero), never in the operator: there their spring held a pair that had
        to close apart (Newton stalled at 1e-5 of the load, 100 spheres with spin). Not the
        contacts in
        tension (overlapping, element force < 0, applied force 0): counting those too made
        Newton converge linearly (100 spheres, compression: 20 systems per step instead of
        1-4) where the exact tangent with the line search converges in a few."""
        dtype = pf.force.dtype
        gap = -GAP * r_ref
        valid = pf.partner < p_count
        kn = creep.step_stiffness(pf.coeffs_n)
        near = (valid & ~pf.active & (pf.overlap > gap)).astype(dtype) * kn
        near_w = None
        if walls:
            ov = wall[3][0]
            kw = creep.step_stiffness(prep.wall_normal)
            near_w = ((ov <= 0) & (ov > gap)).astype(dtype) * kw
        return jax.lax.stop_gradient(near), jax.lax.stop_gradient(near_w)

    def jacobi(prep, pf, wall, near, near_w, dt_n, bodies, nbrs):
        """Diagonal (flat, N/m) of -J from the contacts' step stiffnesses and normals (the
        contacts about to form counted with their normal stiffness); ``bodies``: the state's
        :class:`dem_jax.simulate.Particles` (the inertia terms); ``nbrs``: the list, whose
        half list's pairs count for the partners too (:func:`dem_jax.neighbors.slot_sum`)."""
        dtype = pf.force.dtype
        kn = creep.step_stiffness(pf.coeffs_n)
        kt = creep.step_stiffness(pf.coeffs_t) if scene.shear else 0.0
        act = pf.active.astype(dtype)
        n = pf.normal  # (dim, S, P)
        d_x = jnp.stack(
            [
                slot_sum(act * (kn * n[c] ** 2 + kt * (1 - n[c] ** 2)) + near * n[c] ** 2, nbrs)
                for c in range(dim)
            ]
        )
        d_r = None
        if n_r:
            arm2 = (pf.radius / r_ref) ** 2
            if dim == 3:
                d_r = jnp.stack(
                    [slot_sum(act * kt * (1 - n[c] ** 2), nbrs) * arm2 for c in range(3)]
                )
            else:
                d_r = slot_sum(act * kt, nbrs) * arm2
        d_w = None
        if walls:
            rw = wall[2]
            wact = (rw.state.delta > 0).astype(dtype)  # (W, P)
            kwn = creep.step_stiffness(prep.wall_normal)
            kwt = creep.step_stiffness(prep.wall_shear) if scene.shear else 0.0
            nrm = np.asarray([w.normal for w in walls], float)  # (W, dim), static
            per = [
                wact * (kwn * nrm[:, c, None] ** 2 + kwt * (1 - nrm[:, c, None] ** 2))
                + near_w * nrm[:, c, None] ** 2
                for c in range(dim)
            ]
            d_x = d_x + jnp.stack([jnp.sum(p, 0) for p in per])
            if n_r:
                arm2 = (pf.radius / r_ref) ** 2
                if dim == 3:
                    d_r = (
                        d_r
                        + jnp.stack(
                            [jnp.sum(wact * kwt * (1 - nrm[:, c, None] ** 2), 0) for c in range(3)]
                        )
                        * arm2
                    )
                else:
                    d_r = d_r + jnp.sum(wact * kwt, 0) * arm2
            if n_w:
                d_w = jnp.stack([jnp.sum(per[c][w]) for w, c in ctrl])
        if scene.qs_inertia:
            d_x = d_x + bodies.mass[None, :] / dt_n**2
            if n_r:
                d_r = d_r + bodies.inertia / (r_ref * dt_n) ** 2
        pieces = [d_x.T.reshape(-1)]
        if n_r:
            pieces.append((d_r.T if dim == 3 else d_r).reshape(-1))
        if n_w:
            pieces.append(d_w)
        d = jnp.concatenate(pieces)
        mean = jnp.sum(d) / jnp.maximum(jnp.sum(d > 0), 1)
        reg = REG * mean
        return jax.lax.stop_gradient(d + reg), jax.lax.stop_gradient(reg)

    def problem(prep, sys):
        """The step's equilibrium problem at ``sys``: the pieces :func:`step` solves."""
        st = sys.solver
        dtype = sys.pos.dtype
        dt_n = dt_at(scene.dt, scene.dt_growth, scene.dt_max, st.step)
        dt_n = jnp.asarray(dt_n, dtype)
        prep_n = _step_coeffs(scene, prep, dt_n)
        t_new = sys.time + dt_n
        z0 = st.increment * (dt_n / st.dt)  # warm start: the last increment, rescaled
        pos_pred = parts.wrap(sys.pos + split(z0)[0])
        # rebuilt at the prediction with a margin: the solution may move REBUILD_MARGIN x skin
        # beyond it before it leaves the list (failure 3); at the explicit engine's 0.5 x skin
        # a prediction just short of the trigger and a solution just past it fail the step
        # (measured with a linearly extrapolated warm start, not kept: the 100-sphere test at
        # step 236)
        nbrs, cs = parts.maybe_rebuild(
            pos_pred, sys.nbrs, sys.contacts, sys.particles.radius, 0.5 - REBUILD_MARGIN
        )
        touch = touching(prep_n, sys, nbrs, cs, dt_n)

        def residual(z):
            return evaluate(prep_n, sys, nbrs, cs, touch, z, dt_n, t_new)[0]

        def operator_at(z, lin):
            """(Newton operator, inverse Jacobi diagonal, reg) at the iterate z with the
            linearised residual ``lin``: reg v - J v; the contacts about to form
            (:func:`near_contacts`) enter the preconditioner only."""
            _, pf, _, _, wall, _, _ = evaluate(prep_n, sys, nbrs, cs, touch, z, dt_n, t_new)
            near, near_w = near_contacts(prep_n, pf, wall)  # preconditioner only
            diag, reg = jacobi(prep_n, pf, wall, near, near_w, dt_n, sys.particles, nbrs)

            def op(v):
                return reg * v - lin(v)

            return op, 1.0 / diag, reg

        def evaluate_at(z):
            return evaluate(prep_n, sys, nbrs, cs, touch, z, dt_n, t_new)

        def residual_aux(z):
            """(R(z), (inverse Jacobi diagonal, reg)): the residual with the preconditioner of
            :func:`operator_at` from the same evaluation (``jax.linearize(..., has_aux=True)``:
            one residual per Newton system instead of two)."""
            r, pf, _, _, wall, _, _ = evaluate(prep_n, sys, nbrs, cs, touch, z, dt_n, t_new)
            near, near_w = near_contacts(prep_n, pf, wall)
            diag, reg = jacobi(prep_n, pf, wall, near, near_w, dt_n, sys.particles, nbrs)
            return r, (1.0 / diag, reg)

        return Problem(
            residual, operator_at, z0, prep_n, nbrs, cs, dt_n, t_new, evaluate_at, residual_aux
        )

    def step(prep, sys):
        st = sys.solver
        dtype = sys.pos.dtype
        pb = problem(prep, sys)
        residual, operator_at, z0 = pb.residual, pb.operator_at, pb.z0
        nbrs, dt_n, t_new = pb.nbrs, pb.dt, pb.time

        def newton(res, z_init):
            """Semi-smooth Newton from z_init; the carry holds R at the iterate (the line
            search's last residual), so a converged iterate costs no linearisation."""

            def cond(c):
                return ~c[5] & (c[2] < scene.max_newton + 1)

            def body(c):
                z, r, evals, kry, _, _ = c
                rn = jnp.max(jnp.abs(r))
                conv = rn <= tol_abs
                last = evals >= scene.max_newton

                def solve(_):
                    r_l, lin, (minv, reg) = jax.linearize(pb.residual_aux, z, has_aux=True)
                    r2 = jnp.sqrt(_dot(r_l, r_l))
                    atol = jnp.maximum(ETA * r2, 0.5 * tol_abs)  # inexact Newton
                    dz, k, _ = krylov(lambda v: reg * v - lin(v), r_l, minv, atol, scene.max_krylov)
                    step, r_new = search(res, z, dz, r_l, MOVE * scene.skin)
                    return z + step, r_new, k

                keep = (z, r, jnp.zeros((), jnp.int32))
                z, r, k = jax.lax.cond(conv | last, lambda _: keep, solve, None)
                return z, r, evals + 1, kry + k, rn, conv

            i0 = jnp.zeros((), jnp.int32)
            init = (z_init, res(z_init), i0, i0, jnp.asarray(jnp.inf, dtype), jnp.zeros((), bool))
            z, _, evals, kry, rn, conv = jax.lax.while_loop(cond, body, init)
            # aux as floats: custom_root's JVP gives its aux float tangents, which integer or
            # boolean aux (float0 tangents) would fail (jacfwd: "Custom JVP rule must produce
            # primal and tangent outputs with corresponding shapes and dtypes")
            aux = jnp.stack([evals - 1, kry, conv]).astype(dtype)
            return z, (aux, rn)

        def tangent_solve(g, y):
            # preconditioner and regularisation of the implicit derivative (exact tangent): the
            # Newton preconditioner at the warm start (its contacts about to form count: at the
            # lattice's first step every contact is touching and the exact diagonal is zero);
            # built here, so that only a differentiated program carries it
            _, minv_t, reg_t = operator_at(z0, lambda v: v)
            reg_t = reg_t * (tangent_reg / REG)

            def sol(mv, b):
                atol = tangent_rtol * jnp.sqrt(_dot(b, b))
                op = lambda v: reg_t * v - mv(v)  # noqa: E731
                return -tangent_krylov(op, b, minv_t, atol, scene.max_krylov)[0]

            return jax.lax.custom_linear_solve(g, y, sol, sol)

        z, (aux, rn) = jax.lax.custom_root(residual, z0, newton, tangent_solve, has_aux=True)
        aux, rn = jax.lax.stop_gradient(aux), jax.lax.stop_gradient(rn)
        newton_n, kry = aux[0].astype(jnp.int32), aux[1].astype(jnp.int32)
        conv = aux[2] > 0.5
        _, pf, f, torque, wall, wst, pos = pb.evaluate(z)

        dx, dth, _ = split(z)
        d = parts.disp(nbrs.ref_pos, pos)
        stale = jnp.max(jnp.sum(d * d, axis=-1)) > (0.5 * scene.skin) ** 2
        rel = rn / f_ref
        code = jnp.where(~jnp.isfinite(rn), 2, jnp.where(~conv, 1, jnp.where(stale, 3, 0))).astype(
            jnp.int32
        )
        first = (st.failure == 0) & (code > 0)
        solver = SolverState(
            st.step + 1,
            dt_n,
            z,
            newton_n,
            kry,
            st.krylov_total + kry,
            rel,
            jnp.where(first, code, st.failure),
            jnp.where(first, st.step, st.failed_step),
            jnp.where(first, t_new, st.failed_time),
            jnp.where(first, rel, st.failed_residual),
        )
        wcs, wf = (None, None) if wall is None else wall[:2]
        omega = None if dth is None else dth / dt_n
        tq = None if torque is None else (torque.T if dim == 3 else torque)
        return sys._replace(
            pos=pos,
            vel=dx / dt_n,
            force=f,
            omega=omega,
            torque=tq,
            contacts=pf.result.state,
            wall_contacts=wcs,
            walls=wst,
            wall_force=wf,
            nbrs=nbrs,
            time=t_new,
            solver=solver,
        )

    step.problem = problem  # for tests and probes
    return step


# --------------------------------------------------------------------------- records, checks


def check(system) -> None:
    """Raise :class:`ConvergenceError` if a quasi-static step of ``system`` (concrete) failed;
    no-op for the explicit integrator."""
    st = system.solver
    if st is None:
        return
    code = int(np.max(np.asarray(st.failure)))
    if code == 0:
        return
    i = int(np.argmax(np.asarray(st.failure).reshape(-1) > 0))
    step = int(np.asarray(st.failed_step).reshape(-1)[i])
    t = float(np.asarray(st.failed_time).reshape(-1)[i])
    r = float(np.asarray(st.failed_residual).reshape(-1)[i])
    raise ConvergenceError(
        f"quasi-static step {step} (t = {t:.6g} s) failed: {FAILURES[code]}; residual "
        f"{r:.3g} x the applied load (time.tolerance). Raise time.max_newton / "
        "time.max_krylov or time.tolerance, or lower time.dt"
    )


def measure(system) -> dict:
    """Traced per-record solver values (a scene's ``measure`` adds them when ``solver`` is set):
    ``solver_krylov_total`` (cumulative Krylov iterations), ``solver_newton`` (Newton systems of
    the record's last step) and ``solver_residual`` (its max |R| / applied load)."""
    st = system.solver
    return {
        "solver_krylov_total": st.krylov_total,
        "solver_newton": st.newton,
        "solver_residual": st.residual,
    }


def creep_records(rec: dict, record_every: int) -> dict:
    """The ``/creep`` solver datasets from the records of :func:`measure` (host side):
    ``solver_iterations`` (mean Krylov iterations per step over each record interval),
    ``newton_iterations`` and ``residual`` (relative to the applied load). Empty for the
    explicit integrator."""
    if "solver_krylov_total" not in rec:
        return {}
    total = np.asarray(rec["solver_krylov_total"], float)
    per = np.diff(np.concatenate([[0.0], total])) / record_every
    return {
        "solver_iterations": per,
        "newton_iterations": np.asarray(rec["solver_newton"]),
        "residual": np.asarray(rec["solver_residual"]),
    }
