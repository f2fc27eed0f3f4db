"""Closed-form bulk fit (fitting/bulk.py) and ``dem-jax fit`` (fitting/modes.py, dem_jax_cli).

Synthetic curves are sampled like the shipped PEG curve (t = 0 and 60 log-spaced times on
0.5-3000 s). Fits of equal shape share one compilation, so the file stays well under a minute.
"""

import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import h5py
import numpy as np
import pytest

from dem_jax import creep
from dem_jax.config import ConfigError, shipped
from dem_jax_cli import main
from fitting import bulk
from fitting.data import CreepCurve, builtin_path, load_curve, save_curve
from fitting.modes import plot_bulk, resolve_config

T = np.concatenate([[0.0], np.geomspace(0.5, 3000.0, 60)])
PEG = dict(J0=1.82e-5, J=(2.90e-5, 1.64e-5), tau=(441.70, 58.62), eta_N=2.17e8)
ONE = dict(J0=1.82e-5, J=(4.5e-5,), tau=(200.0,), eta_N=2.17e8)
REPO = Path(__file__).resolve().parents[1]


def curve_of(p, noise=0.0, seed=0):
    j = bulk.compliance(p["J0"], p["J"], p["tau"], p["eta_N"], T)
    if noise:
        j = j * (1.0 + noise * np.random.default_rng(seed).standard_normal(T.size))
    return (T, j)


def natural(p):
    return np.array([p["J0"], p["eta_N"], *p["J"], *p["tau"]])


@pytest.fixture(scope="module")
def peg_fit():
    return bulk.fit_bulk(load_curve(builtin_path("peg1500")))


# --------------------------------------------------------------------------- recovery


@pytest.mark.parametrize("p", [ONE, PEG], ids=["1-kelvin", "2-kelvin"])
def test_noise_free_recovery(p):
    n = len(p["J"])
    f = bulk.fit_bulk(curve_of(p), n_kelvin=n)
    assert f.n_kelvin == n and f.criterion == "fixed"
    np.testing.assert_allclose(f.params, natural(p), rtol=1e-4)  # the brief asks for 1 %
    assert f.rms_relative < 1e-8
    assert f.converged
    assert f.loss_history[-1] < 1e-6 * f.loss_history[0]


def test_noisy_recovery_within_standard_errors():
    f = bulk.fit_bulk(curve_of(PEG, noise=0.01, seed=3), n_kelvin=2)
    se = f.std_errors
    assert np.all(np.isfinite(se)) and np.all(se > 0)
    z = (f.params - natural(PEG)) / se
    assert np.all(np.abs(z) < 3.0), dict(zip(f.param_names, z, strict=True))
    # noise level recovered: rms relative residual close to the 1 % put in
    assert 0.007 < f.rms_relative < 0.013
    c = f.correlation
    assert c.shape == (6, 6)
    np.testing.assert_allclose(c, c.T, atol=1e-12)
    np.testing.assert_allclose(np.diag(c), 1.0)
    assert np.all(np.abs(c) <= 1.0 + 1e-9)


def test_standard_errors_match_monte_carlo_scatter():
    """Gauss-Newton s.e. agree with the scatter of the estimates over 12 noise seeds.

    (Checked once with 40 seeds: ratios 0.82-1.12.) With 12 seeds the sample std is itself
    uncertain by ~20 %, so the bound is a factor 1.6 either way.
    """
    fits = [bulk.fit_bulk(curve_of(PEG, 0.01, s), n_kelvin=2) for s in range(12)]
    p = np.array([f.params for f in fits])
    se = np.array([f.std_errors for f in fits])
    ratio = np.std(p, axis=0, ddof=1) / np.mean(se, axis=0)
    assert np.all((ratio > 1 / 1.6) & (ratio < 1.6)), ratio
    z = (p - natural(PEG)) / se
    assert np.mean(np.abs(z) < 3.0) > 0.95


