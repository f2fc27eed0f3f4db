"""Config validation, --set overrides, the command line and the HDF5 output."""

import json

import h5py
import numpy as np
import pytest

from dem_jax import scenes
from dem_jax.config import ConfigError
from dem_jax.output import atomic_h5
from dem_jax_cli import main

LATTICE = "configs/lattice_creep.toml"
SMALL = ["lattice.counts=[3, 3, 3]", "time.duration=0.01", "time.record_every=50"]


@pytest.mark.parametrize(
    "override, needle",
    [
        ("contact.normal.kmaxwell=1.0", "contact.normal.kmaxwell"),
        ("contact.normal.k_maxwell=-5.0", "contact.normal.k_maxwell"),
        ("contact.normal.k_kelvin=[1e3]", "contact.normal.c_kelvin"),
        ("time.dt='fast'", "time.dt"),
        ("contact.scheme=implicit", "contact.scheme"),
        ("scene.kind=box", "scene.kind"),
        ("contact.normal.k=1e3", "contact.normal.k"),
        ("lattice.counts=[3, 3]", "lattice.counts"),
        ("neighbors.capacity=0", "neighbors.capacity"),
    ],
)
def test_bad_config_names_the_key(override, needle):
    with pytest.raises(ConfigError, match=needle.replace(".", r"\.")):
        cfg = scenes.load_config(LATTICE, [override])
        scenes.build(cfg)


def test_linear_scheme_needs_its_own_keys():
    with pytest.raises(ConfigError, match=r"contact\.normal\.k_maxwell does not apply"):
        scenes.build(scenes.load_config(LATTICE, ["contact.scheme=linear"]))


def test_dt_above_the_stable_step_is_rejected_with_the_limit():
    with pytest.raises(ValueError, match=r"time\.dt = 0\.0001 s is above the stable explicit step"):
        scenes.build(scenes.load_config(LATTICE, SMALL + ["time.dt=1e-4"]))
    # the study override lets it through
    scenes.build(
        scenes.load_config(LATTICE, SMALL + ["time.dt=1e-4", "time.allow_unstable_dt=true"])
    )


def test_trapezoid_ringing_is_announced_at_setup():
    with pytest.warns(UserWarning, match=r"kelvin\[0\].*exponential"):
        scenes.build(scenes.load_config(LATTICE, SMALL + ["contact.normal.c_kelvin=[1e-4, 500.0]"]))


def test_set_overrides_parse_toml_values():
    cfg = scenes.load_config(
        LATTICE, ["contact.normal.k_kelvin=[1e3, 2e3]", "contact.scheme=exponential"]
    )
    assert cfg["contact"]["normal"]["k_kelvin"] == [1e3, 2e3]
    assert cfg["contact"]["scheme"] == "exponential"


def test_cli_run_writes_the_documented_layout(tmp_path, capsys):
    out = tmp_path / "run.h5"
    args = ["run", LATTICE, "--out", str(out)] + sum((["--set", s] for s in SMALL), [])
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["out"] == str(out)
    with h5py.File(out) as fh:
        cfg = json.loads(fh.attrs["config"])
        assert cfg["lattice"]["counts"] == [3, 3, 3]
        assert fh.attrs["dem_jax_version"]
        for name in ("time", "strain", "stress", "compliance", "analytic_compliance"):
            assert fh["creep"][name].shape == fh["frames"]["time"].shape
        p = fh["frames"]["positions"]
        assert p.shape == (len(fh["frames"]["time"]), 27, 3)
        assert np.all(np.diff(fh["creep"]["time"][:]) > 0)
    assert not list(tmp_path.glob("*.tmp-*"))


def test_cli_reports_config_errors_without_traceback(tmp_path, capsys):
    rc = main(
        ["run", LATTICE, "--set", "contact.normal.kmaxwell=1", "--out", str(tmp_path / "x.h5")]
    )
    assert rc == 2
    assert "contact.normal.kmaxwell" in capsys.readouterr().err
    assert not (tmp_path / "x.h5").exists()


def test_interrupted_write_leaves_no_file(tmp_path):
    target = tmp_path / "out.h5"
    with pytest.raises(KeyboardInterrupt):
        with atomic_h5(target) as fh:
            fh.create_dataset("x", data=np.arange(10))
            raise KeyboardInterrupt
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []


def test_bench_prints_the_issue_keys(capsys):
    assert main(["bench", "lattice", "--n", "6", "--steps", "20"]) == 0
    rec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for k in (
        "particles",
        "steps",
        "contacts_mean",
        "seconds",
        "compile_seconds",
        "particle_steps_per_s",
        "contact_updates_per_s",
        "mean_normal_force_final",
    ):
        assert k in rec
    assert rec["particles"] == 216 and rec["contacts_mean"] == 6.0


@pytest.mark.slow
def test_bench_grad_times_reverse_mode_and_checks_it(capsys):
    """--grad: the reverse-mode gradient of the final mean normal force through the
    checkpointed rollout equals a central difference (float64: both to ~1e-9 here)."""
    assert main(["bench", "lattice", "--n", "4", "--steps", "16", "--grad"]) == 0
    rec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rec["particles"] == 64 and rec["steps"] == 16 and rec["checkpoint_block"] == 4
    assert rec["grad_seconds"] > 0 and rec["forward_seconds"] > 0
    assert rec["grad_over_forward"] == rec["grad_seconds"] / rec["forward_seconds"]
    # the gradient bench's own forward value is the plain bench's
    assert rec["value"] == pytest.approx(rec["mean_normal_force_final"], rel=1e-12)
    assert rec["dvalue_dlog_k_maxwell"] != 0.0
    assert rec["grad_fd_rel_err"] < 1e-6
