"""Creep contact law at the extremes: dt/tau and stiffness ratios over 1e-6 .. 1e6, float32/64.

What is shown:
* both creep schemes stay finite over the whole sweep and keep the input dtype;
* the exponential scheme is positive and monotone under a held step (a ramp in the first step,
  then u constant) everywhere in the sweep, to round-off;
* the trapezoid rings at dt/tau = 100 (the force changes sign from step to step) and
  :func:`creep.ringing_units` says so; at dt/tau = 0.1 it neither rings nor reports;
* :func:`creep.ringing_units` is exact: non-empty iff the trapezoid's one-step map (with the
  displacement held) has a negative eigenvalue, checked against that map built from
  :func:`creep.step` itself.
"""

import jax
import numpy as np
import pytest

from dem_jax import creep

DT = 1e-4  # s, a typical DEM step
K_M = 1e5  # N/m
U_HOLD = 1e-6  # m, reached in the first step and then held
T_HOLD = 40  # steps

# The sweep (a batch of parameter sets, run through one vmapped force_history per scheme/dtype):
#   r = dt/tau_K1 in 1e-6 .. 1e6, two Kelvin units with tau_K2 = 7 tau_K1,
#   q = k_K1/k_M in 1e-6 .. 1e6, k_K2 = 3 k_K1,
#   m = tau_M/tau_K1 in {1e-3, 1, 1e3} (so dt/tau_M reaches 1e9).
_R, _Q, _M = (
    a.ravel()
    for a in np.meshgrid(10.0 ** np.arange(-6, 7), 10.0 ** np.arange(-6, 7), [1e-3, 1.0, 1e3])
)


def _sweep_params(dtype) -> creep.CreepParams:
    kk = _Q[:, None] * K_M * np.array([1.0, 3.0])
    tau_k = (DT / _R)[:, None] * np.array([1.0, 7.0])
    cm = K_M * (DT / _R) * _M
    km = np.full(_R.shape, K_M)
    return creep.CreepParams(*(a.astype(dtype) for a in (km, cm, kk, kk * tau_k)))


def _held_step(dtype, steps=T_HOLD):
    return (U_HOLD * np.concatenate([[0.0], np.ones(steps)])).astype(dtype)


def _sweep_forces(scheme, dtype):
    """f for every parameter set of the sweep, shape (sets, T_HOLD + 1)."""
    u = _held_step(dtype)
    run = jax.jit(jax.vmap(lambda p: creep.force_history(p, u, DT, scheme)))
    f = run(_sweep_params(dtype))
    return np.asarray(f), f.dtype


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("scheme", ["trapezoid", "exponential"])
def test_sweep_finite_and_keeps_dtype(scheme, dtype):
    f, out_dtype = _sweep_forces(scheme, dtype)
    assert out_dtype == dtype
    assert np.all(np.isfinite(f)), np.argwhere(~np.isfinite(f))[:5]
    # not trivially finite: every set carries a force after the ramp
    assert np.all(f[:, 1] > 0)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_exponential_positive_and_monotone_under_held_step(dtype):
    """After the ramp the exact response relaxes: f >= 0 and non-increasing, to round-off.

    The relaxation modulus of a spring-dashpot network is a sum of decaying exponentials with
    non-negative weights, so the exact force after the ramp is positive and non-increasing; the
    exponential scheme samples the exact solution. Tolerance: 8 ulp of f_max (eps * 8 * f_max,
    about 1e-6 f_max in float32, 2e-15 f_max in float64). One step forms f' as a sum of N + 1 = 3
    non-negative products whose coefficients (from a 3x3 eigen-decomposition) carry a few ulp of
    error each, so a few ulp of f_max is what round-off can do; 8 ulp leaves room without hiding a
    real sign change (ringing is O(f_max), see the trapezoid below). Measured worst: 3.2 ulp in
    float32, 0 in float64.
    """
    f, _ = _sweep_forces("exponential", dtype)
    f_max = np.max(np.abs(f), axis=1, keepdims=True)
    tol = 8 * np.finfo(dtype).eps * f_max
    assert np.all(f >= -tol), "exponential scheme went negative under a held step"
    rise = np.diff(f[:, 1:], axis=1)
    worst = np.unravel_index(np.argmax(rise - tol), rise.shape)[0]
    assert np.all(rise <= tol), (
        f"force rose under a held step: dt/tau_K={_R[worst]:.1e} "
        f"k_K/k_M={_Q[worst]:.1e} tau_M/tau_K={_M[worst]:.1e}"
    )


