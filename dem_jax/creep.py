"""Multi-element viscoelastic contact law: N Kelvin units in series with one Maxwell unit.

Physics (Shimizu, Ito & Sadakane; summary in docs/creep_model.md). One force f passes through
every unit and the displacements add up (eq. 13):

    u = sum_i u_Ki + u_M  (13),   f = k_Ki u_Ki + c_Ki du_Ki/dt  (1),
    du_M/dt = (df/dt)/k_M + f/c_M  (10)

Sign convention: ``u`` is the displacement imposed on the contact (normal: the overlap, > 0 when
compressed; shear: the tangential displacement vector) and ``f`` is the force the element
carries in the direction of ``u``. In the DEM the reaction on a particle is ``-f`` along the
shear displacement (eq. 17 is eq. 16 written for that reaction); here everything is ``f``.

Three schemes share one interface, ``state, f = step(coeffs, state, du)``:

* ``"trapezoid"``: the paper's recurrence, eqs. (16) and (5), second order in dt. When
  dt > 2 c_Ki/k_Ki the factor B_i/A_i is negative and the response rings from step to step
  (see :func:`ringing_units`).
* ``"exponential"``: exact integration of the (N+1)-dimensional linear ODE of the element for a
  displacement that is linear within each step, through the eigen-decomposition of its state
  matrix (similar to a symmetric negative semi-definite one). Exact at any dt, never rings.
* ``"linear"``: a plain spring k parallel to a dashpot c (:class:`LinearParams`), the model of the
  earlier pin-machine study, f = k u + c du/dt with du/dt = du/dt over the step.

Units are SI throughout: k in N/m, c in N s/m, u in m, f in N, t and dt in s.

Under ``jit``/``grad`` tracing the parameter checks of :func:`validate` cannot see values and are
skipped: a traced non-positive stiffness gives NaN or a growing response, not an error. Validate
concrete parameters at the boundary (config load, :func:`coefficients` called outside jit).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

SCHEMES = ("trapezoid", "exponential", "linear")


def _as_array_if_seq(x):
    return np.asarray(x, dtype=float) if isinstance(x, list | tuple) else x


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CreepParams:
    """Parameters of one N-Kelvin + Maxwell element (a PyTree; leaves may carry a batch axis).

    Attributes:
      k_maxwell: Maxwell spring, N/m, shape ``(...)``.
      c_maxwell: Maxwell dashpot, N s/m, shape ``(...)``.
      k_kelvin: Kelvin springs, N/m, shape ``(..., N)``; N >= 1 is static (the last axis).
      c_kelvin: Kelvin dashpots, N s/m, shape ``(..., N)``.
    """

    k_maxwell: jax.Array
    c_maxwell: jax.Array
    k_kelvin: jax.Array
    c_kelvin: jax.Array

    def __post_init__(self):
        for name in ("k_kelvin", "c_kelvin"):
            object.__setattr__(self, name, _as_array_if_seq(getattr(self, name)))

    @property
    def n_kelvin(self) -> int:
        return int(np.shape(self.k_kelvin)[-1])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LinearParams:
    """A linear spring (k, N/m) parallel to a dashpot (c, N s/m); leaves shape ``(...)``."""

    k: jax.Array
    c: jax.Array

    n_kelvin = 1  # the state slot holds the total displacement


class CreepState(NamedTuple):
    """State of one element between steps.

    f: force carried, N, shape ``()`` (normal) or ``(d,)`` (shear vector).
    u_k: Kelvin displacements, m, shape ``(N,)`` or ``(N, d)``; for the linear scheme ``(1,)`` /
      ``(1, d)`` holding the total displacement.
    """

    f: jax.Array
    u_k: jax.Array


class TrapezoidCoeffs(NamedTuple):
    """Step coefficients of eqs. (16)/(5).

    f' = inv_c (du - sum g u_K - d f);  u_K' = a u_K + h (f' + f).
    inv_c = 1/C, d = D (shape ``(...)``); a = B/A, g = B/A - 1, h = dt/(2 c_K A)
    (shape ``(..., N)``).
    """

    inv_c: jax.Array
    d: jax.Array
    g: jax.Array
    a: jax.Array
    h: jax.Array


class ExponentialCoeffs(NamedTuple):
    """Exact one-step map x' = phi x + psi du of the state x = (f, u_K1..u_KN).

    phi: shape ``(..., N+1, N+1)``; psi: shape ``(..., N+1)`` (N/m in row 0, dimensionless below).
    """

    phi: jax.Array
    psi: jax.Array


class LinearCoeffs(NamedTuple):
    """f' = k u' + c_dt du with c_dt = c/dt (N/m)."""

    k: jax.Array
    c_dt: jax.Array


Coeffs = TrapezoidCoeffs | ExponentialCoeffs | LinearCoeffs


# --------------------------------------------------------------------------- validation


def _concrete(x) -> np.ndarray | None:
    if isinstance(x, jax.core.Tracer):
        return None
    return np.asarray(x, dtype=float)


def validate(params: CreepParams | LinearParams, dt: float | None = None) -> None:
    """Raise ``ValueError`` naming the parameter if a concrete value is non-physical.

    Checks: every k and c finite and > 0, k_kelvin and c_kelvin of equal length N >= 1, dt > 0.
    Traced values are skipped (see module docstring).
    """
    if dt is not None:
        d = _concrete(dt)
        if d is not None and not (np.all(np.isfinite(d)) and np.all(d > 0)):
            raise ValueError(f"time step dt must be finite and > 0, got {dt!r}")
    fields = dataclasses.fields(params)
    for fld in fields:
        v = _concrete(getattr(params, fld.name))
        if v is None:
            continue
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{fld.name} must be finite, got {v!r}")
        if not np.all(v > 0):
            raise ValueError(f"{fld.name} must be > 0 (SI units), got {v!r}")
    if isinstance(params, CreepParams):
        sk, sc = np.shape(params.k_kelvin), np.shape(params.c_kelvin)
        if len(sk) == 0 or sk[-1] < 1:
            raise ValueError(f"k_kelvin needs at least one Kelvin unit (a list), got shape {sk}")
        if sk != sc:
            raise ValueError(
                f"k_kelvin has shape {sk} but c_kelvin has shape {sc}; they must match"
            )


def ringing_units(params: CreepParams, dt: float) -> list[str]:
    """Why the trapezoid rings (a mode changes sign each step) at this dt; empty if it does not.

    The recurrence (16)/(5) is the trapezoidal rule for the element ODE dx/dt = M x + b du/dt
    (x = (f, u_K1..u_KN), see :func:`exponential_coefficients`). A mode of M with eigenvalue
    -1/tau is multiplied each step by (1 - dt/(2 tau)) / (1 + dt/(2 tau)), negative exactly when
    dt/tau > 2. So the trapezoid rings iff dt |lambda_min(M)| > 2, and the list is empty iff it
    does not. The labels name the unit responsible where one alone suffices:

    * ``"kelvin[i] (dt/tau = r)"``: r = dt k_Ki/c_Ki > 2, i.e. B_i/A_i < 0;
    * ``"maxwell (dt/tau = r)"``: r = dt k_M (1/c_M + sum_i 1/(A_i c_Ki)) > 2, i.e. D > 0: the force
      recurrence -D/C < 0 (the Maxwell spring discharging through all the dashpots);
    * ``"element (dt/tau = r)"``: neither alone, but the coupled fastest mode rings,
      r = dt |lambda_min(M)| > 2 (e.g. k_M = k_K = c_K = 1, c_M -> inf, 1 < dt <= 2).

    Concrete parameters only (a batch reports its worst member).
    """
    km = np.asarray(params.k_maxwell, float)
    cm = np.asarray(params.c_maxwell, float)
    kk = np.atleast_1d(np.asarray(params.k_kelvin, float))
    ck = np.atleast_1d(np.asarray(params.c_kelvin, float))
    out = []
    ratio = dt * kk / ck
    for i in range(kk.shape[-1]):
        r = np.max(ratio[..., i])
        if r > 2.0:
            out.append(f"kelvin[{i}] (dt/tau = {r:.3g})")
    r_force = dt * km * (1.0 / cm + np.sum(1.0 / (ck + 0.5 * dt * kk), axis=-1))  # 2 D k_M + 2
    if np.max(r_force) > 2.0:
        out.append(f"maxwell (dt/tau = {np.max(r_force):.3g})")
    if not out:
        # Z = dt S^-1 M S, symmetric (as in _exp_coeffs); its eigenvalues are dt * eig(M).
        n = kk.shape[-1]
        batch = np.broadcast_shapes(km.shape, cm.shape, kk.shape[:-1], ck.shape[:-1])
        z = np.zeros(batch + (n + 1, n + 1))
        z[..., 0, 0] = -dt * km * (1.0 / cm + np.sum(1.0 / ck, axis=-1))
        z[..., 0, 1:] = z[..., 1:, 0] = dt * np.sqrt(km[..., None] * kk) / ck
        z[..., np.arange(1, n + 1), np.arange(1, n + 1)] = -dt * kk / ck
        r_mode = float(np.max(-np.linalg.eigvalsh(z)[..., 0]))
        if r_mode > 2.0:
            out.append(f"element (dt/tau = {r_mode:.3g})")
    return out


# --------------------------------------------------------------------------- coefficients


def trapezoid_coefficients(p: CreepParams, dt) -> TrapezoidCoeffs:
    """Coefficients of eqs. (16)/(5) in a form that stays finite for dt/tau up to 1e6 and beyond."""
    kk, ck = jnp.asarray(p.k_kelvin), jnp.asarray(p.c_kelvin)
    km, cm = jnp.asarray(p.k_maxwell), jnp.asarray(p.c_maxwell)
    denom = 2.0 * ck + dt * kk  # = 2 c A
    h = dt / denom  # dt / (2 c A)
    a = (2.0 * ck - dt * kk) / denom  # B / A
    g = -2.0 * kk * h  # B / A - 1
    s = jnp.sum(h, axis=-1)
    c_big = s + 1.0 / km + 0.5 * dt / cm
    d_big = s - 1.0 / km + 0.5 * dt / cm
    return TrapezoidCoeffs(inv_c=1.0 / c_big, d=d_big, g=g, a=a, h=h)


def _phi1(z):
    """(e^z - 1)/z for z <= 0, finite and differentiable at z = 0."""
    small = jnp.abs(z) < 1e-4
    zs = jnp.where(small, -1.0, z)
    return jnp.where(small, 1.0 + z / 2.0 + z * z / 6.0, jnp.expm1(zs) / zs)


def exponential_coefficients(p: CreepParams, dt) -> ExponentialCoeffs:
    """Exact step map of the element ODE dx/dt = M x + b v, v = du/dt constant in the step.

    x = (f, u_K1..u_KN):  df/dt = k_M (v - f/c_M - sum_i (f - k_i u_i)/c_i),
                          du_i/dt = (f - k_i u_i)/c_i.
    With S = diag(1, 1/sqrt(k_M k_i)), S^-1 M S is symmetric; its eigenvalues (clamped to <= 0, the
    physical sign, against round-off) give phi = exp(M dt) and psi = phi1(M dt) b dt / dt.
    """
    kk, ck = jnp.asarray(p.k_kelvin), jnp.asarray(p.c_kelvin)
    km, cm = jnp.asarray(p.k_maxwell), jnp.asarray(p.c_maxwell)
    return _exp_coeffs(km, cm, kk, ck, dt)


def _exp_coeffs(km, cm, kk, ck, dt):
    if km.ndim or cm.ndim or kk.ndim > 1:
        batch = jnp.broadcast_shapes(km.shape, cm.shape, kk.shape[:-1], ck.shape[:-1])
        n = kk.shape[-1]
        args = (
            jnp.broadcast_to(km, batch).reshape(-1),
            jnp.broadcast_to(cm, batch).reshape(-1),
            jnp.broadcast_to(kk, batch + (n,)).reshape(-1, n),
            jnp.broadcast_to(ck, batch + (n,)).reshape(-1, n),
        )
        phi, psi = jax.vmap(lambda a, b, c, d: _exp_coeffs(a, b, c, d, dt))(*args)
        return ExponentialCoeffs(phi.reshape(batch + phi.shape[1:]), psi.reshape(batch + (n + 1,)))
    n = kk.shape[-1]
    # symmetric, dimensionless generator Z = dt S^-1 M S
    z00 = -dt * km * (1.0 / cm + jnp.sum(1.0 / ck))
    z0i = dt * jnp.sqrt(km * kk) / ck
    zii = -dt * kk / ck
    z = jnp.zeros((n + 1, n + 1), dtype=z0i.dtype)
    z = z.at[0, 0].set(z00).at[0, 1:].set(z0i).at[1:, 0].set(z0i)
    z = z.at[jnp.arange(1, n + 1), jnp.arange(1, n + 1)].set(zii)
    lam, v = jnp.linalg.eigh(z)
    lam = jnp.minimum(lam, 0.0)
    phi_sym = (v * jnp.exp(lam)) @ v.T
    psi_sym = (v * _phi1(lam)) @ v[0]  # phi1(Z) e_0; b = k_M e_0 in the symmetric basis
    s = jnp.concatenate([jnp.ones((1,), z0i.dtype), 1.0 / jnp.sqrt(km * kk)])
    phi = s[:, None] * phi_sym / s[None, :]
    psi = s * psi_sym * km  # S phi1(Z) S^-1 (k_M e_0), S^-1 e_0 = e_0
    return ExponentialCoeffs(phi, psi)


def linear_coefficients(p: LinearParams, dt) -> LinearCoeffs:
    return LinearCoeffs(k=jnp.asarray(p.k), c_dt=jnp.asarray(p.c) / dt)


def coefficients(params: CreepParams | LinearParams, dt, scheme: str = "trapezoid") -> Coeffs:
    """Step coefficients for ``scheme``; compute once per (params, dt), reuse in every step.

    Validates concrete parameters (see :func:`validate`).
    """
    if scheme not in SCHEMES:
        raise ValueError(f"unknown contact scheme {scheme!r}; choose one of {SCHEMES}")
    validate(params, dt)
    if scheme == "linear":
        if not isinstance(params, LinearParams):
            raise TypeError("scheme 'linear' takes LinearParams(k, c)")
        return linear_coefficients(params, dt)
    if not isinstance(params, CreepParams):
        raise TypeError(f"scheme {scheme!r} takes CreepParams")
    if scheme == "trapezoid":
        return trapezoid_coefficients(params, dt)
    return exponential_coefficients(params, dt)


def step_stiffness(coeffs: Coeffs) -> jax.Array:
    """d f' / d du of one step (N/m): the stiffness the explicit integrator sees.

    1/C for the trapezoid, psi_0 for the exponential scheme (both <= k_M), k + c/dt for linear.
    """
    if isinstance(coeffs, TrapezoidCoeffs):
        return coeffs.inv_c
    if isinstance(coeffs, ExponentialCoeffs):
        return coeffs.psi[..., 0]
    return coeffs.k + coeffs.c_dt


# --------------------------------------------------------------------------- the step


def init_state(n_kelvin: int, dim: int | None = None, dtype=None) -> CreepState:
    """Element at rest: zero force and zero Kelvin displacement. dim=None for a scalar direction."""
    shape = () if dim is None else (dim,)
    return CreepState(jnp.zeros(shape, dtype), jnp.zeros((n_kelvin,) + shape, dtype))


def _sum_units(terms):
    """Sum of a short Python list of arrays, written out term by term.

    The unit count N is static and small (1..3 in practice). Written as ``jnp.sum`` over the unit
    axis or as ``tensordot``, the vmapped step compiles on XLA:CPU to a reduction or a tiny matrix
    product per contact, slower than these fused multiply-adds (benchmarks/bench_creep.py times
    the contact step: benchmarks/results/creep_throughput.md).
    """
    out = terms[0]
    for t in terms[1:]:
        out = out + t
    return out


def step(coeffs: Coeffs, state: CreepState, du) -> tuple[CreepState, jax.Array]:
    """Advance one element by one time step under the displacement increment ``du``.

    Args:
      coeffs: from :func:`coefficients` (unbatched: one contact; ``jax.vmap`` for many).
      state: :class:`CreepState` at step t.
      du: u^{t+1} - u^t, m, shape ``()`` or ``(d,)`` like ``state.f``.
    Returns:
      (state at t+1, force f^{t+1} in N).
    """
    f, u_k = state
    n = u_k.shape[0]
    if isinstance(coeffs, TrapezoidCoeffs):
        # Units and their coefficients taken apart once (unstack), not sliced per use: in reverse
        # mode each slice transposes to a zero-filled copy of the whole array, the unstack to one
        # stack (contacts.components; gradient_bench_lattice.md)
        u_k = jnp.unstack(u_k)
        a, g, h = (jnp.unstack(x, axis=-1) for x in (coeffs.a, coeffs.g, coeffs.h))
        # eq. (16): f' = (du - sum_i (B_i/A_i - 1) u_Ki - D f) / C
        rhs = _sum_units([du - coeffs.d * f] + [-g[i] * u_k[i] for i in range(n)])
        f_new = coeffs.inv_c * rhs
        # eq. (5), unit by unit: a coefficient broadcast over the unit axis would transpose (in
        # reverse mode) to a reduction over it, slow on XLA:CPU (gradient_bench_lattice.md)
        f_sum = f_new + f
        u_new = jnp.stack([a[i] * u_k[i] + h[i] * f_sum for i in range(n)])
    elif isinstance(coeffs, ExponentialCoeffs):
        x = [f, *jnp.unstack(u_k)]
        phi, psi = coeffs.phi, coeffs.psi
        # x' = phi x + psi du, the matrix-vector product written out row by row and column by
        # column (no broadcast over the unit axis: see the trapezoid's update)
        rows = [
            _sum_units([psi[..., r] * du] + [phi[..., r, j] * x[j] for j in range(n + 1)])
            for r in range(n + 1)
        ]
        f_new, u_new = rows[0], jnp.stack(rows[1:])
    else:
        u_new = u_k + du
        f_new = coeffs.k * u_new[0] + coeffs.c_dt * du
    return CreepState(f_new, u_new), f_new


def force_history(params, u, dt, scheme: str = "trapezoid") -> jax.Array:
    """Force carried under a displacement history, by ``lax.scan`` over :func:`step`.

    Args:
      params: :class:`CreepParams` (or :class:`LinearParams` for ``scheme="linear"``), unbatched.
      u: displacement history, m, shape ``(T+1,)`` or ``(T+1, d)``; u[0] is the state at rest.
      dt: step, s.
    Returns:
      f: N, same shape as ``u``, ``f[0] = 0``.
    """
    coeffs = coefficients(params, dt, scheme)
    # the usual promotion of u with the parameters (float32 u and float64 params give float64);
    # the scan carry must have the promoted dtype from the start
    dtype = jnp.result_type(jnp.asarray(u).dtype, *jax.tree_util.tree_leaves(coeffs))
    u = jnp.asarray(u, dtype)
    n = 1 if scheme == "linear" else params.n_kelvin
    state = init_state(n, None if u.ndim == 1 else u.shape[1], dtype)
    du = jnp.diff(u, axis=0)

    def body(s, d):
        return step(coeffs, s, d)

    _, f = jax.lax.scan(body, state, du)
    return jnp.concatenate([jnp.zeros_like(u[:1]), f], axis=0)


def displacement_history(params: CreepParams, f, dt, scheme: str = "trapezoid") -> jax.Array:
    """Force-driven form: displacement under a force history f (N, shape ``(T+1,)``).

    ``f[0]`` is applied at t = 0 with the instantaneous (Maxwell spring) response u[0] = f[0]/k_M,
    so a constant ``f`` gives u(t) = f J(t) (a creep test). Between samples f is linear in time.
    ``"trapezoid"`` uses eqs. (5) and (16) solved for du; ``"exponential"`` integrates each
    Kelvin unit exactly and the Maxwell unit exactly (both linear in f).
    """
    validate(params, dt)
    f = jnp.asarray(f)
    kk, ck = jnp.asarray(params.k_kelvin), jnp.asarray(params.c_kelvin)
    km, cm = jnp.asarray(params.k_maxwell), jnp.asarray(params.c_maxwell)
    if scheme == "trapezoid":
        c = trapezoid_coefficients(params, dt)
        c_big = 1.0 / c.inv_c

        def body(carry, ff):
            u, uk = carry
            f0, f1 = ff
            u1 = u + jnp.sum(c.g * uk) + c_big * f1 + c.d * f0
            return (u1, c.a * uk + c.h * (f1 + f0)), u1
    elif scheme == "exponential":
        z = dt * kk / ck
        e = jnp.exp(-z)
        p1 = _phi1(-z)  # (1 - e^-z)/z

        def body(carry, ff):
            u, uk = carry
            f0, f1 = ff
            uk1 = e * uk + (1.0 - e) / kk * f0 + (1.0 - p1) / kk * (f1 - f0)
            um = u - jnp.sum(uk)
            um1 = um + (f1 - f0) / km + 0.5 * dt * (f0 + f1) / cm
            u1 = um1 + jnp.sum(uk1)
            return (u1, uk1), u1
    else:
        raise ValueError(
            f"displacement_history: scheme must be 'trapezoid' or 'exponential', got {scheme!r}"
        )
    u0 = f[0] / km
    _, u = jax.lax.scan(body, (u0, jnp.zeros_like(kk * f[0])), (f[:-1], f[1:]))
    return jnp.concatenate([u0[None], u])


def compliance(params: CreepParams | LinearParams, t) -> jax.Array:
    """Analytic creep displacement per unit force held from t = 0, m/N (t >= 0, s).

    J(t) = 1/k_M + t/c_M + sum_i (1 - exp(-t k_i/c_i))/k_i; for LinearParams (1 - exp(-t k/c))/k.
    Broadcasts a batch of parameter sets against ``t`` when shapes allow.
    """
    t = jnp.asarray(t)
    if isinstance(params, LinearParams):
        return -jnp.expm1(-t * params.k / params.c) / params.k
    kk, ck = jnp.asarray(params.k_kelvin), jnp.asarray(params.c_kelvin)
    kelvin = -jnp.expm1(-t[..., None] * kk / ck) / kk
    return 1.0 / params.k_maxwell + t / params.c_maxwell + jnp.sum(kelvin, axis=-1)


# --------------------------------------------------------------------------- load histories

#: Gauss-Legendre points per smoothstep segment of :func:`history_response`.
SMOOTH_POINTS = 64


def compliance_form(params: CreepParams | LinearParams):
    """(J0, fluidity, J_i, tau_i) of J(t) = J0 + t fluidity + sum_i J_i (1 - exp(-t/tau_i)):
    1/k_M (m/N), 1/c_M (m/(N s)), 1/k_i (m/N, shape ``(..., N)``), c_i/k_i (s)."""
    if isinstance(params, LinearParams):
        k, c = jnp.asarray(params.k), jnp.asarray(params.c)
        return jnp.zeros_like(k), jnp.zeros_like(k), (1.0 / k)[..., None], (c / k)[..., None]
    kk, ck = jnp.asarray(params.k_kelvin), jnp.asarray(params.c_kelvin)
    return (
        1.0 / jnp.asarray(params.k_maxwell),
        1.0 / jnp.asarray(params.c_maxwell),
        1.0 / kk,
        ck / kk,
    )


def _j_of(j0, phi, jk, tau, t):
    """J(t) in compliance form (t >= 0, any shape; parameters unbatched)."""
    return j0 + phi * t - jnp.sum(jk * jnp.expm1(-t[..., None] / tau), axis=-1)


def _j_integral(j0, phi, jk, tau, a, b):
    """int_b^a J(s) ds for 0 <= b <= a, written without the cancellation of I(a) - I(b):
    (a - b) J0 + (a^2 - b^2) fluidity / 2 + sum_i J_i (a - b + tau_i e^{-b/tau_i}
    (e^{-(a-b)/tau_i} - 1))."""
    d = a - b
    e = jnp.exp(-b[..., None] / tau) * jnp.expm1(-d[..., None] / tau)
    return j0 * d + 0.5 * phi * d * (a + b) + jnp.sum(jk * (d[..., None] + tau * e), axis=-1)


def history_response_form(j0, phi, jk, tau, times, stresses, t, smooth: bool = False):
    """:func:`history_response` with the law in compliance form (:func:`compliance_form`);
    ``jk``, ``tau`` shape ``(N,)`` (units may be masked off with jk = 0)."""
    t = jnp.asarray(t)
    times, stresses = jnp.asarray(times, t.dtype), jnp.asarray(stresses, t.dtype)
    out = stresses[0] * _j_of(j0, phi, jk, tau, t)  # s_0 held from t = 0
    ta, tb = times[:-1], times[1:]  # (K,)
    ds = stresses[1:] - stresses[:-1]
    tt = t[..., None]  # (..., 1) against the segments (K,)
    if not smooth:
        # linear segment: rate r = ds / L, response r int_{t - min(t, tb)}^{t - ta} J
        a = jnp.maximum(tt - ta, 0.0)
        b = jnp.maximum(tt - tb, 0.0)
        rate = ds / (tb - ta)
        return out + jnp.sum(rate * _j_integral(j0, phi, jk, tau, a, b), axis=-1)
    # smoothstep segment: ds int_ta^min(t, tb) J(t - s) w'(s) ds by Gauss-Legendre
    x, w = np.polynomial.legendre.leggauss(SMOOTH_POINTS)
    upper = jnp.clip(tt, ta, tb)  # (..., K)
    half = 0.5 * (upper - ta)
    s = ta[..., None] + half[..., None] * (x + 1.0)  # (..., K, Q)
    xi = (s - ta[..., None]) / (tb - ta)[..., None]
    dr = 6.0 * xi * (1.0 - xi) / (tb - ta)[..., None]
    jv = _j_of(j0, phi, jk, tau, jnp.maximum(tt[..., None] - s, 0.0))
    seg = jnp.sum(half[..., None] * w * dr * jv, axis=-1)  # (..., K)
    return out + jnp.sum(ds * seg, axis=-1)


def history_response(params: CreepParams | LinearParams, times, stresses, t, smooth=False):
    """Response to a load history by Boltzmann superposition (exact for the linear law).

    The load is s_0 from t = 0, then piecewise linear through the knots (times[k], stresses[k])
    (``smooth``: each segment a smoothstep 3x^2 - 2x^3 instead), held after the last knot:

        u(t) = s_0 J(t) + sum_k int_{t_k}^{min(t, t_{k+1})} J(t - s) ds'(s) ds.

    A linear segment of rate r_k contributes r_k int_{t - min(t, t_{k+1})}^{t - t_k} J(s) ds, the
    integral of J in closed form (:func:`_j_integral`): exact. A smoothstep segment is
    integrated by :data:`SMOOTH_POINTS`-point Gauss-Legendre (J times a polynomial: converged to
    round-off while the segment is short against the fastest tau, as in the scenes' ramps).

    Args:
      params: one law (unbatched), :class:`CreepParams` or :class:`LinearParams`.
      times: (K+1,) s, strictly increasing, >= 0. stresses: (K+1,) loads (N for a contact:
        u in m; Pa for a bulk element: u is the strain).
      t: times, s (>= 0, any shape).
    Returns:
      u(t), shape of ``t``.
    """
    return history_response_form(*compliance_form(params), times, stresses, t, smooth)
