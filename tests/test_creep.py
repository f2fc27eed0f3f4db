"""Creep contact law (dem_jax/creep.py): accuracy, analytic limits, gradients, validation, vmap.

The reference is an independent solution of the element ODE written here from the physics, with
the Maxwell unit as a spring k_M in series with a dashpot whose stroke is s (so the force needs
no du/dt):

    f = k_M (u(t) - sum_i u_i - s),   c_i du_i/dt = f - k_i u_i,   c_M ds/dt = f,

integrated by scipy's Radau at rtol 1e-12, restarted at every node where u(t) has a kink or where
a value is compared (so no dense-output interpolation enters a comparison).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.integrate import solve_ivp

from dem_jax import creep

# A six-parameter (N = 2) element on the time scale of a DEM contact: tau_M = 1e-2 s,
# tau_K = 5e-3 s and 5e-2 s; u of order 1e-4 m gives forces of order 10 N.
P = creep.CreepParams(2e5, 2e3, [1e5, 4e4], [5e2, 2e3])
U0 = 1e-4  # m
F_SCALE = 10.0  # N


# --------------------------------------------------------------------------- reference solution


def reference_force(p: creep.CreepParams, u_fn, t_nodes, rtol=1e-12):
    """f(t_nodes) of the element from rest at t_nodes[0] under the displacement u_fn(t).

    u_fn must be smooth between consecutive nodes (kinks only at nodes). State y = (u_1..u_N, s).
    """
    km, cm = float(p.k_maxwell), float(p.c_maxwell)
    kk, ck = np.asarray(p.k_kelvin, float), np.asarray(p.c_kelvin, float)
    n = kk.size

    def force(t, y):
        return km * (u_fn(t) - np.sum(y[:n]) - y[n])

    def rhs(t, y):
        f = force(t, y)
        return np.concatenate([(f - kk * y[:n]) / ck, [f / cm]])

    jac = np.zeros((n + 1, n + 1))  # d rhs / d y, constant
    jac[:n, :] = -km / ck[:, None]
    jac[np.arange(n), np.arange(n)] -= kk / ck
    jac[n, :] = -km / cm

    y = np.zeros(n + 1)
    out = [force(t_nodes[0], y)]
    u_scale = max(abs(u_fn(t)) for t in t_nodes) + 1e-300
    for t0, t1 in zip(t_nodes[:-1], t_nodes[1:], strict=True):
        sol = solve_ivp(rhs, (t0, t1), y, method="Radau", jac=jac, rtol=rtol, atol=1e-14 * u_scale)
        assert sol.success, sol.message
        y = sol.y[:, -1]
        out.append(force(t1, y))
    return np.array(out)


def _rel_err(f, f_ref):
    return float(np.max(np.abs(np.asarray(f) - f_ref)) / np.max(np.abs(f_ref)))


def _fit_order(dts, errs):
    return float(np.polyfit(np.log(dts), np.log(errs), 1)[0])


# --------------------------------------------------------------------------- 1. convergence


T_END = 0.05  # s, one period of the smooth history
OMEGA = 2 * np.pi / T_END


def _smooth_u(t):
    return U0 * (1.0 - np.cos(OMEGA * t))  # starts at rest: u = du/dt = 0 at t = 0


@pytest.fixture(scope="module")
def smooth_reference():
    t_cmp = np.linspace(0.0, T_END, 11)  # compared at these 11 times, common to every dt
    return t_cmp, reference_force(P, _smooth_u, t_cmp)


N_SWEEP = (20, 40, 80, 160, 320)  # steps per period (multiples of 10): dt/tau_min 0.5 .. 0.03


@pytest.mark.parametrize("scheme", ["trapezoid", "exponential"])
def test_second_order_convergence_on_smooth_history(scheme, smooth_reference):
    """Max error over 11 common times vs dt; fitted order in (1.9, 2.1).

    The trapezoid is second order (eq. 16 is the trapezoidal rule of the ODE). The exponential
    scheme is exact for u linear within each step, so on a smooth u its error is that of the
    piecewise-linear interpolation of u: also second order.
    """
    t_cmp, f_ref = smooth_reference
    dts, errs = [], []
    for n in N_SWEEP:
        t = np.linspace(0.0, T_END, n + 1)
        f = np.asarray(creep.force_history(P, _smooth_u(t), T_END / n, scheme))
        dts.append(T_END / n)
        errs.append(_rel_err(f[:: n // 10][: len(t_cmp)], f_ref))
    order = _fit_order(dts, errs)
    assert 1.9 < order < 2.1, (order, errs)
    ratios = np.array(errs[:-1]) / np.array(errs[1:])
    assert np.all((ratios > 3.5) & (ratios < 4.5)), ratios
    assert errs[-1] < 1e-4  # and small in absolute terms at the finest step


def test_reference_is_far_more_accurate_than_the_errors_measured():
    """Loosening the reference by 100x moves it by far less than the finest trapezoid error."""
    t_cmp = np.linspace(0.0, T_END, 11)
    a = reference_force(P, _smooth_u, t_cmp, rtol=1e-12)
    b = reference_force(P, _smooth_u, t_cmp, rtol=1e-10)
    assert _rel_err(b, a) < 1e-9


# --------------------------------------------------------------------------- 2. exponential exact


@pytest.mark.parametrize("dt", [5e-3, 2e-2, 1e-1])  # dt/tau_K1 = 1, 4, 20; dt/tau_M = 0.5 .. 10
def test_exponential_exact_for_piecewise_linear_u(dt):
    rng = np.random.default_rng(3)
    n = 8
    t = dt * np.arange(n + 1)
    u = U0 * np.concatenate([[0.0], rng.uniform(-1.0, 1.0, n)])

    def u_fn(tt):
        return np.interp(tt, t, u)

    f_ref = reference_force(P, u_fn, t)
    f_exp = creep.force_history(P, u, dt, "exponential")
    # measured ~5e-15; the reference itself moves ~1e-12 when its rtol is loosened to 1e-10
    assert _rel_err(f_exp, f_ref) < 1e-11
    # the comparison has teeth: at these steps the trapezoid is visibly off
    assert _rel_err(creep.force_history(P, u, dt, "trapezoid"), f_ref) > 1e-3


# --------------------------------------------------------------------------- 3. analytic limits


@pytest.mark.parametrize("scheme", ["trapezoid", "exponential"])
def test_stiff_kelvin_dashpot_removes_the_unit(scheme):
    """c_K2 = 1e15: unit 2 moves by at most f_max T / c_K2 = 10 N * 0.05 s / 1e15 = 5e-16 m,
    5e-12 of u, so the element equals the one without unit 2 to ~1e-11; asserted at 1e-9."""
    t = np.linspace(0.0, T_END, 51)
    u = _smooth_u(t)
    with_unit = creep.CreepParams(2e5, 2e3, [1e5, 3e3], [5e2, 1e15])
    without = creep.CreepParams(2e5, 2e3, [1e5], [5e2])
    f1 = creep.force_history(with_unit, u, t[1], scheme)
    f0 = np.asarray(creep.force_history(without, u, t[1], scheme))
    assert _rel_err(f1, f0) < 1e-9
    assert np.max(np.abs(f0)) > 1.0  # a real force, not zeros


def _sls_ramp_hold(km, k1, c1, rate, t_ramp, t):
    """Standard linear solid (spring k_M in series with Kelvin k1 | c1): u = rate t up to t_ramp,
    then held. Relaxation modulus G(t) = G_inf + G_1 exp(-t/tau), G_inf = k_M k1/(k_M + k1),
    G_1 = k_M^2/(k_M + k1), tau = c1/(k_M + k1); f = integral of G(t - s) rate ds."""
    g_inf, g_1, tau = km * k1 / (km + k1), km**2 / (km + k1), c1 / (km + k1)
    te = np.minimum(t, t_ramp)  # end of the loading so far
    return rate * (g_inf * te + g_1 * tau * (np.exp(-(t - te) / tau) - np.exp(-t / tau)))


def test_huge_maxwell_dashpot_gives_standard_linear_solid():
    """c_M = 1e15: the dashpot strokes f_max T / c_M ~ 2e-14 m (2e-10 of u); the element is the
    SLS. Exponential: exact for this piecewise-linear u at any dt (here dt = tau = 5e-3 s).
    Trapezoid: second order (fitted) towards the same closed form."""
    km, k1, c1 = 2e5, 1e5, 1.5e3  # tau = c1/(km + k1) = 5e-3 s
    p = creep.CreepParams(km, 1e15, [k1], [c1])
    rate, t_ramp, t_end = U0 / 0.02, 0.02, 0.1

    def run(scheme, n):
        t = np.linspace(0.0, t_end, n + 1)
        u = rate * np.minimum(t, t_ramp)
        return np.asarray(creep.force_history(p, u, t_end / n, scheme)), t

    f, t = run("exponential", 20)
    f_sls = _sls_ramp_hold(km, k1, c1, rate, t_ramp, t)
    assert _rel_err(f, f_sls) < 1e-9
    errs, dts = [], []
    for n in (40, 80, 160, 320):
        f, t = run("trapezoid", n)
        errs.append(_rel_err(f, _sls_ramp_hold(km, k1, c1, rate, t_ramp, t)))
        dts.append(t_end / n)
    assert 1.9 < _fit_order(dts, errs) < 2.1, errs


def test_held_force_reproduces_compliance():
    """displacement_history under a constant force: u = f J(t) (creep test).

    Exponential: exact integration of each unit for f linear in a step, so only round-off
    (asserted 1e-12 relative). Trapezoid: the Maxwell unit is exact for constant f, the Kelvin
    units carry O(dt^2) error; fitted order in (1.9, 2.1).
    """
    f0, t_end = 5.0, 0.2
    n = 100
    t = np.linspace(0.0, t_end, n + 1)
    u = creep.displacement_history(P, np.full(n + 1, f0), t_end / n, "exponential")
    assert _rel_err(u, f0 * np.asarray(creep.compliance(P, t))) < 1e-12
    t_cmp = np.linspace(0.0, t_end, 11)  # compared at 11 times common to every dt
    u_exact = f0 * np.asarray(creep.compliance(P, t_cmp))
    errs, dts = [], []
    for n in (40, 80, 160, 320):  # dt/tau_K1 = 1 .. 0.125
        u = creep.displacement_history(P, np.full(n + 1, f0), t_end / n, "trapezoid")
        errs.append(_rel_err(np.asarray(u)[:: n // 10], u_exact))
        dts.append(t_end / n)
    assert 1.9 < _fit_order(dts, errs) < 2.1, errs
    assert errs[-1] > 1e-6  # a real discretisation error, not exactness


def test_force_and_displacement_forms_are_inverse():
    """Trapezoid: the force history of a displacement, fed to the force-driven form, returns it.

    Both forms are the same algebraic recurrence (eqs. 5 and 16, solved for f' or for du), so the
    round trip closes to round-off. Start at rest: u[0] = 0, f[0] = 0.
    """
    rng = np.random.default_rng(5)
    u = U0 * np.concatenate([[0.0], np.cumsum(rng.uniform(-0.3, 0.5, 30))])
    f = creep.force_history(P, u, 1e-3, "trapezoid")
    u_back = creep.displacement_history(P, f, 1e-3, "trapezoid")
    assert _rel_err(u_back, u) < 1e-11


# --------------------------------------------------------------------------- 5. gradients

GRAD_T = 30
GRAD_DT = 2e-3  # dt/tau: 0.8, 0.04 (Kelvin), 0.2 (Maxwell): every parameter matters
_RNG = np.random.default_rng(11)
GRAD_U = U0 * np.concatenate([[0.0], np.cumsum(_RNG.uniform(-0.2, 0.4, GRAD_T))])
GRAD_W = _RNG.uniform(0.5, 1.5, GRAD_T + 1)


def _loss(f):
    """A smooth scalar of the force history, O(1)."""
    return jnp.sum(GRAD_W * (f / F_SCALE) ** 2) / GRAD_T


def _creep_from_log(theta, base: creep.CreepParams):
    """theta = log of each parameter relative to base: (log k_M, log c_M, log k_K.., log c_K..),
    so a finite-difference step is a relative one (parameters span 1e2 .. 1e5 in SI)."""
    n = base.n_kelvin
    e = jnp.exp(theta)
    return creep.CreepParams(
        base.k_maxwell * e[0],
        base.c_maxwell * e[1],
        jnp.asarray(base.k_kelvin) * e[2 : 2 + n],
        jnp.asarray(base.c_kelvin) * e[2 + n :],
    )


@pytest.mark.parametrize(
    "base",
    [P, creep.CreepParams(2e5, 2e3, [1e5, 1e5], [5e2, 5e2])],
    ids=["distinct", "identical-kelvin-units"],
)
@pytest.mark.parametrize("scheme", ["trapezoid", "exponential"])
def test_gradients_wrt_every_parameter(scheme, base):
    """check_grads (fwd and rev, first order) against central differences, in log-parameters.

    The identical-units case makes the exponential scheme's eigen-decomposition degenerate, where a
    naive eigh derivative divides by zero."""

    @jax.jit
    def loss(theta):
        return _loss(creep.force_history(_creep_from_log(theta, base), GRAD_U, GRAD_DT, scheme))

    theta0 = np.random.default_rng(1).uniform(-0.2, 0.2, 2 + 2 * base.n_kelvin)
    if np.ptp(base.k_kelvin) == 0:
        theta0[3], theta0[5] = theta0[2], theta0[4]  # keep the units identical
    theta0 = jnp.asarray(theta0)
    g = jax.grad(loss)(theta0)
    # every parameter matters (the loss is ~0.2; each component is 0.01 .. 0.1)
    assert np.all(np.isfinite(g)) and np.all(np.abs(g) > 1e-3), g
    check_grads(loss, (theta0,), order=1, modes=("fwd", "rev"))


def test_gradients_linear_scheme():
    @jax.jit
    def loss(theta):
        p = creep.LinearParams(2e5 * jnp.exp(theta[0]), 2e2 * jnp.exp(theta[1]))
        return _loss(creep.force_history(p, GRAD_U, GRAD_DT, "linear"))

    theta0 = jnp.array([0.1, -0.1])
    assert np.all(np.abs(jax.grad(loss)(theta0)) > 1e-3)
    check_grads(loss, (theta0,), order=1, modes=("fwd", "rev"))


@pytest.mark.parametrize("scheme", ["trapezoid", "exponential", "linear"])
def test_gradient_wrt_displacement(scheme):
    params = creep.LinearParams(2e5, 2e2) if scheme == "linear" else P

    @jax.jit
    def loss(x):  # x = u / U0
        return _loss(creep.force_history(params, U0 * x, GRAD_DT, scheme))

    check_grads(loss, (jnp.asarray(GRAD_U / U0),), order=1, modes=("fwd", "rev"))


# --------------------------------------------------------------------------- 6. validation

_GOOD = dict(k_maxwell=2e5, c_maxwell=2e3, k_kelvin=[1e5, 4e4], c_kelvin=[5e2, 2e3])


@pytest.mark.parametrize("bad", [0.0, -1.0, np.nan, np.inf])
@pytest.mark.parametrize("name", ["k_maxwell", "c_maxwell", "k_kelvin", "c_kelvin"])
@pytest.mark.parametrize("scheme", ["trapezoid", "exponential"])
def test_bad_creep_parameter_names_it(name, bad, scheme):
    kw = dict(_GOOD)
    kw[name] = [1e5, bad] if name.endswith("kelvin") else bad
    with pytest.raises(ValueError, match=name):
        creep.coefficients(creep.CreepParams(**kw), 1e-3, scheme)
    with pytest.raises(ValueError, match=name):
        creep.force_history(creep.CreepParams(**kw), GRAD_U, 1e-3, scheme)


@pytest.mark.parametrize("bad", [0.0, -2.0, np.nan])
@pytest.mark.parametrize("name", ["k", "c"])
def test_bad_linear_parameter_names_it(name, bad):
    kw = dict(k=2e5, c=2e2)
    kw[name] = bad
    with pytest.raises(ValueError, match=rf"^{name} must be"):
        creep.coefficients(creep.LinearParams(**kw), 1e-3, "linear")


def test_mismatched_kelvin_lengths():
    p = creep.CreepParams(2e5, 2e3, [1e5, 4e4], [5e2])
    with pytest.raises(ValueError, match="k_kelvin") as e:
        creep.coefficients(p, 1e-3, "exponential")
    assert "c_kelvin" in str(e.value)
    with pytest.raises(ValueError, match="k_kelvin"):
        creep.displacement_history(p, np.ones(4), 1e-3)


@pytest.mark.parametrize("dt", [0.0, -1e-3, np.nan, np.inf])
def test_bad_dt(dt):
    for scheme in ("trapezoid", "exponential"):
        with pytest.raises(ValueError, match="dt"):
            creep.coefficients(P, dt, scheme)
    with pytest.raises(ValueError, match="dt"):
        creep.displacement_history(P, np.ones(4), dt)
    with pytest.raises(ValueError, match="dt"):
        creep.coefficients(creep.LinearParams(1.0, 1.0), dt, "linear")


def test_unknown_scheme():
    with pytest.raises(ValueError, match="scheme") as e:
        creep.coefficients(P, 1e-3, "rk4")
    assert "rk4" in str(e.value)
    with pytest.raises(ValueError, match="scheme"):
        creep.force_history(P, GRAD_U, 1e-3, "Trapezoid")
    with pytest.raises(ValueError, match="scheme"):
        creep.displacement_history(P, np.ones(4), 1e-3, "linear")


def test_good_parameters_pass():
    creep.validate(creep.CreepParams(**_GOOD), 1e-3)
    creep.validate(creep.LinearParams(1.0, 1.0), 1e-3)


# --------------------------------------------------------------------------- 7. batching

N_CONTACTS = 100_000
N_BATCH_STEPS = 4
_MEMBERS = (0, 1, 31_337, N_CONTACTS - 1)


def _batched_run(coeffs, in_axis, du, n_k):
    """len(du) steps of jax.vmap(step) over contacts in a jitted scan; du shape (steps, contacts).

    in_axis: None for one set of coefficients shared by all contacts, 0 for per-contact ones.
    """
    n = du.shape[1]
    state = creep.CreepState(jnp.zeros(n), jnp.zeros((n, n_k)))
    vstep = jax.vmap(creep.step, in_axes=(in_axis, 0, 0))
    _, f = jax.jit(lambda s, d: jax.lax.scan(lambda s, x: vstep(coeffs, s, x), s, d))(state, du)
    return np.asarray(f)  # (steps, contacts)


def _single_run(coeffs, du_col, n_k):
    state = creep.init_state(n_k)
    out = []
    for d in du_col:
        state, f = creep.step(coeffs, state, d)
        out.append(float(f))
    return np.array(out)


@pytest.fixture(scope="module")
def contact_batch():
    rng = np.random.default_rng(2)
    du = U0 * rng.uniform(-0.5, 1.0, (N_BATCH_STEPS, N_CONTACTS))
    scale = rng.uniform(0.5, 2.0, (4, N_CONTACTS))
    return du, scale


@pytest.mark.parametrize("scheme", ["trapezoid", "exponential", "linear"])
def test_vmap_uniform_coefficients(scheme, contact_batch):
    du, _ = contact_batch
    p = creep.LinearParams(2e5, 2e2) if scheme == "linear" else P
    coeffs = creep.coefficients(p, 1e-3, scheme)
    n_k = 1 if scheme == "linear" else P.n_kelvin
    f = _batched_run(coeffs, None, du, n_k)
    assert f.shape == (N_BATCH_STEPS, N_CONTACTS) and np.all(np.isfinite(f))
    for m in _MEMBERS:
        np.testing.assert_allclose(f[:, m], _single_run(coeffs, du[:, m], n_k), rtol=1e-12)


@pytest.mark.parametrize("scheme", ["trapezoid", "exponential", "linear"])
def test_vmap_per_contact_coefficients(scheme, contact_batch):
    du, s = contact_batch
    if scheme == "linear":
        batched = creep.LinearParams(2e5 * s[0], 2e2 * s[1])
        member = lambda m: creep.LinearParams(2e5 * s[0, m], 2e2 * s[1, m])  # noqa: E731
    else:
        kk, ck = np.asarray(P.k_kelvin), np.asarray(P.c_kelvin)
        batched = creep.CreepParams(
            2e5 * s[0], 2e3 * s[1], kk * s[2][:, None], ck * s[3][:, None] * [1.0, 0.5]
        )
        member = lambda m: creep.CreepParams(  # noqa: E731
            2e5 * s[0, m], 2e3 * s[1, m], kk * s[2, m], ck * s[3, m] * np.array([1.0, 0.5])
        )
    coeffs = creep.coefficients(batched, 1e-3, scheme)
    n_k = 1 if scheme == "linear" else P.n_kelvin
    f = _batched_run(coeffs, 0, du, n_k)
    for m in _MEMBERS:
        single = creep.coefficients(member(m), 1e-3, scheme)
        np.testing.assert_allclose(f[:, m], _single_run(single, du[:, m], n_k), rtol=1e-12)
    # per-contact parameters really differ: members are not all equal
    assert np.ptp(f[-1, list(_MEMBERS)]) > 1e-3 * np.max(np.abs(f[-1]))


@pytest.mark.parametrize("scheme", ["trapezoid", "exponential", "linear"])
def test_vector_history_equals_three_scalar_histories(scheme):
    """A 3-component shear displacement: the element acts on each component independently."""
    p = creep.LinearParams(2e5, 2e2) if scheme == "linear" else P
    rng = np.random.default_rng(4)
    u = U0 * np.concatenate([np.zeros((1, 3)), np.cumsum(rng.uniform(-1, 1, (25, 3)), 0)])
    f = np.asarray(creep.force_history(p, u, 2e-3, scheme))
    assert f.shape == u.shape
    for j in range(3):
        np.testing.assert_allclose(
            f[:, j], creep.force_history(p, u[:, j], 2e-3, scheme), rtol=1e-13, atol=1e-13
        )


# --------------------------------------------------------------------------- 8. linear scheme


def test_linear_scheme_exact_on_ramp():
    """u = v t: f = k u + c v at every step after the start (f[0] = 0 at rest by convention)."""
    k, c, v, dt = 2e5, 2e2, 3e-3, 1e-3
    t = dt * np.arange(21)
    f = np.asarray(creep.force_history(creep.LinearParams(k, c), v * t, dt, "linear"))
    np.testing.assert_allclose(f[1:], k * v * t[1:] + c * v, rtol=1e-14)
    assert f[0] == 0.0


def test_step_stiffness_is_the_force_response_to_du():
    """d f'/d du of one step from any state equals step_stiffness (all schemes)."""
    rng = np.random.default_rng(9)
    for scheme, p in [
        ("trapezoid", P),
        ("exponential", P),
        ("linear", creep.LinearParams(2e5, 2e2)),
    ]:
        coeffs = creep.coefficients(p, 2e-3, scheme)
        n_k = 1 if scheme == "linear" else P.n_kelvin
        state = creep.CreepState(jnp.asarray(rng.normal()), jnp.asarray(U0 * rng.normal(size=n_k)))
        kstep = jax.grad(lambda d, c=coeffs, s=state: creep.step(c, s, d)[1])(0.0)
        np.testing.assert_allclose(kstep, creep.step_stiffness(coeffs), rtol=1e-13)
        assert 0 < float(creep.step_stiffness(coeffs))
