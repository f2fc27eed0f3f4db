"""DEM fit: recovery of known contact parameters, calibration, gradients, the command line."""

import dataclasses
import json
import re

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dem_jax import creep, scenes
from dem_jax.config import ConfigError, load_toml
from dem_jax_cli import main
from fitting import dem
from fitting.data import CreepCurve, save_curve

# A small lattice column (36 spheres, 10000 steps); contact time constants 0.04 s (Kelvin),
# 0.2 s (Maxwell), resolved by the data window 20 ms .. 0.2 s. The load ramp
# (10 ms) spans ~15 periods of the column's lowest elastic mode: the lattice is nearly
# undamped, and with a 4 ms ramp its ringing reached 2% of the compliance, enough to leave the
# fits in local minima (the inverse problem is ill-conditioned: 0.1% rms in the curve moves
# parameters by tens of percent).
OV = ["lattice.counts=[3, 3, 4]", "time.record_every=50", "load.ramp=0.01", "time.dt=2e-5"]
# One Kelvin unit (4 parameters): with two, the 2% recovery is beyond what a one-decade curve
# carrying 0.1-0.3% ringing determines (measured: the pipeline then swapped and mixed the units;
# bulk-fit standard errors of the time constants ~50%).
TRUE = creep.CreepParams(k_maxwell=1e3, c_maxwell=200.0, k_kelvin=[2e3], c_kelvin=[80.0])
T_DATA = np.geomspace(0.02, 0.2, 25)


@pytest.fixture(scope="module")
def raw():
    return load_toml("configs/lattice_creep.toml")


@pytest.fixture(scope="module")
def synthetic(raw):
    prob = dem.make_problem(raw, T_DATA, np.ones_like(T_DATA), TRUE, None, overrides=OV)
    return np.asarray(jax.jit(prob.simulate)(jnp.asarray(prob.theta_fixed)))


@pytest.mark.slow
def test_refinement_recovers_known_parameters_from_a_start_30_percent_off(raw, synthetic):
    """Levenberg-Marquardt through the rollout alone (no bulk fit, no calibration).

    The start moves every parameter by 30% (the Kelvin time constant by 1.9x).
    """
    start = creep.CreepParams(k_maxwell=1.3e3, c_maxwell=140.0, k_kelvin=[1.4e3], c_kelvin=[104.0])
    prob = dem.make_problem(raw, T_DATA, synthetic, start, None, overrides=OV)
    res = dem.refine(prob, prob.theta_fixed, max_iter=14)
    err = np.exp(res.theta) / np.exp(dem._theta(TRUE)) - 1.0
    assert np.max(np.abs(err)) < 0.02, err
    assert res.loss_history[-1] < 1e-6 * res.loss_history[0]
    assert not res.events


def test_pipeline_recovers_known_parameters(raw, synthetic):
    """bulk fit -> lattice-scaled guess -> calibration -> refinement: within 2%."""
    fit = dem.fit_dem(
        raw, T_DATA, synthetic, n_kelvin=1, shear_ratio=None, overrides=OV, max_iter=6
    )
    err = np.exp(dem._theta(fit.normal)) / np.exp(dem._theta(TRUE)) - 1.0
    assert np.max(np.abs(err)) < 0.02, err
    assert fit.rms_relative < 1e-3


def test_calibration_removes_a_common_scale(raw, synthetic):
    """Contacts 2x too compliant everywhere: one calibration run finds the factor 2 (the bulk
    compliance of a linear network of identical contacts is proportional to theirs)."""
    soft = jax.tree_util.tree_map(lambda x: np.asarray(x) / 2.0, TRUE)
    prob = dem.make_problem(raw, T_DATA, synthetic, soft, None, overrides=OV)
    theta, rho = dem.calibrate(prob, prob.theta_fixed)
    assert rho == pytest.approx(2.0, rel=2e-3)
    np.testing.assert_allclose(np.exp(theta), np.exp(dem._theta(TRUE)), rtol=2e-3)


def test_loss_gradient_equals_central_differences(raw, synthetic):
    start = jax.tree_util.tree_map(lambda x: np.asarray(x) * 1.1, TRUE)
    ov = ["lattice.counts=[3, 3, 3]", "time.record_every=50", "load.ramp=0.004", "time.dt=2e-5"]
    prob = dem.make_problem(raw, T_DATA[:10], synthetic[:10], start, None, overrides=ov)
    theta = jnp.asarray(prob.theta_fixed)
    g = np.asarray(jax.jit(jax.grad(prob.loss))(theta))
    lf = jax.jit(prob.loss)
    for k in range(len(theta)):
        h = 1e-5
        e = jnp.zeros_like(theta).at[k].set(h)
        fd = (float(lf(theta + e)) - float(lf(theta - e))) / (2 * h)
        assert g[k] == pytest.approx(fd, rel=1e-4, abs=1e-9 * np.abs(g).max()), (k, g[k], fd)


