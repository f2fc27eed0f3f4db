"""Load histories (dem_jax/load_history.py): evaluation, validation, the superposed closed forms."""

import tomllib

import numpy as np
import pytest

from dem_jax import creep, scenes
from dem_jax import load_history as ld
from dem_jax.config import ConfigError
from dem_jax.driver import run_config
from dem_jax_cli import main

LATTICE = "configs/lattice_creep.toml"
LAW = creep.CreepParams(1e3, 1e3, [2e3, 5e3], [20.0, 500.0])


def _lattice_raw(**load):
    """configs/lattice_creep.toml with its [load] table replaced by ``load``."""
    with open(LATTICE, "rb") as fh:
        raw = tomllib.load(fh)
    raw["load"] = dict(load)
    return raw


def test_stress_at_is_piecewise_linear_and_held():
    h = ld.from_knots([[0.1, 0.0], [0.2, 10.0], [0.4, 10.0], [0.5, -5.0]])
    t = np.array([0.0, 0.1, 0.15, 0.2, 0.3, 0.45, 0.5, 9.0])
    want = [0.0, 0.0, 5.0, 10.0, 10.0, 2.5, -5.0, -5.0]
    np.testing.assert_allclose(np.asarray(ld.stress_at(h, t)), want, rtol=0, atol=1e-12)
    # the unload_at shorthand: the smoothstep up and down, its midpoints at half the stress
    u = ld.from_cfg({"history": None, "stress": 8.0, "ramp": 0.1, "unload_at": 1.0}, False)
    s = np.asarray(ld.stress_at(u, np.array([0.05, 0.5, 1.05, 2.0])))
    np.testing.assert_allclose(s, [4.0, 8.0, 4.0, 0.0], rtol=0, atol=1e-12)
    # compliance: defined on the hold only (NaN on the ramps and at zero stress)
    c = ld.compliance(u, np.array([0.05, 0.5, 1.05, 2.0]), np.array([1.0, 2.0, 3.0, 4.0]))
    assert np.isnan(c[[0, 2, 3]]).all() and c[1] == 2.0 / 8.0


@pytest.mark.parametrize(
    "load, needle",
    [
        ({"history": [[0.0, 0.0], [0.0, 100.0]]}, r"load\.history\[1\].*strictly increasing"),
        ({"history": [[0.0, 0.0], [0.01, float("nan")]]}, r"load\.history\[1\].*not finite"),
        ({"history": [[0.0, 0.0], [0.01, -100.0]]}, r"load\.history\[1\].*cannot pull"),
        ({"history": [[0.0, 0.0], [0.01]]}, r"load\.history\[1\] must be a pair"),
        ({"history": [[0.0, 0.0]]}, r"load\.history: every stress is zero"),
        ({"history": [[0.0, 0.0], [0.01, 1.0]], "stress": 5.0}, r"load\.history and load\.stress"),
        ({"stress": 5.0, "ramp": 0.02, "unload_at": 0.01}, r"load\.unload_at = 0\.01 must be"),
        ({"stress": 5.0, "ramp": 0.0, "unload_at": 0.1}, r"load\.unload_at needs load\.ramp"),
        ({"ramp": 0.02}, r"load\.stress"),
    ],
)
def test_bad_history_names_the_key(load, needle):
    with pytest.raises(ConfigError, match=needle):
        scenes.build(scenes.resolve_config(_lattice_raw(**load)))


def test_creep_test_compression_cannot_pull_but_shear_can():
    """The scene decides (before its packing is made): compression refuses a tension, a shear
    history may change sign."""
    with open("configs/creep_test.toml", "rb") as fh:
        raw = tomllib.load(fh)
    raw["load"] = {"mode": "compression", "history": [[0.0, 0.0], [0.01, 5.0], [0.02, -1.0]]}
    with pytest.raises(ConfigError, match=r"load\.history\[2\].*cannot pull"):
        scenes.build(scenes.resolve_config(raw))
    load = scenes.resolve_config({**raw, "load": {**raw["load"], "mode": "shear"}})["load"]
    h = ld.from_cfg(load, can_pull=True)
    assert h.stresses == (0.0, 5.0, -1.0) and h.reference == 5.0


def test_bad_history_is_a_config_error_in_the_cli(tmp_path, capsys):
    text = open(LATTICE).read().replace("stress = 500.0", "history = [[0, 0], [0.01, -500]]")
    assert "history" in text
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    assert main(["run", str(cfg), "--out", str(tmp_path / "x.h5")]) == 2
    err = capsys.readouterr().err
    assert "load.history[1]" in err and "Traceback" not in err
    assert not (tmp_path / "x.h5").exists()