def test_selection_picks_two_for_peg_like_curve():
    for noise in (0.0, 0.01):
        f = bulk.fit_bulk(curve_of(PEG, noise=noise, seed=1))
        assert f.n_kelvin == 2, (noise, {n: s["aicc"] for n, s in f.selection.items()})
        assert sorted(f.selection) == [1, 2, 3, 4]
        assert f.criterion == "aicc"
    f = bulk.fit_bulk(curve_of(ONE, noise=0.01, seed=1), criterion="bic")
    assert f.n_kelvin == 1


def test_shipped_peg_curve_fits_published_parameters(peg_fit):
    f = peg_fit
    assert f.n_kelvin == 2
    assert f.rms_relative < 1e-3
    np.testing.assert_allclose(f.params, natural(PEG), rtol=0.02)
    assert f.tau[0] > f.tau[1]  # sorted: longest retardation first, as in the paper
    assert f.kind == "compression"
    assert len(f.start_losses) == 4


# --------------------------------------------------------------------------- pieces


def test_bulk_element_reproduces_the_fit(peg_fit):
    el = peg_fit.to_creep_params()
    np.testing.assert_allclose(np.asarray(el.k_maxwell), 1 / peg_fit.J0)
    np.testing.assert_allclose(np.asarray(el.c_maxwell), peg_fit.eta_N)
    np.testing.assert_allclose(el.k_kelvin, 1 / np.array(peg_fit.J))
    np.testing.assert_allclose(el.c_kelvin, np.array(peg_fit.tau) / np.array(peg_fit.J))
    np.testing.assert_allclose(
        np.asarray(creep.compliance(el, T)), peg_fit.compliance(T), rtol=1e-12
    )
    creep.validate(el)


def test_initial_guess_is_sane():
    th = bulk.initial_guesses(*curve_of(PEG), n=2, starts=3)
    assert th.shape == (3, 6) and np.all(np.isfinite(th))
    p = np.exp(th[0])
    assert p[0] == pytest.approx(PEG["J0"])
    assert T[1] < p[4] < p[5] < T[-1]
    # the deterministic start is reproducible, the others depend on the seed
    np.testing.assert_array_equal(th, bulk.initial_guesses(*curve_of(PEG), n=2, starts=3))


def test_fit_errors():
    with pytest.raises(bulk.FitError, match="too few"):
        bulk.fit_bulk((T[:5], curve_of(PEG)[1][:5]), n_kelvin=2)
    with pytest.raises(bulk.FitError, match="n_kelvin"):
        bulk.fit_bulk(curve_of(PEG), n_kelvin=5)
    with pytest.raises(bulk.FitError, match="criterion"):
        bulk.fit_bulk(curve_of(PEG), criterion="r2")
    with pytest.raises(bulk.FitError, match="starts"):
        bulk.fit_bulk(curve_of(PEG), starts=0)


def test_import_keeps_x64_off():
    code = (
        "import jax\n"
        "import fitting.bulk, fitting.modes, fitting.data, dem_jax_cli\n"
        "assert not jax.config.jax_enable_x64\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin", "JAX_PLATFORMS": "cpu"},
    )
    assert r.returncode == 0, r.stderr[-2000:]


def test_fit_runs_in_float64_with_x64_off():
    import jax

    with jax.enable_x64(False):
        f = bulk.fit_bulk(curve_of(ONE), n_kelvin=1)
        assert not jax.config.jax_enable_x64
    assert f.fitted.dtype == np.float64
    assert f.rms_relative < 1e-9
    np.testing.assert_allclose(f.params, natural(ONE), rtol=1e-6)


# --------------------------------------------------------------------------- command line


def test_default_config_is_the_shipped_file():
    # plain `dem-jax fit` reads configs/fit_bulk_peg1500.toml through the package data
    text = (REPO / "configs" / "fit_bulk_peg1500.toml").read_text()
    assert shipped("fit_bulk_peg1500") == tomllib.loads(text)
    cfg = resolve_config(tomllib.loads(text))
    assert cfg["fit"]["mode"] == "bulk" and cfg["fit"]["data"] == "builtin:peg1500"
    assert cfg["fit"]["n_kelvin"] == "auto"