def test_cli_dem_fit_end_to_end(tmp_path, raw, synthetic, capsys):
    curve = CreepCurve(
        time=T_DATA,
        compliance=synthetic,
        kind="compression",
        metadata={"material": "synthetic lattice"},
    )
    save_curve(curve, tmp_path / "curve.csv")
    scene = tmp_path / "scene.toml"
    scene.write_text(open("configs/lattice_creep.toml").read())
    sets = ", ".join(repr(s) for s in OV)
    (tmp_path / "fit.toml").write_text(
        f"""
[fit]
mode = "dem"
data = "curve.csv"
scene = "scene.toml"
scene_set = [{sets}]
n_kelvin = 1
max_iter = 6
sensitivity = true
[output]
path = "{tmp_path / "fit.h5"}"
plot = false
"""
    )
    assert main(["fit", str(tmp_path / "fit.toml")]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("k_maxwell", "c_maxwell", "k_kelvin", "c_kelvin"):
        assert key in out["normal"]
    assert out["rms_relative"] < 0.01 and out["rms_relative_mean"] == out["rms_relative"]
    # an explicit scene: no factor solved, so no correspondence check
    assert out["method"] == "simulation" and out["correspondence_error"] is None
    fitted = np.array([out["normal"]["k_maxwell"], *out["normal"]["k_kelvin"]])
    np.testing.assert_allclose(fitted, [1e3, 2e3], rtol=0.02)
    # uncertainty: same shape as the law, the CLI's numbers are the library's
    se = out["normal_se"]
    assert len(se["k_kelvin"]) == len(out["normal"]["k_kelvin"]) == 1
    assert out["param_names"] == ["k_maxwell", "c_maxwell", "k_kelvin[0]", "c_kelvin[0]"]
    assert np.shape(out["correlation"]) == (4, 4)
    with h5py.File(tmp_path / "fit.h5") as fh:
        assert fh.attrs["mode"] == "dem"
        assert float(fh["parameters/normal_se/k_maxwell"][()]) == se["k_maxwell"]
        np.testing.assert_allclose(fh["parameters/correlation"][()], out["correlation"])
        assert json.loads(fh["parameters/correlation"].attrs["param_names"]) == out["param_names"]
        assert fh["sensitivity"]["k_maxwell"].shape == (36,)
        assert fh["sensitivity"]["k_kelvin"].shape == (36, 1)
        assert fh["fit"]["compliance_per_Pa"].shape == T_DATA.shape
        assert len(fh["fit"]["loss_history"]) >= 1
        scene_cfg = json.loads(fh.attrs["scene_config"])
    # the fitted law is re-runnable as the fit ran it: the written scene config carries the
    # fit's settings and the fitted law, and passes the scene build's checks (the stable step)
    toml = tmp_path / "fit.scene.toml"
    assert out["scene_toml"] == str(toml)
    cfg = scenes.load_config(toml)
    assert cfg == scene_cfg
    assert cfg["time"]["dt"] == out["dt"] == 2e-5 and cfg["lattice"]["counts"] == [3, 3, 4]
    law = dem.law_dict(scenes.build(cfg).material.normal)
    for key in dem.NAMES:
        np.testing.assert_allclose(law[key], out["normal"][key], rtol=1e-12)


@pytest.mark.slow
def test_iterates_stay_within_the_stable_step(raw):
    """Data 1.5x stiffer than a start that runs at 0.93 of its stable step: the least-squares
    answer (every k and c x 1.5, needing dt <= 2.64e-5 s by the engine's bound) lies beyond
    dt = 3e-5 s. Every accepted iterate must still pass the bound `dem-jax run` enforces
    (a0e2cc9 accepted the 1.5x law: the bound is conservative, so its rollout stays finite)."""
    from dem_jax.simulate import stable_dt

    t = np.geomspace(0.004, 0.012, 8)
    # a strong background drag (3000 1/s) damps the undamped column's ringing after the 2 ms
    # ramp, so that the curve is smooth and the fit well posed over this short window
    ov = ["lattice.counts=[3, 3, 3]", "time.record_every=50", "load.ramp=0.002", "time.dt=3e-5"]
    ov.append("time.damping=3000")
    prob = dem.make_problem(raw, t, np.ones_like(t), TRUE, None, overrides=ov)
    theta0 = prob.theta_fixed
    limit0 = stable_dt(prob.setup.sim.scene, prob.material(jnp.asarray(theta0)))
    assert 3e-5 < limit0 < 3e-5 / 0.9  # the start: just under the bound
    prob.d_data = np.asarray(jax.jit(prob.simulate)(jnp.asarray(theta0))) / 1.5
    prob2 = dem.make_problem(raw, t, prob.d_data, TRUE, None, overrides=ov)
    res = dem.refine(prob2, theta0, max_iter=3)
    limit = stable_dt(prob2.setup.sim.scene, prob2.material(jnp.asarray(res.theta)))
    assert 3e-5 <= limit < limit0, (limit, np.exp(res.theta))  # stiffer, within the bound
    assert res.loss_history[-1] < res.loss_history[0]
    assert any("stable step" in e["event"] for e in res.events), res.events


# creep to 0.1 s, then a 30 ms unloading to a 2 % holding stress (a compression platen cannot
# pull; with a 10 ms unloading to 1 % the ringing nearly opened the platen contacts and the
# forward-mode Jacobian overflowed at LM's first trial point)
H_KNOTS = ([0.0, 0.01, 0.1, 0.13, 0.2], [0.0, 500.0, 500.0, 10.0, 10.0])
H_T = np.union1d(np.linspace(0.0, 0.2, 41), H_KNOTS[0])
H_S = np.interp(H_T, *H_KNOTS)


@pytest.mark.slow
def test_dem_fit_of_a_creep_recovery_curve_runs_the_data_history(raw):
    """The DEM fit of strain data under a stress history: the scene runs the data's history
    (its load.stress replaced), and the pipeline (bulk pre-fit by superposition -> guess ->
    calibration -> LM) recovers the law within 2 % (measured 3e-8: the data are the scene's
    own output). LM alone from the 30 %-off start of the creep test stops in a local minimum
    here (loss 1.2e-4, c_kelvin 37 % off): the bulk pre-fit is what makes it converge."""
    prob = dem.make_problem(raw, H_T, np.ones_like(H_T), TRUE, None, overrides=OV, stress=H_S)
    assert prob.setup.cfg["load"]["history"] == [list(p) for p in zip(*H_KNOTS, strict=True)]
    assert prob.setup.cfg["load"]["stress"] is None
    strain = np.asarray(jax.jit(prob.simulate)(jnp.asarray(prob.theta_fixed)))
    assert strain[-1] < 0.4 * strain.max()  # it recovers (to 0.33 of the peak by 0.2 s)
    fit = dem.fit_dem(
        raw, H_T, strain, n_kelvin=1, shear_ratio=None, overrides=OV, max_iter=6, stress=H_S
    )
    assert fit.bulk.stress is not None  # the pre-fit superposed the history
    err = np.exp(fit.refine.theta) / np.exp(dem._theta(TRUE)) - 1.0
    assert np.max(np.abs(err)) < 0.02, err
    assert fit.rms_relative < 1e-3


# --------------------------------------------------------------------------- uncertainty


def _noisy(synthetic, noise: float, seed: int) -> np.ndarray:
    return synthetic * (1.0 + noise * np.random.default_rng(seed).standard_normal(synthetic.shape))


def _noise_monte_carlo(prob, clean, seeds: int = 8):
    """LM from the true law on ``seeds`` curves of ``clean`` with 1 % relative noise; returns
    the fitted free log parameters and their reported standard errors, (seeds, f) each, after
    checking each fit's se, correlation matrix and residual rms."""
    idx = np.nonzero(prob.free)[0]
    fits, ses = [], []
    for seed in range(seeds):
        p = prob.with_data(_noisy(clean, 0.01, seed))  # shares the compiled LM programs
        res = dem.levenberg_marquardt(p, p.theta_fixed, max_iter=3)
        se, corr, cond = dem.uncertainty(p, res.theta)
        assert np.all(se[~prob.free] == 0.0) and np.all(se[idx] > 0) and np.isfinite(cond)
        assert corr.shape == (2, 2) and abs(corr[0, 1]) <= 1.0
        np.testing.assert_allclose(corr, corr.T, atol=1e-12)
        np.testing.assert_allclose(np.diag(corr), 1.0)
        # 25 points, 2 parameters: an rms of sqrt(23/25) x 1 % expected
        # the LM loss is the mean squared relative residual over the used points
        assert 0.006 < np.sqrt(res.loss_history[-1]) < 0.014
        fits.append(res.theta)
        ses.append(se)
    return np.array(fits)[:, idx], np.array(ses)[:, idx]


def _check_coverage(prob, fits, ses):
    """The reported standard errors against the scatter of the fits: 16 z-values (8 seeds x 2
    parameters), t-distributed with 23 dof: all within 4 and most within 2 (se off by 2x would
    put ~1/3 of them beyond 2); the scatter over the seeds within a factor 1.8 of the mean
    reported se (8 seeds: the sample standard deviation is itself uncertain by ~27 %)."""
    z = (fits - dem._theta(TRUE)[prob.free]) / ses
    assert np.all(np.abs(z) < 4.0) and np.mean(np.abs(z) < 2.0) >= 0.75, z
    ratio = np.std(fits, axis=0, ddof=1) / np.mean(ses, axis=0)
    assert np.all((ratio > 1 / 1.8) & (ratio < 1.8)), ratio


@pytest.mark.slow
def test_standard_errors_match_the_scatter_over_noise_seeds(raw, synthetic):
    """1 % relative noise on the synthetic (explicit) curve, 8 seeds, LM from the true law over
    log k_maxwell and log c_kelvin (the other two held at the truth): the reported standard
    errors cover the scatter (:func:`_check_coverage`; measured: max |z| 3.15, 14 of 16 within
    2, ratios 1.28 and 1.22), the residual rms is the noise put in, the correlation matrix is
    a correlation matrix, and a parameter held fixed reports se = 0."""
    free = ["k_maxwell", "c_kelvin"]
    prob = dem.make_problem(raw, T_DATA, synthetic, TRUE, None, free=free, overrides=OV)
    _check_coverage(prob, *_noise_monte_carlo(prob, synthetic))


# --------------------------------------------------------------------------- one-solve calibration

# the lattice column on the quasi-static integrator (issue 13): 200 steps of 1 ms, a record
# every 2 (normal-only contacts: no spin, no inertia needed)
QS_OV = ["lattice.counts=[3, 3, 4]", "time.record_every=2", "load.ramp=0.01", "time.dt=1e-3"]
QS_OV += ["time.integrator=quasistatic"]


@pytest.fixture(scope="module")
def qs_run(raw):
    """(problem with the law TRUE, its full quasi-static run at the data times)."""
    prob = dem.make_problem(raw, T_DATA, np.ones_like(T_DATA), TRUE, None, overrides=QS_OV)
    return prob, np.asarray(jax.jit(prob.simulate)(jnp.asarray(prob.theta_fixed)))


def test_geometry_factor_of_one_solve_is_the_full_runs_ratio(qs_run):
    """The geometry factor by one elastic solve equals (a) the lattice's closed form, columns of
    n_z = 4 spheres at a lateral pitch 2R (1 + gap): (2R (1 + gap))^2 (n_z + 1) / (2R n_z)
    (n_z - 1 contacts and 2 wall contacts in series), to the solve's tolerance (1e-6 of the
    load; measured 8e-7); and (b) the ratio the full 200-step run measures against the law's
    closed-form ramp response, to the run's own accuracy at dt = 1 ms against the 0.04 s Kelvin
    time (measured: <= 9e-5 at any data point, 3e-5 on the mean). The closed form is 27 % off
    the lattice guess 2R the first guess uses: the solve is what finds it."""
    prob, d_run = qs_run
    g = dem.geometry_factor(prob)
    two_r, gap = 2e-3, 0.01
    closed = (two_r * (1 + gap)) ** 2 * 5 / (two_r * 4)
    assert g == pytest.approx(closed, rel=5e-6)
    assert abs(g / two_r - 1) > 0.2
    assert dem.run_factor(prob, prob.theta_fixed, d_run) == pytest.approx(g, rel=2e-4)
    curve = dem.correspondence_curve(prob, prob.theta_fixed, g)
    np.testing.assert_allclose(curve[prob.mask], d_run[prob.mask], rtol=5e-4)


@pytest.mark.slow
def test_geometry_factor_loads_in_steps_where_the_one_step_stalls(qs_run, monkeypatch):
    """A factor solve whose single step does not converge (forced here) is repeated with the
    load along a smoothstep of 4 steps (dem.FACTOR_STEPS), which gives the same factor: the
    elastic network's equilibrium does not depend on the path (no spin, no inertia): equal to
    the solves' tolerance (1e-6 of the load; measured 1.2e-6); a failure of the last is raised."""
    from dem_jax import quasistatic

    prob = qs_run[0]
    g1 = dem.geometry_factor(prob)
    steps, calls = [], []
    solve, check = dem._factor_solve, quasistatic.check

    def stall_first(final):
        calls.append(1)
        if len(calls) == 1:
            raise quasistatic.ConvergenceError("forced")
        check(final)

    monkeypatch.setattr(dem, "_factor_solve", lambda *a: steps.append(a[-1]) or solve(*a))
    monkeypatch.setattr(quasistatic, "check", stall_first)
    fresh = dataclasses.replace(prob, jitted={})
    assert dem.geometry_factor(fresh) == pytest.approx(g1, rel=5e-6)
    assert steps == [1, 4]
    monkeypatch.setattr(quasistatic, "check", _always_stall)
    with pytest.raises(quasistatic.ConvergenceError):
        dem.geometry_factor(dataclasses.replace(prob, jitted={}))


def _always_stall(final):
    from dem_jax import quasistatic

    raise quasistatic.ConvergenceError("forced")


def test_one_solve_calibration_recovers_a_known_law(qs_run, monkeypatch):
    """Data: the quasi-static run of TRUE; start: every k and c at 0.45 x (contacts 2.2x too
    compliant). On a quasi-static scene the calibration is one solve, never a run of the scene
    (simulate is disabled here), and gives back the law within 2 % (measured 3e-5: the
    correspondence curve is the run to its accuracy)."""
    prob, d_run = qs_run
    prob = prob.with_data(d_run)  # the scene of the run, its compiled solve shared

    def no_run(theta):
        raise AssertionError("the quasi-static calibration ran the scene")

    monkeypatch.setattr(prob, "simulate", no_run)
    theta, rho = dem.calibrate(prob, prob.theta_fixed + np.log(0.45))
    assert rho == pytest.approx(1 / 0.45, rel=1e-3)
    np.testing.assert_allclose(np.exp(theta), np.exp(dem._theta(TRUE)), rtol=0.02)
    np.testing.assert_allclose(np.exp(theta), np.exp(dem._theta(TRUE)), rtol=2e-4)


@pytest.mark.slow
def test_refinement_on_the_quasistatic_integrator_recovers_known_parameters(raw, qs_run):
    """fitting.dem with time.integrator = "quasistatic" (issue 13): LM (jacfwd through every
    step's implicit derivative) from a start 30 % off recovers the law within 2 % (measured
    9e-6 at dt = 5e-4 s, 14 iterations). The explicit scene's stable-step check does not
    apply (no inertia): at a7c9b36 make_problem refused dt = 1e-3 s (30x the explicit limit)."""
    data = qs_run[1]
    start = creep.CreepParams(k_maxwell=1.3e3, c_maxwell=140.0, k_kelvin=[1.4e3], c_kelvin=[104.0])
    prob = dem.make_problem(raw, T_DATA, data, start, None, overrides=QS_OV)
    res = dem.refine(prob, prob.theta_fixed, max_iter=10)
    err = np.exp(res.theta) / np.exp(dem._theta(TRUE)) - 1.0
    assert np.max(np.abs(err)) < 0.02, err
    assert not res.events


def test_correspondence_method_fits_the_closed_form_and_runs_the_scene_once(
    raw, qs_run, monkeypatch
):
    """fit.method = "correspondence" on the quasi-static lattice, data = the quasi-static run of
    TRUE: the whole pipeline (bulk pre-fit, lattice guess, one factor solve, LM) gives back the
    law within 2e-3 (measured: 9.6e-4, c_kelvin; the closed form is the run to 9.1e-5 at any
    point, an error the one-decade curve amplifies ~10x), the LM and the standard errors run on
    the closed form only, the scene is run exactly once (the check run of the fitted law), and the
    reported correspondence_error is that run's distance from the closed form (< 5e-4)."""
    d_run = qs_run[1]
    seen, runs = [], []
    jac, sim = dem._residual_jacobian, dem.simulated
    monkeypatch.setattr(dem, "_residual_jacobian", lambda p, i: seen.append(p) or jac(p, i))
    monkeypatch.setattr(dem, "simulated", lambda p, th: runs.append(p) or sim(p, th))
    fit = dem.fit_dem(
        raw, T_DATA, d_run, n_kelvin=1, shear_ratio=None, overrides=QS_OV, max_iter=10,
        method="correspondence",
    )  # fmt: skip
    err = np.exp(fit.refine.theta) / np.exp(dem._theta(TRUE)) - 1.0
    assert np.max(np.abs(err)) < 2e-3, err
    assert seen and all("correspondence_problem" in p.simulate.__qualname__ for p in seen)
    assert len(runs) == 1 and runs[0] is fit.problem  # the scene's own rollout, once
    assert fit.method == "correspondence" and fit.geometry_factor_source == "solve"
    curve = dem.correspondence_curve(fit.problem, fit.refine.theta, fit.geometry_factor)
    m = fit.problem.mask
    assert fit.correspondence_error == pytest.approx(np.max(np.abs(fit.d_fit[m] / curve[m] - 1)))
    assert 0 < fit.correspondence_error < 5e-4
    assert fit.rms_relative < 5e-4 and np.all(np.asarray(fit.se_theta)[fit.problem.free] > 0)


@pytest.mark.parametrize(
    "extra, ratio, match",
    [
        (
            ["time.integrator=explicit", "time.dt=2e-5"],
            None,
            "needs time.integrator = 'quasistatic'",
        ),
        (
            ["contact.shear={k_maxwell=1e3, c_maxwell=1e3, k_kelvin=[1e3], c_kelvin=[10.0]}"],
            None,
            "fit.shear_ratio = 0 leaves it free",
        ),
    ],
    ids=["explicit", "untied-shear"],
)
def test_correspondence_method_refuses_scenes_it_does_not_hold_for(
    raw, qs_run, monkeypatch, extra, ratio, match
):
    """Refused before any work (after the preflight, before the bulk fit and the packing)."""
    data = qs_run[1]
    monkeypatch.setattr(scenes, "build", lambda *a, **k: pytest.fail("built the scene"))
    with pytest.raises(ConfigError, match=re.escape(match)):
        over = QS_OV + extra
        dem.fit_dem(raw, T_DATA, data, 1, ratio, overrides=over, method="correspondence")
    cfg = dem.preflight(raw, T_DATA, data, 1, ratio, dem.NAMES, QS_OV)
    with pytest.raises(ConfigError, match="fit.method must be one of"):
        dem.check_method("closed-form", cfg, ratio)


@pytest.mark.slow
def test_quasistatic_standard_errors_match_the_scatter_over_noise_seeds(raw, qs_run):
    """The same Monte Carlo on the quasi-static lattice (issue 15): 1 % noise on its noise-free
    run of TRUE, 8 seeds, LM by forward mode through every step's implicit derivative; the
    reported standard errors cover the scatter (:func:`_check_coverage`; measured: max |z|
    2.98, 14 of 16 within 2, ratios 1.04 and 1.02; 56 s)."""
    free = ["k_maxwell", "c_kelvin"]
    clean = qs_run[1]
    prob = dem.make_problem(raw, T_DATA, clean, TRUE, None, free=free, overrides=QS_OV)
    _check_coverage(prob, *_noise_monte_carlo(prob, clean))


# --------------------------------------------------------------------------- several packings

# A 16-disc 2D compression creep test on the quasi-static integrator (no spin: contact.rotation
# off; the shear law tied at 0.5), 30 geometric steps from 2 ms to 0.3 s: polydisperse, so its
# packings (seeds) differ in radii, cell and plate gap. Every contact shares one law shape, so
# each packing's curve is its geometry factor times the law's closed-form response
# (correspondence principle): a joint fit's answer is known exactly (test below).
# Cost: compiles, four programs per packing and size (forward, factor solve, residual,
# Jacobian); the four slow tests below took 4.6 + 0.8 + 1.0 + 2.6 min one after the other at a
# load average of 6-7 on the 2 cores (the packings fitted alone and the CLI reuse the programs
# through the suite's compilation cache).
CT_OV = ["scene.dim=2", "load.mode=compression", "packing.n_particles=16"]
CT_OV += ["contact.rotation=false", "contact.scheme=exponential", "load.ramp=0.01"]
CT_OV += ["time.integrator=quasistatic", "time.dt=2e-3", "time.dt_growth=1.1"]
CT_OV += ["time.dt_max=0.05", "time.record_every=1"]
CT_TRUE = creep.CreepParams(k_maxwell=1e3, c_maxwell=1e3, k_kelvin=[2e3], c_kelvin=[100.0])
CT_T = np.geomspace(0.02, 0.3, 20)
SEEDS = [0, 1]


def _values(p: creep.CreepParams) -> np.ndarray:
    """A law's (or its spread's, its standard errors') fields flat, in theta order."""
    return np.exp(dem._theta(p))


@pytest.fixture(scope="module")
def ct_raw():
    return load_toml("configs/creep_test.toml")


@pytest.fixture(scope="module")
def ct_data(ct_raw):
    """(each packing's curve under CT_TRUE (K, n), its geometry factor (K,), the data).

    The data are the packings' contraharmonic mean sum D_i^2 / sum D_i: with D_i = g_i U the
    joint loss sum_i (s g_i U / D - 1)^2 is stationary at s = 1 in the scale and (the shapes
    being one) in every time constant, so CT_TRUE is the joint fit's exact answer; the plain
    mean would bias it by the packings' relative variance of g (1 - cv^2)."""
    curves, factors = [], []
    for s in SEEDS:
        over = CT_OV + [f"packing.seed={s}"]
        p = dem.make_problem(ct_raw, CT_T, np.ones_like(CT_T), CT_TRUE, 0.5, overrides=over)
        curves.append(dem.simulated(p, p.theta_fixed))
        factors.append(dem.geometry_factor(p))
    curves = np.array(curves)
    return curves, np.array(factors), np.sum(curves**2, axis=0) / np.sum(curves, axis=0)


@pytest.fixture(scope="module")
def joint(ct_raw, ct_data):
    return dem.fit_dem(
        ct_raw, CT_T, ct_data[2], n_kelvin=1, overrides=CT_OV, max_iter=6, seeds=SEEDS,
        seed_iter=6,
    )  # fmt: skip


@pytest.mark.slow
def test_joint_fit_over_packings_recovers_known_parameters(joint, ct_data):
    """The whole pipeline (bulk pre-fit, one-solve calibration per packing, joint LM) on two
    packings recovers CT_TRUE within 2 % (measured: 2.2e-5 at most, c_kelvin). The packings
    really differ (geometry factors 3.06e-3 and 4.45e-3 m), the joint law fits neither of them
    (rms relative residual 0.18), and each packing's curve at the joint law is that packing's
    own curve under CT_TRUE (measured 1.1e-6 relative)."""
    curves, factors, _ = ct_data
    err = _values(joint.normal) / _values(CT_TRUE) - 1.0
    assert np.max(np.abs(err)) < 0.02, err
    assert joint.seeds == SEEDS and len(joint.problem.members) == 2
    assert abs(factors[1] / factors[0] - 1.0) > 0.2
    assert joint.rms_relative > 0.1
    np.testing.assert_allclose(joint.geometry_factor, factors, rtol=1e-4)
    assert joint.geometry_factor_source == "solve"
    np.testing.assert_allclose(joint.problem.curves(joint.d_fit), curves, rtol=1e-4)


@pytest.mark.slow
def test_reported_spread_is_the_std_of_the_packings_fitted_alone(ct_raw, joint, ct_data):
    """``normal_spread`` equals the relative standard deviation (ddof 1) of the packings'
    laws fitted one by one with the same settings (fit_dem without seeds, packing.seed set;
    measured: equal to 1.8e-6 relative, spread 0.262 for every parameter), which by the
    correspondence principle is the relative spread of the geometry factor g over the packings
    (packing i fits every k and c as g_i / g_data x the law; measured 2.6e-5 off, the fits'
    convergence); ``normal_total_se`` combines it as sqrt(se^2 + s^2 / K) (noise-free data:
    se ~ 1e-5 s, so s / sqrt(K))."""
    _, factors, data = ct_data
    alone = [
        dem.fit_dem(
            ct_raw, CT_T, data, n_kelvin=1, overrides=CT_OV + [f"packing.seed={s}"], max_iter=6
        )
        for s in SEEDS
    ]
    x = np.array([_values(f.normal) for f in alone])
    expected = np.std(x, axis=0, ddof=1) / np.mean(x, axis=0)
    spread = _values(joint.normal_spread)
    np.testing.assert_allclose(spread, expected, rtol=1e-4)
    np.testing.assert_allclose(spread, np.std(factors, ddof=1) / np.mean(factors), rtol=3e-4)
    s = np.std(x, axis=0, ddof=1)
    total = _values(joint.normal_total_se)
    se = _values(joint.normal_se)
    np.testing.assert_allclose(total, np.sqrt(se**2 + s**2 / 2), rtol=1e-3)
    assert np.all(se < 1e-3 * s)


@pytest.mark.slow
def test_correspondence_joint_fit_equals_the_simulation_joint_fit(ct_raw, joint, ct_data):
    """fit.method = "correspondence" over the same two packings and data: the joint law is the
    simulated joint fit's within 5e-3 (measured: 3.4e-3 on c_kelvin, 6e-4 or less on the
    others), and CT_TRUE's: the data are quasi-static runs on a coarse time grid (dt up to the
    Kelvin time), which the closed form leaves out (the runs differ from it by <= 5.0e-4, an
    error the fit amplifies on its least determined parameter). The spread is the geometry
    factors' relative spread exactly (each packing's own fit on the closed form scales every k
    and c by its factor), and each packing is run once with the joint law."""
    _, factors, data = ct_data
    corr = dem.fit_dem(
        ct_raw, CT_T, data, n_kelvin=1, overrides=CT_OV, max_iter=6, seeds=SEEDS, seed_iter=6,
        method="correspondence",
    )  # fmt: skip
    np.testing.assert_allclose(_values(corr.normal), _values(joint.normal), rtol=5e-3)
    np.testing.assert_allclose(_values(corr.normal), _values(CT_TRUE), rtol=5e-3)
    g = np.asarray(corr.geometry_factor)
    # another law's solve: equal to the solves' tolerance (1e-6 of the load; measured 7.3e-6)
    np.testing.assert_allclose(g, factors, rtol=2e-5)
    spread = np.std(g, ddof=1) / np.mean(g)
    # to the packings' own LM fits' convergence (measured 1.3e-6)
    np.testing.assert_allclose(_values(corr.normal_spread), spread, rtol=1e-5)
    assert corr.correspondence_error < 1e-3
    np.testing.assert_allclose(corr.d_fit, joint.d_fit, rtol=5e-3)  # the laws' difference


@pytest.mark.parametrize("seeds", [[0], [0, 0], [0, -1], [0, 1.5], "0,1", [True, 2], 3])
def test_bad_seeds_name_the_key(seeds):
    with pytest.raises(dem.ConfigError, match=r"fit\.seeds"):
        dem.check_seeds(seeds)


def _ct_fit_config(tmp_path, data, extra: str) -> str:
    """A DEM-fit config on the 16-disc scene of CT_OV (the CLI adds load.mode from the
    curve's kind) fitting ``data``; ``extra``: more [fit] lines."""
    curve = CreepCurve(time=CT_T, compliance=data, kind="compression", metadata={})
    save_curve(curve, tmp_path / "curve.csv")
    (tmp_path / "scene.toml").write_text(open("configs/creep_test.toml").read())
    sets = ", ".join(repr(s) for s in CT_OV if not s.startswith("load.mode"))
    path = tmp_path / "fit.toml"
    path.write_text(
        f"""
[fit]
mode = "dem"
data = "curve.csv"
scene = "scene.toml"
scene_set = [{sets}]
n_kelvin = 1
max_iter = 6
sensitivity = false
{extra}
[output]
path = "{tmp_path / "fit.h5"}"
plot = true
"""
    )
    return str(path)


@pytest.mark.slow
def test_cli_joint_fit_reports_the_packings(tmp_path, joint, ct_data, capsys):
    """``fit.n_seeds = 2`` on the command line is the library's joint fit (same law and spread
    to 1e-9: the same programs, data through the CSV), and the JSON line, the HDF5 and the plot
    carry the packings: seeds, n_particles, normal_spread and normal_total_se shaped like
    normal, one geometry factor per seed, each packing's curve under /fit/seeds/<seed>/."""
    _, _, data = ct_data
    assert main(["fit", _ct_fit_config(tmp_path, data, "n_seeds = 2\nseed_iter = 6")]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["seeds"] == SEEDS and out["n_particles"] == 16
    for key in ("normal", "shear", "rms_residual", "normal_spread", "normal_total_se"):
        assert out[key] is not None, key
    for key in ("normal_spread", "normal_total_se", "normal_se"):
        assert len(out[key]["k_kelvin"]) == len(out["normal"]["k_kelvin"]) == 1
    law = dem.law_dict(joint.normal)
    spread = dem.law_dict(joint.normal_spread)
    for key in dem.NAMES:
        np.testing.assert_allclose(out["normal"][key], law[key], rtol=1e-9)
        np.testing.assert_allclose(out["normal_spread"][key], spread[key], rtol=1e-6)
    assert len(out["geometry_factor"]) == 2 and out["geometry_factor_source"] == "solve"
    assert [r["seed"] for r in out["seed_fits"]] == SEEDS
    assert out["plot"] is not None and (tmp_path / "fit.png").stat().st_size > 0
    curves = joint.problem.curves(joint.d_fit)
    with h5py.File(tmp_path / "fit.h5") as fh:
        g = fh["fit"]
        assert list(g.attrs["seeds"]) == SEEDS and int(g["n_particles"][()]) == 16
        np.testing.assert_allclose(g["geometry_factor"][()], out["geometry_factor"])
        np.testing.assert_allclose(g["normal_spread/k_maxwell"][()], spread["k_maxwell"])
        for k, s in enumerate(SEEDS):
            np.testing.assert_allclose(g[f"seeds/{s}/compliance_per_Pa"][()], curves[k], 1e-9)
            own = _values(joint.seed_normals[k])
            np.testing.assert_allclose(np.exp(g[f"seeds/{s}/theta"][()]), own, rtol=1e-9)
        np.testing.assert_allclose(g["compliance_per_Pa"][()], curves.mean(axis=0), 1e-9)
        assert "size_convergence" not in g
        assert g.attrs["method"] == "simulation"
    m = joint.problem.members[0].mask
    mean_rms = np.sqrt(np.mean((curves.mean(axis=0)[m] / data[m] - 1) ** 2))
    assert out["rms_relative_mean"] == pytest.approx(mean_rms, rel=1e-6)
    # the data are the packings' contraharmonic mean (ct_data): the mean curve sits cv^2 ~ 3 %
    # below it, each packing ~ +-18 % off it (the spread)
    assert out["rms_relative_mean"] < 0.05 < 0.1 < out["rms_relative"]
    assert 0 < out["correspondence_error"] < 1e-3  # quasi-static: the factor was solved


@pytest.mark.slow
def test_cli_size_study_tabulates_and_warns(tmp_path, ct_data, capsys):
    """``fit.sizes = [16, 12]`` (one packing per size, given unsorted): the JSON
    ``size_convergence`` has a row {n_particles, normal} per size, smallest first, the reported
    law is the largest size's, and with ``fit.size_tolerance`` tiny the warning names the key
    and both sizes (12 and 16 discs of this scene differ by tens of percent: neither is a
    representative volume)."""
    _, _, data = ct_data
    extra = "sizes = [16, 12]\nsize_tolerance = 1e-9"
    assert main(["fit", _ct_fit_config(tmp_path, data, extra)]) == 0
    cap = capsys.readouterr()
    out = json.loads(cap.out.strip().splitlines()[-1])
    table = out["size_convergence"]
    assert [r["n_particles"] for r in table] == [12, 16] and out["n_particles"] == 16
    assert table[-1]["normal"] == out["normal"] and out["seeds"] is None
    assert table[0]["normal"] != table[1]["normal"]
    assert "dem-jax fit: warning: fit.sizes" in cap.err and "between 12 and 16" in cap.err
    assert max(out["size_change"].values()) > 1e-9
    with h5py.File(tmp_path / "fit.h5") as fh:
        np.testing.assert_array_equal(fh["fit/size_convergence/n_particles"][()], [12, 16])
        assert fh["fit/size_convergence/normal/k_kelvin"].shape == (2, 1)


@pytest.mark.parametrize(
    "extra,match",
    [
        ("seeds = [0, 1]\nn_seeds = 2", "fit.seeds = .* and fit.n_seeds = 2 are both set"),
        ("n_seeds = 1", "fit.n_seeds must be at least 2"),
        ("seeds = [3, 3]", "fit.seeds must be a list of at least two distinct"),
        ("sizes = [16]", "fit.sizes must be a list of at least two distinct"),
    ],
)
def test_cli_bad_seeds_and_sizes_stop_before_any_work(tmp_path, capsys, extra, match):
    data = np.linspace(1.0, 2.0, CT_T.size) * 1e-3
    assert main(["fit", _ct_fit_config(tmp_path, data, extra)]) == 2
    assert re.search(match, capsys.readouterr().err)
