"""``dem-jax fit`` as a user meets it: the progress lines a terminal shows (bulk and DEM mode),
and config errors of a DEM fit reported before any fitting work."""

import json
import sys

import numpy as np
import pytest

from dem_jax_cli import main
from fitting.data import CreepCurve, save_curve

# A tiny DEM fit: a lattice of 3 x 3 columns of 3 spheres (configs/lattice_creep.toml), 1 ms ramp,
# data to 20 ms (about 1000 steps of 2e-5 s), one Kelvin unit, one Levenberg-Marquardt
# iteration, no calibration run and no sensitivity: the run is mostly compilation.
DT_1MS = "time.dt=1e-3"
TINY_SETS = ["lattice.counts=[3, 3, 3]", "time.record_every=50", "load.ramp=0.001", "time.dt=2e-5"]
# the column's compliance for contacts of 1e3 N/m (Maxwell) + one Kelvin unit (2e3 N/m, 5 ms):
# D = 2 R J_c (dem_jax/scenes/lattice.py), R = 1 mm
T_TINY = np.geomspace(0.002, 0.02, 12)
D_TINY = 2e-3 * (1e-3 + 5e-4 * (1.0 - np.exp(-T_TINY / 5e-3)) + T_TINY / 200.0)


def tiny_dem_fit(tmp_path, fit_lines=(), scene_sets=TINY_SETS) -> str:
    """Write the tiny DEM fit (config, scene, curve) into tmp_path; return the config path."""
    curve = CreepCurve(time=T_TINY, compliance=D_TINY, kind="compression")
    save_curve(curve, tmp_path / "curve.csv")
    (tmp_path / "scene.toml").write_text(open("configs/lattice_creep.toml").read())
    sets = ", ".join(repr(s) for s in scene_sets)
    (tmp_path / "fit.toml").write_text(
        "\n".join(
            [
                "[fit]",
                'mode = "dem"',
                'data = "curve.csv"',
                'scene = "scene.toml"',
                f"scene_set = [{sets}]",
                "n_kelvin = 1",
                "max_iter = 1",
                "calibrate = false",
                "sensitivity = false",
                *fit_lines,
                "[output]",
                f'path = "{tmp_path / "fit.h5"}"',
                "plot = false",
            ]
        )
        + "\n"
    )
    return str(tmp_path / "fit.toml")


def as_terminal(monkeypatch):
    """Make the (captured) stderr say it is a terminal, as in an interactive shell; call it in
    the test body, where sys.stderr is the capture the command writes to."""
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)


# --------------------------------------------------------------------------- progress (item 1)


def test_bulk_fit_prints_progress_on_a_terminal(tmp_path, capsys, monkeypatch):
    as_terminal(monkeypatch)
    out = tmp_path / "b.h5"
    sets = ["fit.n_kelvin=1", "fit.starts=1", "fit.max_iter=25", "output.plot=false"]
    assert main(["fit", "--out", str(out), *(a for s in sets for a in ("--set", s))]) == 0
    cap = capsys.readouterr()
    lines = [ln for ln in cap.err.splitlines() if ln.startswith("[fit] ")]
    assert lines and "N=1 loss" in lines[0], cap.err
    assert json.loads(cap.out.strip().splitlines()[-1])["n_kelvin"] == 1


@pytest.mark.slow
def test_dem_fit_prints_progress_on_a_terminal(tmp_path, capsys, monkeypatch):
    as_terminal(monkeypatch)
    # a0e2cc9 handed the bulk printer (losses per N, a dict) to the DEM refinement, which
    # reports one float loss: AttributeError 'float' object has no attribute 'items'
    assert main(["fit", tiny_dem_fit(tmp_path)]) == 0
    cap = capsys.readouterr()
    lines = [ln for ln in cap.err.splitlines() if ln.startswith("[fit dem] iter")]
    assert len(lines) == 1 and "loss" in lines[0] and "lambda" in lines[0], cap.err
    assert json.loads(cap.out.strip().splitlines()[-1])["iterations"] == 1


def test_no_progress_without_a_terminal(tmp_path, capsys):
    # stdout carries the JSON line, stderr stays free of progress when it is a pipe or file
    sets = ["fit.n_kelvin=1", "fit.starts=1", "fit.max_iter=25", "output.plot=false"]
    out = ["--out", str(tmp_path / "b.h5")]
    assert main(["fit", *out, *(a for s in sets for a in ("--set", s))]) == 0
    assert "[fit" not in capsys.readouterr().err


# --------------------------------------------------------------------------- early errors (item 3)


@pytest.mark.parametrize(
    "sets, named",
    [
        (['fit.free=["k_maxwel"]'], "fit.free: unknown parameter 'k_maxwel'; choose from"),
        (["fit.scene_set=3"], "fit.scene_set must be a list"),
        # the tiny scene's dt raised to 1 ms (40x its stable step for any law the data allow;
        # a record every step, so that the 0.02 s run still holds one record interval)
        (
            [f"fit.scene_set={[TINY_SETS[0], 'time.record_every=1', TINY_SETS[2], DT_1MS]!r}"],
            "time.dt = 0.001 s is above the",
        ),
        ([f"fit.scene_set={TINY_SETS + ['lattice.countz=3']!r}"], "unknown config key 'lattice"),
    ],
    ids=["free", "scene_set_type", "dt", "scene_key"],
)
def test_dem_fit_config_errors_before_the_bulk_prefit(tmp_path, capsys, monkeypatch, sets, named):
    """Exit 2 with the key named, no traceback, and no fitting work done: the bulk pre-fit
    (the first work of a DEM fit) must never be reached."""
    import fitting.bulk

    def no_prefit(*a, **k):
        raise AssertionError("the bulk pre-fit ran before the config was validated")

    monkeypatch.setattr(fitting.bulk, "fit_bulk", no_prefit)
    args = ["fit", tiny_dem_fit(tmp_path)] + [a for s in sets for a in ("--set", s)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("dem-jax fit: error: ") and named in err, err
    assert not (tmp_path / "fit.h5").exists()
