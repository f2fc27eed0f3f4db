"""Parameter uncertainty of a least-squares fit in the Gauss–Newton approximation.

At the optimum theta (log parameters) with weighted residuals r (n_used,) and their Jacobian
Jr = d r / d theta (n_used, p): s^2 = r.r / (n_used - p) (the residual variance, the noise
level the data show) and cov(theta) = s^2 (Jr^T Jr)^-1. The standard error of a parameter
x = exp(theta) follows by the delta method, se(x) = x se(theta); the correlation matrix is the
same in both parametrisations. Valid where the model is near-linear in theta over +-se (small
noise) and the residuals are independent with one variance; a parameter the data do not
determine shows as a large se and correlations near +-1, not as a small number.
"""

from __future__ import annotations

import math

import numpy as np

# Jr^T Jr with a larger condition number is numerically singular in float64 (an over-
# parametrised model): the standard errors are then reported as inf, the correlation as nan.
COND_MAX = 1e14


def gauss_newton(jr, r, n_used: int | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """(se of theta (p,), correlation (p, p), condition number of Jr^T Jr).

    ``jr``: (n, p) Jacobian of the residuals ``r`` (n,) w.r.t. theta; ``n_used``: the number of
    residuals that carry data (rows of zero weight excluded from the degrees of freedom;
    default n).
    """
    jr, r = np.asarray(jr, float), np.asarray(r, float)
    p = jr.shape[1]
    n_used = r.shape[0] if n_used is None else int(n_used)
    s2 = float(r @ r) / max(n_used - p, 1)
    jtj = jr.T @ jr
    lam = np.linalg.eigvalsh(jtj)
    cond = float(lam[-1] / lam[0]) if lam[0] > 0 else math.inf
    if not (np.isfinite(cond) and cond < COND_MAX):
        return np.full(p, np.inf), np.full((p, p), np.nan), cond
    cov = s2 * np.linalg.inv(jtj)
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sd, sd)
    np.fill_diagonal(corr, 1.0)
    return sd, corr, cond