def _superposed_compliance(params, knots_t, knots_s, t, points=32):
    """s_0 J(t) + sum_k r_k int J(t - s) ds over each linear segment, by Gauss-Legendre on
    ``creep.compliance`` itself (an independent check of the closed-form integral)."""
    x, w = np.polynomial.legendre.leggauss(points)
    out = knots_s[0] * np.asarray(creep.compliance(params, t))
    for ta, tb, sa, sb in zip(knots_t[:-1], knots_t[1:], knots_s[:-1], knots_s[1:], strict=True):
        hi = np.clip(t, ta, tb)
        s = ta + 0.5 * (hi - ta)[:, None] * (x + 1.0)
        jv = np.asarray(creep.compliance(params, np.maximum(t[:, None] - s, 0.0)))
        out += (sb - sa) / (tb - ta) * np.sum(0.5 * (hi - ta)[:, None] * w * jv, axis=1)
    return out


def test_single_contact_under_a_stepped_history_is_the_superposition_of_compliance():
    """Force-driven exponential scheme (exact for a force linear within each step) under a
    stepped, piecewise-linear force with knots on the step grid: the displacement equals
    Boltzmann superposition of ``creep.compliance`` to 1e-9 (measured 4e-14: round-off)."""
    dt = 1e-4
    t = np.arange(0, 4001) * dt
    knots_t = (0.0, 0.01, 0.1, 0.11, 0.2, 0.21, 0.3, 0.32)
    knots_s = (0.0, 1.0, 1.0, 3.0, 3.0, 0.5, 0.5, 0.0)  # up, a step up, a step down, unload
    f = np.interp(t, knots_t, knots_s)
    u = np.asarray(creep.displacement_history(LAW, f, dt, "exponential"))
    ref = _superposed_compliance(LAW, knots_t, knots_s, t)
    closed = np.asarray(creep.history_response(LAW, knots_t, knots_s, t))
    scale = np.max(np.abs(ref))
    assert np.max(np.abs(u - ref)) < 1e-9 * scale
    assert np.max(np.abs(closed - ref)) < 1e-12 * scale
    # a step at t = 0 (s_0 != 0) is s_0 J(t) on top
    f0 = np.interp(t, (0.0, 0.05), (2.0, 0.0))
    u0 = np.asarray(creep.displacement_history(LAW, f0, dt, "exponential"))
    ref0 = _superposed_compliance(LAW, (0.0, 0.05), (2.0, 0.0), t)
    assert np.max(np.abs(u0 - ref0)) < 1e-9 * np.max(np.abs(ref0))
    # recovery: after unloading the strain falls back towards the permanent Maxwell flow
    perm = np.sum(np.diff(knots_t) * 0.5 * (np.array(knots_s[1:]) + knots_s[:-1])) / 1e3
    assert u[-1] < 0.5 * u[np.searchsorted(t, 0.3)] and u[-1] > perm


def test_lattice_creep_and_recovery_follow_the_superposed_closed_form(tmp_path):
    """2D column lattice, creep to 0.1 s then recovery under a 1% holding stress (smoothstep
    segments of 0.02 s), explicit integrator: within 1% of the superposed closed form of the
    strain once each ramp and its ringing (2 ramps) have passed. Measured: 6e-4 on the hold,
    4.5e-3 in the recovery (the ringing of the unloading against a strain 9x smaller)."""
    from dem_jax.config import apply_overrides

    hold = 5.0  # Pa: a platen that cannot pull needs a load to follow the recovery
    raw = _lattice_raw(history=[[0, 0], [0.02, 500], [0.1, 500], [0.12, hold]], smooth=True)
    small = ["scene.dim=2", "lattice.counts=[3, 8]", "contact.scheme=exponential"]
    cfg = scenes.resolve_config(apply_overrides(raw, small + ["time.duration=0.2"]))
    c = run_config(cfg, out=str(tmp_path / "rec.h5"))["groups"]["creep"]
    t, e, a = c["time"], c["strain"], c["analytic_strain"]
    creep_w = (t > 0.04) & (t <= 0.1)
    recov_w = t > 0.16
    assert creep_w.sum() > 10 and recov_w.sum() > 10
    for w in (creep_w, recov_w):
        err = np.max(np.abs(e[w] / a[w] - 1.0))
        assert err < 0.01, err
    # the recovery is real: the strain falls to a fifth of its peak (the closed form: 0.11)
    assert e[-1] < 0.2 * np.max(e)
    # stress: the applied history; compliance strain / stress where the stress is held
    np.testing.assert_allclose(c["stress"][recov_w], hold, rtol=1e-12)
    np.testing.assert_allclose(c["compliance"][creep_w], e[creep_w] / 500.0)
    assert np.isnan(c["compliance"][(t > 0.1) & (t < 0.12)]).all()
    # unloading to zero in compression is announced: the platen would leave the sample
    with pytest.warns(UserWarning, match=r"load\.unload_at: the stress returns to 0"):
        scenes.build(scenes.load_config(LATTICE, small + ["load.unload_at=0.1"]))