def test_cli_default_fit(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "res" / "peg.h5"
    assert main(["fit", "--out", str(out)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1
    res = json.loads(lines[0])
    for key in ("J0", "J", "tau", "eta_N", "rms_residual", "n_kelvin"):
        assert key in res
    assert res["n_kelvin"] == 2 and len(res["J"]) == 2 and len(res["tau"]) == 2
    np.testing.assert_allclose([res["J0"], *res["J"]], [1.82e-5, 2.90e-5, 1.64e-5], rtol=0.02)
    try:  # the plot is an optional extra ("plot", also in "test"); without it: no PNG
        import matplotlib  # noqa: F401
    except ImportError:
        assert res["plot"] is None and not out.with_suffix(".png").exists()
    else:
        assert res["plot"] == str(out.with_suffix(".png"))
        assert out.with_suffix(".png").stat().st_size > 1000
    assert not list(out.parent.glob("*.tmp-*"))
    with h5py.File(out) as fh:
        cfg = json.loads(fh.attrs["config"])
        assert cfg["fit"]["mode"] == "bulk"
        assert fh.attrs["n_kelvin"] == 2 and fh.attrs["kind"] == "compression"
        t = fh["data/time_s"][()]
        assert t.shape == (61,)
        fitted, resid = fh["fit/compliance_per_Pa"][()], fh["fit/residual_per_Pa"][()]
        np.testing.assert_allclose(fitted - fh["data/compliance_per_Pa"][()], resid)
        assert fh["fit/curve_time_s"].shape == fh["fit/curve_compliance_per_Pa"].shape
        assert fh["fit/loss_history"].ndim == 1
        assert fh["parameters/J"].shape == (2,) and fh["parameters/se_tau"].shape == (2,)
        assert fh["parameters/correlation"].shape == (6, 6)
        assert json.loads(fh["parameters/correlation"].attrs["names"])[0] == "J0"
        np.testing.assert_allclose(fh["parameters/J0"][()], res["J0"])
        assert list(fh["selection/n_kelvin"][()]) == [1, 2, 3, 4]
        np.testing.assert_allclose(fh["element/k_kelvin"][()], 1 / np.array(res["J"]))
        assert "Purwar" in json.loads(fh["data"].attrs["metadata"])["source"]


def test_cli_config_relative_data_and_overrides(tmp_path, capsys, monkeypatch):
    d = tmp_path / "study"
    d.mkdir()
    c = load_curve(builtin_path())
    save_curve(CreepCurve(c.time, c.compliance, "shear", {"material": "copy"}), d / "cur.csv")
    (d / "fit.toml").write_text(
        '[fit]\nmode = "bulk"\ndata = "cur.csv"\nn_kelvin = 2\n[output]\nplot = false\n'
    )
    monkeypatch.chdir(tmp_path)
    assert main(["fit", "study/fit.toml", "--set", "output.path=o.h5"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["n_kelvin"] == 2 and res["kind"] == "shear" and res["plot"] is None
    assert (tmp_path / "o.h5").exists() and not (tmp_path / "o.png").exists()
    # --data (relative to the cwd) replaces fit.data; --set replaces n_kelvin
    monkeypatch.chdir(d)
    assert main(["fit", "fit.toml", "--data", "cur.csv", "--set", "fit.kind=shear"]) == 0
    assert json.loads(capsys.readouterr().out)["n_kelvin"] == 2
    assert (d / "fit_bulk.h5").exists()


@pytest.mark.parametrize(
    "sets, match",
    [
        (["fit.bogus=1"], "unknown config key 'fit.bogus'"),
        (["fit.mode=dem"], "unknown config key 'fit.adam_steps'"),
        (["fit.mode=magic"], "fit.mode = 'magic' is not one of"),
        (["fit.n_kelvin=three"], 'fit.n_kelvin must be "auto" or an integer 1..4'),
        (["fit.n_kelvin=5"], "fit.n_kelvin must be"),
        (["fit.starts=0"], "fit.starts must be > 0"),
        (["fit.data=builtin:margarine"], "no built-in curve 'margarine'"),
        (["fit.data=missing.csv"], "does not exist"),
        (["fit.kind=shear"], "says kind = 'compression'"),
    ],
)
def test_cli_config_errors(tmp_path, capsys, monkeypatch, sets, match):
    monkeypatch.chdir(tmp_path)
    args = ["fit", "--out", str(tmp_path / "x.h5")]
    for s in sets:
        args += ["--set", s]
    assert main(args) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert re.search(match, captured.err), captured.err
    assert not (tmp_path / "x.h5").exists()


def test_dem_mode_has_its_own_schema():
    """The bulk keys do not belong to a DEM fit; a DEM fit needs its scene."""
    raw = shipped("fit_bulk_peg1500")
    raw["fit"]["mode"] = "dem"
    with pytest.raises(ConfigError, match="unknown config key 'fit.adam_steps'"):
        resolve_config(raw)
    with pytest.raises(ConfigError, match="missing config key 'fit.scene'"):
        resolve_config({"fit": {"mode": "dem"}})


def test_plot_skipped_without_matplotlib(tmp_path, capsys, monkeypatch, peg_fit):
    for name in list(sys.modules):
        if name == "matplotlib" or name.startswith("matplotlib."):
            monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    c = load_curve(builtin_path())
    assert plot_bulk(tmp_path / "p.png", peg_fit, c) is False
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "matplotlib is not installed" in err[0]
    assert not (tmp_path / "p.png").exists()


# --------------------------------------------------------------------------- creep-recovery


def creep_recovery_curve(p, sigma=100.0, t1=1500.0, ramp=1.0):
    """Strain of the PEG-like law under creep to t1 then recovery (linear ramps of ``ramp`` s),
    by superposition; the data times include the knots, so the stress interpolated linearly
    between the samples is the applied history."""
    knots_t = np.array([0.0, ramp, t1, t1 + ramp])
    knots_s = np.array([0.0, sigma, sigma, 0.0])
    creep_t = np.concatenate([[0.0, 0.5 * ramp], np.geomspace(ramp, t1, 40)])
    t = np.concatenate([creep_t, t1 + np.concatenate([[0.5 * ramp], np.geomspace(ramp, t1, 30)])])
    law = bulk.bulk_element(p["J0"], p["J"], p["tau"], p["eta_N"])
    strain = np.asarray(creep.history_response(law, knots_t, knots_s, t))
    return t, strain, np.interp(t, knots_t, knots_s)


@pytest.mark.slow
def test_creep_recovery_fit_recovers_the_law_and_decorrelates_eta_n():
    """A synthetic creep (1500 s) + recovery (1500 s) curve: the bulk fit by superposition
    recovers every parameter within 1 %, and the correlation of eta_N with the slowest Kelvin
    unit (J_1, tau_1: tau 442 s) is smaller than that of the creep-only fit of the same creep."""
    t, strain, stress = creep_recovery_curve(PEG)
    both = bulk.fit_bulk((t, strain, stress), n_kelvin=2, starts=4)
    np.testing.assert_allclose(both.params, natural(PEG), rtol=0.01)
    assert both.stress is not None and both.rms_relative < 1e-6
    # the creep part alone, as a compliance curve (held stress: strain / sigma after the ramp)
    held = (t >= 1.0) & (t <= 1500.0)
    creep_only = bulk.fit_bulk((t[held] - 0.5, strain[held] / 100.0), n_kelvin=2, starts=4)
    names = both.param_names
    i_eta = names.index("eta_N")
    corr = {}
    for label, f in (("creep only", creep_only), ("creep-recovery", both)):
        corr[label] = max(abs(f.correlation[i_eta, names.index(n)]) for n in ("J_1", "tau_1"))
    print("eta_N / slow-Kelvin |correlation|:", corr)
    assert corr["creep-recovery"] < corr["creep only"]