def _uniform_params(dt_over_tau, dtype=np.float64):
    """All time constants (Kelvin and Maxwell) equal dt/dt_over_tau, k_K = k_M."""
    tau = DT / dt_over_tau
    k = np.array([K_M, K_M], dtype)
    return creep.CreepParams(dtype(K_M), dtype(K_M * tau), k, (k * tau).astype(dtype))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_trapezoid_rings_at_dt_over_tau_100(dtype):
    p = _uniform_params(100.0, dtype)
    f = np.asarray(creep.force_history(p, _held_step(dtype, 20), DT, "trapezoid"))
    flips = np.sum(f[1:-1] * f[2:] < 0)
    assert flips >= 10, f  # the sign changes from step to step, not once
    labels = creep.ringing_units(p, DT)
    assert any(lab.startswith("kelvin[0]") for lab in labels), labels
    assert any(lab.startswith("maxwell") for lab in labels), labels
    # the exponential scheme on the same element does not ring
    fe = np.asarray(creep.force_history(p, _held_step(dtype, 20), DT, "exponential"))
    assert np.all(fe[1:] >= 0)


def test_trapezoid_monotone_at_dt_over_tau_0p1():
    p = _uniform_params(0.1)
    assert creep.ringing_units(p, DT) == []
    f = np.asarray(creep.force_history(p, _held_step(np.float64, 200), DT, "trapezoid"))
    assert np.all(f[1:] > 0)
    assert np.all(np.diff(f[1:]) <= 0)


def _trapezoid_hold_map(p: creep.CreepParams, dt) -> np.ndarray:
    """The trapezoid's one-step map x -> x' (du = 0) on x = (f, u_K), built column by column."""
    coeffs = creep.coefficients(p, dt, "trapezoid")
    n = p.n_kelvin
    cols = []
    for j in range(n + 1):
        e = np.zeros(n + 1)
        e[j] = 1.0
        s, _ = creep.step(coeffs, creep.CreepState(e[0], e[1:]), 0.0)
        cols.append(np.concatenate([[s.f], s.u_k]))
    return np.stack(cols, axis=1)


def test_ringing_units_is_exact_against_the_step_map():
    """Non-empty iff the held map has a negative eigenvalue (a mode that flips sign each step).

    The map is built from creep.step, independently of the eigenvalue test inside ringing_units.
    Random elements (log-uniform k, c over 4 decades, dt/tau over 1e-2 .. 1e2); cases within 1e-6
    of the threshold (eigenvalue 0) are skipped as undecidable in round-off.
    """
    rng = np.random.default_rng(7)
    seen = {"ringing": 0, "monotone": 0, "element-only": 0}
    for _ in range(300):
        n = int(rng.integers(1, 4))
        p = creep.CreepParams(
            10.0 ** rng.uniform(4, 6),
            10.0 ** rng.uniform(0, 4),
            10.0 ** rng.uniform(4, 6, n),
            10.0 ** rng.uniform(0, 4, n),
        )
        dt = 10.0 ** rng.uniform(-5, -1)
        lam_min = np.min(np.linalg.eigvals(_trapezoid_hold_map(p, dt)).real)
        if abs(lam_min) < 1e-6:
            continue
        labels = creep.ringing_units(p, dt)
        assert bool(labels) == (lam_min < 0), (p, dt, lam_min, labels)
        seen["ringing" if labels else "monotone"] += 1
        seen["element-only"] += bool(labels) and labels[0].startswith("element")
    assert seen["ringing"] > 30 and seen["monotone"] > 30, seen


def test_ringing_units_catches_coupled_mode():
    """k_M = k_K = c_K = 1, c_M -> inf: eig(M) = {0, -2}, so dt = 1.5 rings (factor -0.2) although
    neither B/A < 0 (dt/tau_K = 1.5 < 2) nor D > 0. The force is visibly non-monotone."""
    p = creep.CreepParams(1.0, 1e15, [1.0], [1.0])
    labels = creep.ringing_units(p, 1.5)
    assert labels and labels[0].startswith("element"), labels
    f = np.asarray(creep.force_history(p, np.concatenate([[0.0], np.ones(10)]), 1.5, "trapezoid"))
    rise = np.diff(f[1:])
    assert np.any(rise > 1e-3) and np.any(rise < -1e-3), f
    assert creep.ringing_units(p, 0.9) == []  # dt |lambda_min| = 1.8 < 2
