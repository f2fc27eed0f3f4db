"""Pure helpers of benchmarks/bench_tradeoff.py (error metrics, dt choice, Pareto front, the
linear-law fit, the N-unit laws); no simulation."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

_BENCH = Path(__file__).resolve().parent.parent / "benchmarks"
sys.path.insert(0, str(_BENCH))
_spec = importlib.util.spec_from_file_location("bench_tradeoff", _BENCH / "bench_tradeoff.py")
bt = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bt)


def test_error_metrics():
    t = np.linspace(0.0, 1.0, 101)
    ref = 1.0 + t
    # a uniform 1% offset: rel rms = 0.01 exactly (to rounding), pointwise max 1% too
    assert bt.rel_rms_err(1.01 * ref, ref) == pytest.approx(0.01, rel=1e-12)
    assert bt.max_rel_err(1.01 * ref, ref, t, 0.5) == pytest.approx(0.01, rel=1e-12)
    # an error confined to t < t_min is invisible to max_rel_err, seen by rel_rms_err
    j = ref.copy()
    j[:10] *= 1.5
    assert bt.max_rel_err(j, ref, t, 0.5) == 0.0
    assert bt.rel_rms_err(j, ref) > 0.05
    with pytest.raises(ValueError, match="no record"):
        bt.max_rel_err(j, ref, t, 2.0)


def test_steps_per_record_keeps_dt_below_the_fraction():
    for limit in (9.5e-6, 3.1e-5, 1e-3):
        for f in (0.05, 0.25, 0.9):
            k = bt.steps_per_record(limit, f)
            dt = bt.RECORD_S / k
            assert dt <= f * limit * (1 + 1e-12)
            # and it is the largest such dt: one step fewer per record would exceed it
            assert k == 1 or bt.RECORD_S / (k - 1) > f * limit
    with pytest.raises(ValueError):
        bt.steps_per_record(0.0, 0.5)


def test_pareto_front():
    pts = [(1.0, 1.0), (2.0, 0.5), (3.0, 0.7), (0.5, 2.0), (4.0, 0.1), (2.0, 0.4)]
    front = bt.pareto_front(pts)
    # (2, 0.5) is dominated by (2, 0.4), (3, 0.7) by (2, 0.4)
    assert [pts[i] for i in front] == [(0.5, 2.0), (1.0, 1.0), (2.0, 0.4), (4.0, 0.1)]


def test_fit_linear_recovers_a_kelvin_voigt_curve():
    t = np.linspace(0.01, 1.0, 50)
    k, c = 300.0, 30.0
    j = -np.expm1(-t * k / c) / k
    kf, cf, rms = bt.fit_linear(t, j)
    # exact data: least squares converges to the generating law (tolerance of the solver)
    assert kf == pytest.approx(k, rel=1e-5) and cf == pytest.approx(c, rel=1e-5)
    assert rms < 1e-6


def test_kelvin_law_keeps_the_total_kelvin_compliance():
    for n in (1, 2, 3, 4):
        law = bt.kelvin_law(n)
        assert len(law["k_kelvin"]) == n == len(law["c_kelvin"])
        assert sum(1.0 / k for k in law["k_kelvin"]) == pytest.approx(7e-4, rel=1e-12)
        taus = np.asarray(law["c_kelvin"]) / np.asarray(law["k_kelvin"])
        assert taus.min() >= 0.01 * (1 - 1e-12) and taus.max() <= 0.1 * (1 + 1e-12)
        half = bt.kelvin_law(n, 0.5)
        assert half["k_maxwell"] == 0.5 * law["k_maxwell"]
