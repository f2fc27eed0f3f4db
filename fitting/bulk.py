"""Closed-form ("bulk") fit of a creep compliance curve by N Kelvin units + one Maxwell unit.

Model (per unit stress, 1/Pa; creep-model.md, the per-contact law read per unit stress):

    J(t) = J0 + t/eta_N + sum_i J_i (1 - exp(-t/tau_i)),    i = 1..N

with J0 = 1/k_M', eta_N = c_M', J_i = 1/k_i', tau_i = c_i'/k_i' (primes: bulk moduli and
viscosities, Pa and Pa s). N = 2 is Sherman's six-parameter model (Purwar et al. 1984).

Method.

* Parameters are fitted in log space, theta = log(J0, eta_N, J_1..J_N, tau_1..tau_N), so they
  stay positive and the problem is scale free.
* Residuals are relative, r_k = (J(t_k) - J_k)/J_k (``weighting="relative"``), so that the
  early, small compliances count as much as the late ones; ``"absolute"`` uses
  (J(t_k) - J_k)/max J instead. The loss is mean(r^2).
* Optimiser (optax): an optional Adam warm-up (``adam_steps``, ``learning_rate``), then L-BFGS
  with a zoom line search until the loss stops decreasing or ``max_iter`` is reached. All
  starts of all N run as one ``jax.vmap`` batch (every member padded to 4 Kelvin units, the
  unused ones masked off), so one compilation serves every N; each member keeps its
  lowest-loss iterate, and per N the best start wins.
* Starts: start 0 is deterministic -- J0 from the first point, eta_N from the slope of the
  last quarter of the curve, the remaining creep split evenly over the Kelvin units, tau_i
  log-spaced over the measured time range; the other starts jitter this (fixed ``seed``).
* N (1..``n_max``) is chosen by an information criterion on the relative residuals with a
  Gaussian error model of unknown variance: AICc (default), BIC or AIC, counting
  k = 2N + 2 model parameters + 1 variance. The residual sum of squares is floored at a
  relative rms of :data:`RESOLUTION` (1e-9): below that the fit only chases rounding, and the
  criterion then falls back on the penalty (the smaller N).
* Uncertainty: Gauss--Newton approximation at the optimum (:mod:`fitting.uncertainty`): with
  Jr = d r / d theta (``jax.jacfwd``), s^2 = RSS/(n - p) and cov(theta) = s^2 (Jr^T Jr)^-1;
  natural parameters by the delta method, se(x) = x se(log x). The correlation matrix is the
  same in both parametrisations. When Jr^T Jr is singular (an over-parametrised N) the
  standard errors are ``inf`` and the correlation ``nan``.

Precision: the fit runs in float64 inside a ``with jax.enable_x64(True):`` block (in jax 0.10
the context manager is ``jax.enable_x64``; there is no ``jax.experimental.enable_x64``).
Importing this module does not change JAX's global ``jax_enable_x64`` flag; results are
returned as NumPy float64 / Python floats.

Kelvin units are returned sorted by decreasing tau (longest retardation first, as numbered in
Purwar et al. 1984, Table II).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time as _time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from dem_jax.creep import CreepParams, history_response, history_response_form
from fitting.uncertainty import gauss_newton

CRITERIA = ("aicc", "bic", "aic")
WEIGHTINGS = ("relative", "absolute")
#: Relative rms below which residuals carry no information for choosing N (see module doc).
RESOLUTION = 1e-9
N_MAX = 4


class FitError(ValueError):
    """The fit cannot run (bad options, too few points) or failed (no finite start)."""


# --------------------------------------------------------------------------- model


def compliance(J0, J, tau, eta_N, t) -> np.ndarray:
    """J(t) = J0 + t/eta_N + sum_i J_i (1 - exp(-t/tau_i)), 1/Pa, for t in s (NumPy)."""
    t = np.asarray(t, dtype=float)
    J, tau = np.asarray(J, float), np.asarray(tau, float)
    kelvin = -np.expm1(-t[..., None] / tau) * J
    return J0 + t / eta_N + np.sum(kelvin, axis=-1)


def bulk_element(J0: float, J, tau, eta_N: float) -> CreepParams:
    """The "bulk element": a :class:`dem_jax.creep.CreepParams` whose compliance is J(t).

    k_M = 1/J0, c_M = eta_N, k_i = 1/J_i, c_i = tau_i/J_i, so that
    ``dem_jax.creep.compliance(bulk_element(...), t)`` equals :func:`compliance` numerically.
    Units: J is per unit *stress* (1/Pa) while a contact's compliance is per unit *force*
    (m/N); the returned element is the bulk material read as one contact of area 1 m^2 and
    length 1 m (k in Pa = N/m per m, c in Pa s). Scaling to real contacts (contact area and
    particle size, the DEM fit) is not done here.
    """
    J = np.atleast_1d(np.asarray(J, float))
    tau = np.atleast_1d(np.asarray(tau, float))
    if J.shape != tau.shape:
        raise FitError(f"J has {J.shape[0]} entries but tau has {tau.shape[0]}")
    return CreepParams(
        k_maxwell=np.float64(1.0 / J0),
        c_maxwell=np.float64(eta_N),
        k_kelvin=1.0 / J,
        c_kelvin=tau / J,
    )


def _model(theta, t, mask, ht=None, hs=None):
    """J(t) for log-parameters theta = log(J0, eta_N, J_1..J_K, tau_1..tau_K), K = len(mask).

    ``mask`` (shape ``(K,)``, 0 or 1) switches Kelvin units off, so that fits with different N
    share one compiled function (padded to K = N_MAX); a masked unit has zero gradient.
    With a stress history (knots ``ht`` s, ``hs`` Pa, piecewise linear): the strain under it,
    by Boltzmann superposition (:func:`dem_jax.creep.history_response_form`).
    """
    k = mask.shape[-1]
    p = jnp.exp(theta)
    j0, eta, ji, taui = p[0], p[1], p[2 : 2 + k] * mask, p[2 + k :]
    if ht is not None:
        return history_response_form(j0, 1.0 / eta, ji, taui, ht, hs, t)
    return j0 + t / eta - jnp.sum(ji * jnp.expm1(-t[:, None] / taui), axis=-1)


def _residual(theta, t, y, w, mask, ht=None, hs=None):
    return (_model(theta, t, mask, ht, hs) - y) * w


def _loss(theta, t, y, w, mask, ht=None, hs=None):
    r = _residual(theta, t, y, w, mask, ht, hs)
    return jnp.mean(r * r)


# --------------------------------------------------------------------------- optimiser


@functools.lru_cache(maxsize=8)
def _runners(chunk: int, adam_steps: int, learning_rate: float):
    """Jitted, member-vmapped (adam, lbfgs_init, lbfgs_chunk, loss); compiled once per shape.

    A member is one (curve, N, start) triple; its mask carries N. Arguments: theta
    ``(M, 2 + 2K)``, mask ``(M, K)``, then t, y, w ``(M, n)`` per member (curves padded to one
    length n with zero-weight points, see :func:`fit_bulk_many`), then ``h``: ``()`` for creep
    curves, or the stress-history knots ``(ht, hs)``, each ``(M, H)``.
    """
    lbfgs = optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(_loss)

    def adam_run(theta, mask, t, y, w, h):
        opt = optax.adam(learning_rate)

        def body(carry, _):
            th, st = carry
            v, g = jax.value_and_grad(_loss)(th, t, y, w, mask, *h)
            u, st = opt.update(g, st, th)
            return (optax.apply_updates(th, u), st), (v, jnp.linalg.norm(g))

        (theta, _), (vs, gs) = jax.lax.scan(body, (theta, opt.init(theta)), None, adam_steps)
        return theta, vs, gs

    def lbfgs_init(theta):
        # optax marks some state leaves weak-typed; the chunk returns them strong-typed, which
        # would compile the chunk twice. Adding a strong zero makes them strong from the start.
        return jax.tree.map(lambda x: x + jnp.zeros((), x.dtype), lbfgs.init(theta))

    def lbfgs_chunk(theta, state, best, best_loss, mask, t, y, w, h):
        # ``best`` is the lowest-loss iterate seen: a line search that fails at the noise floor
        # can throw the last iterate off, the best one stays.
        hk = dict(zip(("ht", "hs"), h, strict=False))

        def body(carry, _):
            th, st, b, bl = carry
            v, g = value_and_grad(th, t, y, w, mask, *h, state=st)
            better = v < bl
            b, bl = jnp.where(better, th, b), jnp.where(better, v, bl)
            u, st = lbfgs.update(
                g, st, th, value=v, grad=g, value_fn=_loss, t=t, y=y, w=w, mask=mask, **hk
            )
            return (optax.apply_updates(th, u), st, b, bl), (v, jnp.linalg.norm(g))

        carry = (theta, state, best, best_loss)
        (theta, state, best, best_loss), (vs, gs) = jax.lax.scan(body, carry, None, chunk)
        return theta, state, best, best_loss, vs, gs

    def loss(theta, t, y, w, mask, h):
        return _loss(theta, t, y, w, mask, *h)

    shared = (0, 0, 0)
    return (
        jax.jit(jax.vmap(adam_run, in_axes=(0, 0, *shared, 0))),
        jax.jit(jax.vmap(lbfgs_init)),
        jax.jit(jax.vmap(lbfgs_chunk, in_axes=(0, 0, 0, 0, 0, *shared, 0))),
        jax.jit(jax.vmap(loss, in_axes=(0, *shared, 0, 0))),
    )


def initial_guesses(t, y, n: int, starts: int, seed: int = 0) -> np.ndarray:
    """Log-parameter starts for N = n, shape ``(starts, 2n + 2)``; row 0 is deterministic.

    J0 from the first point (0.9 of it when the curve does not start at t = 0); eta_N from the
    slope of the last quarter of the points (capped so that the Kelvin units keep >= 30 % of
    the creep); the remaining creep split evenly over the units; tau log-spaced between twice
    the first positive time and half the last. Other rows: J0 jittered by ~10 %, eta_N by a
    factor ~e, the Kelvin creep split at random (Dirichlet), tau drawn log-uniformly.
    """
    t, y = np.asarray(t, float), np.asarray(y, float)
    j0 = y[0] if t[0] == 0 else 0.9 * y[0]
    q = max(2, len(t) // 4)
    slope = np.polyfit(t[-q:], y[-q:], 1)[0]
    creep = max(y[-1] - j0, 0.05 * y[-1])
    span = t[-1] - t[0]
    viscous = slope * span if slope > 0 else 0.1 * creep
    viscous = min(viscous, 0.7 * creep)
    eta = span / viscous
    kelvin = creep - viscous
    tpos = t[t > 0]
    t_lo = tpos[0] if tpos.size else t[-1] / 1e3
    t_hi = t[-1]
    if n == 1:
        taus = np.array([math.sqrt(t_lo * t_hi)])
    else:
        taus = np.geomspace(2 * t_lo, t_hi / 2, n)
    base = np.log(np.concatenate([[j0, eta], np.full(n, kelvin / n), taus]))
    rng = np.random.default_rng(seed + 1000 * n)
    out = [base]
    for _ in range(starts - 1):
        th = base.copy()
        th[0] += rng.normal(0.0, 0.1)
        th[1] += rng.normal(0.0, 1.0)
        th[2 : 2 + n] = np.log(kelvin * rng.dirichlet(np.ones(n)))
        th[2 + n :] = np.sort(rng.uniform(np.log(t_lo), np.log(t_hi), n))
        out.append(th)
    return np.stack(out)


def _pad(theta: np.ndarray, n: int, k: int) -> np.ndarray:
    """(…, 2n+2) -> (…, 2k+2): inactive units get J = J0 and tau = 1 s (masked anyway)."""
    lead = theta.shape[:-1]
    fill_j = np.repeat(theta[..., :1], k - n, axis=-1)
    fill_tau = np.zeros(lead + (k - n,))
    parts = [theta[..., :2], theta[..., 2 : 2 + n], fill_j, theta[..., 2 + n :], fill_tau]
    return np.concatenate(parts, axis=-1)


def _trim(theta: np.ndarray, n: int, k: int) -> np.ndarray:
    return np.concatenate([theta[:2], theta[2 : 2 + n], theta[2 + k : 2 + k + n]])


@dataclasses.dataclass(frozen=True)
class _Run:
    theta: np.ndarray  # (M, 2 + 2K) the best iterate of each member
    loss: np.ndarray  # (M,) its loss (inf if not finite)
    history: np.ndarray  # (M, iters) loss before each update
    n_iter: int
    converged: np.ndarray  # (M,) bool: the loss stopped decreasing (by ftol) at some chunk


def _optimise(theta, mask, t, y, w, h, max_iter, adam_steps, learning_rate, ftol, chunk, report):
    adam, init, run, loss = _runners(chunk, adam_steps, float(learning_rate))
    theta, mask = jnp.asarray(theta), jnp.asarray(mask)
    hist = []
    if adam_steps > 0:
        theta, vs, gs = adam(theta, mask, t, y, w, h)
        hist.append(np.asarray(vs))
        report("adam", adam_steps, np.asarray(vs)[:, -1], np.asarray(gs)[:, -1])
    state = init(theta)
    best, best_loss = theta, jnp.full(theta.shape[0], jnp.inf, dtype=theta.dtype)
    it, prev = 0, None
    converged = np.zeros(theta.shape[0], bool)
    while it < max_iter:
        theta, state, best, best_loss, vs, gs = run(theta, state, best, best_loss, mask, t, y, w, h)
        vs, gs = np.asarray(vs), np.asarray(gs)[:, -1]
        hist.append(vs)
        it += chunk
        last = vs[:, -1]
        report("lbfgs", it, last, gs)
        if prev is not None:
            with np.errstate(invalid="ignore"):
                done = (prev - last <= ftol * np.abs(last)) | (gs == 0)
            converged |= done
            if np.all(done | ~np.isfinite(last)):
                break
        prev = last
    final = np.asarray(loss(theta, t, y, w, mask, h))
    final = np.where(np.isfinite(final), final, np.inf)
    best_loss = np.where(np.isfinite(best_loss), np.asarray(best_loss), np.inf)
    use_last = final <= best_loss
    theta = np.where(use_last[:, None], np.asarray(theta), np.asarray(best))
    final = np.minimum(final, best_loss)
    return _Run(theta, final, np.concatenate(hist, axis=1), it, converged)


# --------------------------------------------------------------------------- result


@dataclasses.dataclass(frozen=True, eq=False)
class BulkFit:
    """Result of :func:`fit_bulk` (SI: compliances 1/Pa, times s, viscosity Pa s).

    Attributes:
      n_kelvin: N of the chosen model.
      J0, J, tau, eta_N: parameters; ``J`` and ``tau`` tuples of length N, sorted by
        decreasing tau.
      se_J0, se_J, se_tau, se_eta_N: Gauss--Newton standard errors (``inf`` if singular).
      param_names: order of the rows of :attr:`correlation`: J0, eta_N, J_1.., tau_1..
      correlation: ``(2N+2, 2N+2)`` parameter correlation matrix.
      rms_residual: rms of J_fit - J_data, 1/Pa.
      rms_relative: rms of (J_fit - J_data)/J_data.
      time, data, fitted: ``(n,)`` arrays; ``fitted`` is the model at the data times.
      loss_history: mean squared weighted residual per iteration of the winning start
        (Adam warm-up first, then L-BFGS).
      selection: per tried N: ``{"aicc", "bic", "aic", "rss", "rms_relative", "n_params",
        "loss"}``; the chosen N minimises ``selection[N][criterion]``.
      criterion: ``"aicc"``, ``"bic"``, ``"aic"`` or ``"fixed"`` (N was given).
      kind, weighting, n_iter, converged, start_losses (final loss of every start of the
      chosen N), cond (condition number of Jr^T Jr).
      stress: ``None`` for a creep curve; for a curve under a stress history the stress at the
        data times (Pa), and then ``data`` / ``fitted`` are strains (the model by Boltzmann
        superposition) and ``rms_relative`` uses the weights of :func:`_weights`.
    """

    n_kelvin: int
    J0: float
    J: tuple[float, ...]
    tau: tuple[float, ...]
    eta_N: float
    se_J0: float
    se_J: tuple[float, ...]
    se_tau: tuple[float, ...]
    se_eta_N: float
    param_names: tuple[str, ...]
    correlation: np.ndarray
    rms_residual: float
    rms_relative: float
    time: np.ndarray
    data: np.ndarray
    fitted: np.ndarray
    loss_history: np.ndarray
    selection: dict
    criterion: str
    kind: str | None
    weighting: str
    n_iter: int
    converged: bool
    start_losses: tuple[float, ...]
    cond: float
    stress: np.ndarray | None = None

    @property
    def residual(self) -> np.ndarray:
        """J_fit - J_data at the data times, 1/Pa."""
        return self.fitted - self.data

    @property
    def residual_relative(self) -> np.ndarray:
        """(fit - data) / data; under a stress history (fit - data) / max(|data|, 1 % of max
        |data|) (:func:`residual_weights`)."""
        if self.stress is not None:
            return (self.fitted - self.data) * residual_weights(self.data, self.stress, "relative")
        return (self.fitted - self.data) / self.data

    @property
    def params(self) -> np.ndarray:
        """Natural parameters in :attr:`param_names` order."""
        return np.array([self.J0, self.eta_N, *self.J, *self.tau])

    @property
    def std_errors(self) -> np.ndarray:
        return np.array([self.se_J0, self.se_eta_N, *self.se_J, *self.se_tau])

    def compliance(self, t) -> np.ndarray:
        """The fitted J(t), 1/Pa."""
        return compliance(self.J0, self.J, self.tau, self.eta_N, t)

    def strain(self, t) -> np.ndarray:
        """The fitted strain under the data's stress history (piecewise linear through
        (time, stress), held after the last point) at times ``t``, s; needs :attr:`stress`."""
        if self.stress is None:
            raise FitError("strain(t) needs a fit of a curve under a stress history")
        law = self.to_creep_params()
        with jax.enable_x64(True):
            return np.asarray(
                history_response(law, self.time, self.stress, jnp.asarray(t, jnp.float64))
            )

    def to_creep_params(self) -> CreepParams:
        """The bulk element of this fit (see :func:`bulk_element`)."""
        return bulk_element(self.J0, self.J, self.tau, self.eta_N)

    def curve(self, points: int = 200) -> tuple[np.ndarray, np.ndarray]:
        """Dense (time, J_fit) over the data range, log-spaced (with t = 0 if measured)."""
        t = self.time
        tpos = t[t > 0]
        grid = np.geomspace(tpos[0], t[-1], points) if tpos.size else t
        if t[0] == 0:
            grid = np.concatenate([[0.0], grid])
        return grid, self.compliance(grid)

    def summary(self) -> dict:
        """JSON-able dict: parameters, standard errors, rms, N and the criterion values."""
        return {
            "n_kelvin": self.n_kelvin,
            "J0": self.J0,
            "J": list(self.J),
            "tau": list(self.tau),
            "eta_N": self.eta_N,
            "rms_residual": self.rms_residual,
            "rms_relative": self.rms_relative,
            "se": {
                "J0": self.se_J0,
                "J": list(self.se_J),
                "tau": list(self.se_tau),
                "eta_N": self.se_eta_N,
            },
            "criterion": self.criterion,
            "selection": {
                str(n): {k: v for k, v in s.items() if k in ("aicc", "bic", "rms_relative")}
                for n, s in self.selection.items()
            },
            "kind": self.kind,
            "converged": self.converged,
            "stress_history": self.stress is not None,
        }


def _criteria(rss: float, n_points: int, n_kelvin: int) -> dict:
    k = 2 * n_kelvin + 2 + 1  # model parameters + the residual variance
    rss_eff = max(rss, n_points * RESOLUTION**2)
    ll = n_points * math.log(rss_eff / n_points)
    aic = ll + 2 * k
    denom = n_points - k - 1
    aicc = aic + 2 * k * (k + 1) / denom if denom > 0 else math.inf
    return {"aic": aic, "aicc": aicc, "bic": ll + k * math.log(n_points), "n_params": k - 1}


def _sorted_theta(theta: np.ndarray, n: int) -> np.ndarray:
    order = np.argsort(-theta[2 + n :])
    return np.concatenate([theta[:2], theta[2 : 2 + n][order], theta[2 + n :][order]])


def _uncertainty(theta, t, y, w, n, h=()):
    """(se of natural params, correlation, cond) from the Gauss--Newton approximation."""
    mask = jnp.ones(n)
    jr = jax.jacfwd(_residual)(jnp.asarray(theta), t, y, w, mask, *h)
    r = _residual(jnp.asarray(theta), t, y, w, mask, *h)
    sd, corr, cond = gauss_newton(jr, r)
    return np.exp(theta) * sd, corr, cond


# --------------------------------------------------------------------------- entry point


def _curve_arrays(curve):
    """(time, y, kind, stress): y the compliance (stress None) or, for a curve under a stress
    history (:class:`fitting.data.HistoryCurve` or a triple ``(time_s, strain, stress_Pa)``),
    the strain, with the stress at the same times."""
    stress = None
    if isinstance(curve, tuple | list):
        arrays = [np.asarray(a, dtype=float) for a in curve]
        if len(arrays) not in (2, 3):
            raise FitError("a curve tuple is (time_s, compliance) or (time_s, strain, stress_Pa)")
        t_np, y_np = arrays[:2]
        stress = arrays[2] if len(arrays) == 3 else None
        kind = None
    elif hasattr(curve, "stress"):
        t_np, y_np, stress = (
            np.asarray(a, float) for a in (curve.time, curve.strain, curve.stress)
        )
        kind = curve.kind
    else:
        t_np, y_np, kind = (
            np.asarray(curve.time, float),
            np.asarray(curve.compliance, float),
            curve.kind,
        )
    if t_np.ndim != 1 or t_np.shape != y_np.shape or t_np.size < 2:
        raise FitError(f"time and compliance must be 1-D of equal length >= 2, got {t_np.shape}")
    if stress is not None:
        if stress.shape != t_np.shape or not np.all(np.isfinite(stress)) or not stress.any():
            raise FitError("stress_Pa must be finite, one value per time, not all zero")
        if not (np.all(np.isfinite(y_np)) and np.all(np.diff(t_np) > 0)):
            raise FitError("strain must be finite and time strictly increasing")
        return t_np, y_np, kind, stress
    if not (np.all(np.isfinite(y_np)) and np.all(y_np > 0) and np.all(np.diff(t_np) > 0)):
        raise FitError("compliance must be finite and > 0 and time strictly increasing")
    return t_np, y_np, kind, None


def residual_weights(y, stress, weighting):
    """Residual weights: 1/y (relative) or 1/max y; for a strain under a history, relative to
    max(|y|, 1 % of max |y|), so that a recovery towards zero strain keeps a finite weight."""
    if weighting != "relative":
        return np.full_like(y, 1.0 / np.max(np.abs(y)))
    if stress is None:
        return 1.0 / y
    return 1.0 / np.maximum(np.abs(y), 0.01 * np.max(np.abs(y)))


def _creep_part(t, y, stress):
    """A compliance-like curve for the starts: strain / stress on the first stretch of times at
    which the stress is within 50 % of its peak (the first creep), else strain / peak stress."""
    ref = stress[np.argmax(np.abs(stress))]
    on = np.abs(stress) >= 0.5 * abs(ref)
    first = np.flatnonzero(on)
    stop = first[0] + np.argmin(on[first[0] :]) if not on[first[0] :].all() else t.size
    sel = slice(first[0], stop)
    if stop - first[0] >= 4:
        return t[sel], np.abs(y[sel] / stress[sel])
    return t, np.maximum(np.abs(y / ref), 1e-300)


def _knots(stresses, times, length):
    """History knots padded to ``length`` with held points 1 s apart (zero stress change)."""
    pad = length - times.size
    tp = np.concatenate([times, times[-1] + np.arange(1, pad + 1)])
    return tp, np.concatenate([stresses, np.full(pad, stresses[-1])])


def fit_bulk(curve, n_kelvin: int | str = "auto", **options) -> BulkFit:
    """Fit J(t) = J0 + t/eta_N + sum_i J_i (1 - exp(-t/tau_i)) to a creep curve.

    Args:
      curve: a :class:`fitting.data.CreepCurve`, or a pair ``(time_s, compliance_per_Pa)``.
      n_kelvin: N in 1..``n_max``, or ``"auto"`` to choose it by ``criterion``.
      n_max: largest N tried by ``"auto"`` (at most 4).
      criterion: ``"aicc"`` (corrected AIC), ``"bic"`` or ``"aic"``.
      starts: number of starts per N (start 0 deterministic, others jittered with ``seed``).
      max_iter: L-BFGS iterations at most (rounded up to a multiple of ``chunk``).
      adam_steps, learning_rate: Adam warm-up in log-parameter space (0 steps: none).
      weighting: ``"relative"`` or ``"absolute"`` residuals.
      ftol: stop when no start lowers its loss by more than ``ftol`` (relative) in a chunk.
      chunk: iterations per compiled L-BFGS call (progress is reported after each).
      progress: called with ``{"phase", "iter", "loss", "grad_norm", "elapsed"}``
        after each chunk; loss and grad_norm map N to the best start of that N.
    Returns:
      :class:`BulkFit`. (One curve of :func:`fit_bulk_many`.)
    """
    return fit_bulk_many([curve], n_kelvin, **options)[0]


def fit_bulk_many(
    curves,
    n_kelvin: int | str = "auto",
    *,
    n_max: int = N_MAX,
    criterion: str = "aicc",
    starts: int = 4,
    max_iter: int = 500,
    adam_steps: int = 50,
    learning_rate: float = 0.05,
    seed: int = 0,
    weighting: str = "relative",
    ftol: float = 1e-10,
    chunk: int = 25,
    progress: Callable[[dict], None] | None = None,
) -> list[BulkFit]:
    """:func:`fit_bulk` of several curves at once: every (curve, N, start) is one member of a
    single ``jax.vmap`` batch (one compilation, one optimiser loop), each curve then gets its
    own N selection and uncertainty. Options as :func:`fit_bulk`, the same for every curve.

    Curves of different lengths are padded to the longest with zero-weight points (the last
    point repeated) and their weights scaled by sqrt(n_longest / n_curve), so each member's
    loss is the mean over its own points: the same objective as its fit alone. A curve's result
    equals its :func:`fit_bulk` up to the stopping rule: the batch iterates until every member
    has stopped, a member that converged earlier keeps its best iterate (differences of order
    ``ftol`` in the loss). ``progress``: loss / grad_norm map N to the worst curve's best start.

    Returns one :class:`BulkFit` per curve, in order.
    """
    if isinstance(curves, tuple) and len(curves) == 2 and np.ndim(curves[0]) == 1:
        raise FitError("fit_bulk_many takes a list of curves; use fit_bulk for one")
    data = [_curve_arrays(c) for c in curves]
    if not data:
        raise FitError("fit_bulk_many: no curves given")
    if criterion not in CRITERIA:
        raise FitError(f"criterion = {criterion!r} is not one of {list(CRITERIA)}")
    if weighting not in WEIGHTINGS:
        raise FitError(f"weighting = {weighting!r} is not one of {list(WEIGHTINGS)}")
    if not 1 <= n_max <= N_MAX:
        raise FitError(f"n_max must be in 1..{N_MAX}, got {n_max!r}")
    if n_kelvin == "auto":
        ns_all = list(range(1, n_max + 1))
    elif isinstance(n_kelvin, int) and not isinstance(n_kelvin, bool) and 1 <= n_kelvin <= N_MAX:
        ns_all = [n_kelvin]
    else:
        raise FitError(f"n_kelvin must be 'auto' or an integer in 1..{N_MAX}, got {n_kelvin!r}")
    for name, v in (("starts", starts), ("max_iter", max_iter), ("chunk", chunk)):
        if not (isinstance(v, int) and v >= 1):
            raise FitError(f"{name} must be an integer >= 1, got {v!r}")
    if not (isinstance(adam_steps, int) and adam_steps >= 0):
        raise FitError(f"adam_steps must be an integer >= 0, got {adam_steps!r}")
    if not learning_rate > 0:
        raise FitError(f"learning_rate must be > 0, got {learning_rate!r}")
    ns_c = []
    for c, (t_np, *_) in enumerate(data):
        ns = [n for n in ns_all if t_np.size > 2 * n + 2]
        if not ns:
            which = f"curve {c}: " if len(data) > 1 else ""
            raise FitError(
                f"{which}{t_np.size} points are too few for {n_kelvin!r} Kelvin units "
                f"(N units need more than 2N + 2 points)"
            )
        ns_c.append(ns)

    t_start = _time.perf_counter()
    k = N_MAX  # every N padded to the same shape: one compilation per number of members
    length = max(d[0].size for d in data)
    weights = [residual_weights(y, s, weighting) for _, y, _, s in data]
    # stress histories (knots at the data times, piecewise linear); a creep curve in a batch
    # with histories is a unit step at t = 0 (its y is then J(t) = the strain per unit stress)
    with_h = any(d[3] is not None for d in data)
    knots = (
        [(d[0], d[3]) if d[3] is not None else (np.zeros(1), np.ones(1)) for d in data]
        if with_h
        else []
    )
    h_len = max((kt.size for kt, _ in knots), default=0)
    thetas, masks, mt, my, mw, mht, mhs, member_n, member_c = [], [], [], [], [], [], [], [], []
    for c, ((t_np, y_np, _, s_np), w_np, ns) in enumerate(zip(data, weights, ns_c, strict=True)):
        pad = length - t_np.size
        scale = math.sqrt(length / t_np.size)
        tp = np.concatenate([t_np, np.full(pad, t_np[-1])])
        yp = np.concatenate([y_np, np.full(pad, y_np[-1])])
        wp = np.concatenate([w_np * scale if pad else w_np, np.zeros(pad)])
        t_g, y_g = (t_np, y_np) if s_np is None else _creep_part(t_np, y_np, s_np)
        for n in ns:
            thetas.append(_pad(initial_guesses(t_g, y_g, n, starts, seed), n, k))
            masks.append(np.tile((np.arange(k) < n).astype(float), (starts, 1)))
            member_n += [n] * starts
            member_c += [c] * starts
        m_c = len(ns) * starts
        mt.append(np.tile(tp, (m_c, 1)))
        my.append(np.tile(yp, (m_c, 1)))
        mw.append(np.tile(wp, (m_c, 1)))
        if with_h:
            kt, ks = _knots(knots[c][1], knots[c][0], h_len)
            mht.append(np.tile(kt, (m_c, 1)))
            mhs.append(np.tile(ks, (m_c, 1)))
    member_n, member_c = np.asarray(member_n), np.asarray(member_c)

    def report(phase, it, losses, gnorms):
        if progress is None:
            return
        best = {}
        for n in ns_all:
            worst = None
            for c in range(len(data)):
                sel = np.flatnonzero((member_n == n) & (member_c == c) & np.isfinite(losses))
                if sel.size:
                    b = sel[np.argmin(losses[sel])]
                    if worst is None or losses[b] > worst[0]:
                        worst = (float(losses[b]), float(gnorms[b]))
            if worst is not None:
                best[n] = worst
        progress(
            {
                "phase": phase,
                "iter": it,
                "loss": {n: v[0] for n, v in best.items()},
                "grad_norm": {n: v[1] for n, v in best.items()},
                "elapsed": _time.perf_counter() - t_start,
            }
        )

    with jax.enable_x64(True):
        run = _optimise(
            np.concatenate(thetas),
            np.concatenate(masks),
            jnp.asarray(np.concatenate(mt), dtype=jnp.float64),
            jnp.asarray(np.concatenate(my), dtype=jnp.float64),
            jnp.asarray(np.concatenate(mw), dtype=jnp.float64),
            tuple(jnp.asarray(np.concatenate(a), dtype=jnp.float64) for a in (mht, mhs) if a),
            max_iter,
            adam_steps,
            learning_rate,
            ftol,
            chunk,
            report,
        )
        results = []
        for c, ((t_np, y_np, kind, s_np), w_np, ns) in enumerate(
            zip(data, weights, ns_c, strict=True)
        ):
            t = jnp.asarray(t_np, dtype=jnp.float64)
            y = jnp.asarray(y_np, dtype=jnp.float64)
            w = jnp.asarray(w_np, dtype=jnp.float64)
            h = () if s_np is None else (jnp.asarray(t_np), jnp.asarray(s_np))
            results.append(
                _finish(run, member_n, member_c == c, ns, k, t_np, y_np, w_np, t, y, w, h, kind,
                        criterion, weighting, s_np)
            )  # fmt: skip
    return results


def _finish(
    run, member_n, of_curve, ns, k, t_np, y_np, w_np, t, y, w, h, kind, criterion, weighting, stress
):
    """One curve's :class:`BulkFit` from the batch's optimiser run (its members ``of_curve``)."""
    n_pts = t_np.size
    best, selection = {}, {}
    for n in ns:
        sel = np.flatnonzero((member_n == n) & of_curve)
        if not np.isfinite(run.loss[sel]).any():
            raise FitError(f"every start of the N = {n} fit ended in a non-finite loss")
        b = int(sel[np.argmin(run.loss[sel])])
        theta = _sorted_theta(_trim(run.theta[b], n, k), n)
        fitted = np.asarray(_model(jnp.asarray(theta), t, jnp.ones(n), *h))
        rss = float(np.sum(((fitted - y_np) * w_np) ** 2))
        rel = float(np.sqrt(np.mean(((fitted - y_np) * (w_np if h else 1.0 / y_np)) ** 2)))
        selection[n] = {**_criteria(rss, n_pts, n), "rss": rss, "rms_relative": rel}
        selection[n]["loss"] = float(run.loss[b])
        best[n] = (b, theta, fitted, run.loss[sel])
    if len(ns) == 1:
        chosen, crit_name = ns[0], "fixed"
    else:
        chosen = min(ns, key=lambda n: (selection[n][criterion], n))
        crit_name = criterion
    b, theta, fitted, start_losses = best[chosen]
    se, corr, cond = _uncertainty(theta, t, y, w, chosen, h)

    n = chosen
    p = np.exp(theta)
    names = ("J0", "eta_N", *(f"J_{i + 1}" for i in range(n)), *(f"tau_{i + 1}" for i in range(n)))
    return BulkFit(
        n_kelvin=n,
        J0=float(p[0]),
        J=tuple(float(x) for x in p[2 : 2 + n]),
        tau=tuple(float(x) for x in p[2 + n :]),
        eta_N=float(p[1]),
        se_J0=float(se[0]),
        se_J=tuple(float(x) for x in se[2 : 2 + n]),
        se_tau=tuple(float(x) for x in se[2 + n :]),
        se_eta_N=float(se[1]),
        param_names=names,
        correlation=corr,
        rms_residual=float(np.sqrt(np.mean((fitted - y_np) ** 2))),
        rms_relative=selection[n]["rms_relative"],
        time=t_np,
        data=y_np,
        fitted=fitted,
        loss_history=run.history[b],
        selection=selection,
        criterion=crit_name,
        kind=kind,
        weighting=weighting,
        n_iter=run.n_iter,
        converged=bool(run.converged[b]),
        start_losses=tuple(float(x) for x in start_losses),
        cond=cond,
        stress=None if stress is None else np.asarray(stress, float),
    )
