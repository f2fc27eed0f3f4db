"""The command line under bad output paths, interrupts and small traps (issue 11): every check
here happens before any computation, or is a subprocess that is signalled at a known point."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from dem_jax import output
from dem_jax.config import ConfigError
from dem_jax_cli import main

ROOT = Path(__file__).resolve().parent.parent
LATTICE = str(ROOT / "configs/lattice_creep.toml")
TINY = ["lattice.counts=[3, 3, 2]", "time.steps=200", "time.record_every=100"]


def _sets(items):
    return sum((["--set", s] for s in items), [])


def _no_work(monkeypatch):
    """Make every runner fail loudly: a test using it proves the check came before the work."""

    def boom(*a, **k):
        raise AssertionError("the computation started before the output path was checked")

    import fitting.modes
    from dem_jax import driver, ensemble, scenes

    monkeypatch.setattr(scenes, "build", boom)
    monkeypatch.setattr(driver, "run_config", boom)
    monkeypatch.setattr(ensemble, "run_ensemble", boom)
    for mode in fitting.modes.MODES:
        monkeypatch.setitem(fitting.modes.MODES, mode, fitting.modes.MODES[mode]._replace(run=boom))
    monkeypatch.setattr(fitting.modes, "run_bulk_many", boom)


def _bad_outputs(tmp_path):
    """(path, words the message must hold): an existing folder, a file as parent, /proc."""
    (tmp_path / "afile").write_text("x")
    return [
        (str(tmp_path), "existing folder"),
        (str(tmp_path / "afile" / "x.h5"), "is a file, not a folder"),
        ("/proc/x.h5", "cannot create a file in '/proc'"),
    ]


@pytest.mark.parametrize(
    "cmd",
    [
        ["run", LATTICE],
        ["run", LATTICE, "--sweep", "contact.normal.k_maxwell=1e3,2e3"],
        ["fit"],
        ["fit", str(ROOT / "configs/fit_dem_peg1500.toml")],
    ],
    ids=["run", "sweep", "fit-bulk", "fit-dem"],
)
def test_bad_output_path_exits_2_before_any_work(cmd, tmp_path, capsys, monkeypatch):
    _no_work(monkeypatch)
    for path, words in _bad_outputs(tmp_path):
        assert main(cmd + ["--out", path]) == 2
        err = capsys.readouterr().err
        assert f"--out {path!r}" in err and words in err, err
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_render_out_checked_before_reading(tmp_path, capsys, monkeypatch):
    import dem_jax.render

    monkeypatch.setattr(dem_jax.render, "render", lambda *a, **k: pytest.fail("rendered"))
    (tmp_path / "afile").write_text("x")
    assert main(["render", str(tmp_path / "run.h5"), "-o", str(tmp_path / "afile")]) == 2
    assert "is an existing file, not a folder" in capsys.readouterr().err
    assert main(["render", str(tmp_path / "run.h5"), "-o", "/proc/pic.png"]) == 2
    assert "cannot create a file in '/proc'" in capsys.readouterr().err


def test_missing_parent_folders_are_fine(tmp_path):
    # created at the write (atomic_path), so not an error; nothing is created by the check
    p = tmp_path / "new" / "sub" / "run.h5"
    assert output.check_output_path(p) == p
    assert not (tmp_path / "new").exists()


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid  # reaped: no such process now (pid reuse within the test: negligible)


def test_stale_temp_files_of_dead_processes_are_removed(tmp_path, capsys):
    out = tmp_path / "run.h5"
    dead = tmp_path / f"run.h5.tmp-{_dead_pid()}"
    dead_png = tmp_path / f"run.h5.tmp-{_dead_pid()}.png"
    alive = tmp_path / f"run.h5.tmp-{os.getpid()}"  # this process: still writing it
    other = tmp_path / f"other.h5.tmp-{_dead_pid()}"  # another output's: not ours to judge
    for f in (dead, dead_png, alive, other):
        f.write_bytes(b"partial")
    output.check_output_path(out)
    assert not dead.exists() and not dead_png.exists()
    assert alive.exists() and other.exists()
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 2 and all("temporary file left by process" in ln for ln in lines)


def test_swallowed_interrupt_still_stops_the_rename(tmp_path):
    # a signal whose exception was swallowed inside a finalizer leaves only the flag set:
    # the writer must still not rename the file into place
    target = tmp_path / "out.h5"
    try:
        with pytest.raises(output.Interrupted):
            with output.atomic_h5(target) as fh:
                fh.create_dataset("x", data=np.arange(10))
                output.STATE["signal"] = signal.SIGINT
    finally:
        output.STATE["signal"] = None
    assert list(tmp_path.iterdir()) == []


# The subprocess runs the real CLI main. The signal lands at a known point: during the rollout's
# XLA compile (after JAX's log line that the lowering to MLIR is done; jax_log_compiles) or inside
# the HDF5 write (a hook that prints a marker and pauses there: no test switch in the product).
WRAP = r"""
import sys, time
import dem_jax.driver as dr

if sys.argv[1] == "write":
    real_write = dr.write_config

    def write_config(fh, cfg):
        real_write(fh, cfg)
        sys.stderr.write("MARK write\n")
        sys.stderr.flush()
        time.sleep(60)

    dr.write_config = write_config
from dem_jax_cli import main
from dem_jax.config import ConfigError

sys.exit(main(sys.argv[2:]))
"""
MARKS = {"compile": "MLIR module conversion jit(rollout)", "write": "MARK write"}


def _signalled_run(tmp_path, where: str, sig: int, delay: float):
    out = tmp_path / "run.h5"
    cmd = [sys.executable, "-c", WRAP, where, "run", LATTICE, "--out", str(out)] + _sets(TINY)
    env = {**os.environ, "JAX_LOG_COMPILES": "1" if where == "compile" else "0"}
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path, env=env
    )
    lines = []
    while True:
        line = proc.stderr.readline()
        assert line, f"the run ended before the marker: {''.join(lines)}"
        lines.append(line)
        if MARKS[where] in line:
            break
    if where == "write":
        assert list(tmp_path.glob("run.h5.tmp-*")), "the write's temporary file is not there"
    time.sleep(delay)
    t0 = time.perf_counter()
    proc.send_signal(sig)
    stdout, err = proc.communicate(timeout=60)
    return proc.returncode, time.perf_counter() - t0, stdout, "".join(lines) + err, out


@pytest.mark.parametrize(
    "where, sig, code",
    [
        ("compile", signal.SIGINT, 130),
        pytest.param("write", signal.SIGINT, 130, marks=pytest.mark.slow),  # SIGTERM's path
        ("write", signal.SIGTERM, 143),
    ],
)
def test_signal_gives_one_line_exit_code_and_no_file(tmp_path, where, sig, code):
    rc, took, stdout, err, out = _signalled_run(tmp_path, where, sig, 0.1)
    assert rc == code, err
    name = signal.Signals(sig).name
    assert err.count("interrupted") == 1 and "Traceback" not in err, err
    assert "Exception ignored" not in err, err
    assert f"dem-jax run: interrupted ({name}), no output written to {out}" in err
    assert stdout == ""  # no JSON summary: the run did not succeed
    assert not out.exists() and not list(tmp_path.glob("*.tmp-*"))
    assert took < 20.0  # not the rest of the run: the 60 s pause of the write hook included


def test_run_short_option_and_tty_progress(tmp_path, capsys, monkeypatch):
    # the progress path a terminal takes (the suite has no tty): Progress asks sys.stderr
    from dem_jax import rollout

    monkeypatch.setattr(rollout.sys.stderr, "isatty", lambda: True, raising=False)
    out = tmp_path / "r.h5"
    assert main(["run", LATTICE, "-o", str(out)] + _sets(TINY)) == 0
    err = capsys.readouterr().err
    assert "\r[" in err and "200/200 steps" in err and "steps/s" in err
    assert err.endswith("\n")
    with h5py.File(out) as fh:
        assert fh["frames/time"].shape == (2,)


# --------------------------------------------------------------------------- bugs vs bad input


def _engine_bug(exc):
    def bug(*a, **k):
        raise exc("an engine bug, not the user's config")

    return bug


@pytest.mark.parametrize("command", ["run", "bench", "render"])
def test_an_engine_type_error_keeps_its_traceback(command, tmp_path, monkeypatch):
    # a7c9b36 turned any TypeError of run / bench / render into "config error", exit 2
    import dem_jax.render
    from dem_jax.scenes import lattice

    monkeypatch.setattr(lattice, "check_dt", _engine_bug(TypeError))  # inside scenes.build
    monkeypatch.setattr(dem_jax.render, "render", _engine_bug(TypeError))
    argv = {
        "run": ["run", LATTICE, "-o", str(tmp_path / "x.h5")] + _sets(TINY),
        "bench": ["bench", "lattice", "--n", "3", "--steps", "10"],
        "render": ["render", str(tmp_path / "x.h5"), "-o", str(tmp_path)],
    }[command]
    with pytest.raises(TypeError, match="an engine bug"):
        main(argv)


def test_an_engine_value_error_after_the_build_keeps_its_traceback(tmp_path, monkeypatch):
    # only the config layer's errors are the user's: a ValueError of the run itself is a bug
    from dem_jax import rollout

    monkeypatch.setattr(rollout, "run", _engine_bug(ValueError))
    with pytest.raises(ValueError, match="an engine bug"):
        main(["run", LATTICE, "-o", str(tmp_path / "x.h5")] + _sets(TINY))
    assert not (tmp_path / "x.h5").exists()


@pytest.mark.parametrize(
    "item, words",
    [
        ('time.dt="abc"', "time.dt must be a number, got 'abc'"),
        ("contact.normal.k_maxwell=[1e3, 2e3]", "contact.normal.k_maxwell must be a number"),
        ("time.dt=1e-3", "time.dt = 0.001 s is above the stable explicit step"),  # check_dt
    ],
)
def test_a_wrong_config_value_is_one_line_exit_2(item, words, tmp_path, capsys):
    out = tmp_path / "x.h5"
    assert main(["run", LATTICE, "-o", str(out), "--set", item] + _sets(TINY)) == 2
    err = capsys.readouterr().err
    assert err.startswith("dem-jax run: error: ") and words in err, err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


def test_config_headers_use_only_existing_options():
    # every `dem-jax run|fit|render ... -o X` in the shipped configs and docs parses
    import re
    import shlex

    from dem_jax_cli.main import build_parser

    ap = build_parser()
    found = 0
    texts = [*(ROOT / "configs").glob("*.toml"), *(ROOT / "docs").glob("*.md"), ROOT / "README.md"]
    for f in texts:
        for m in re.finditer(r"dem-jax (?:run|fit|render) [^`\n|]*?-o [^`\n|]+", f.read_text()):
            argv = shlex.split(m.group(0).split("#")[0])[1:]
            ap.parse_args(argv)  # SystemExit on an unknown option
            found += 1
    assert found >= 1


# --------------------------------------------------------------------------- config traps


@pytest.mark.parametrize("config", [LATTICE, str(ROOT / "configs/lattice_bench.toml")])
def test_capacity_too_small_at_allocation_grows_or_says_what_to_set(config):
    from dem_jax import scenes

    small = ["neighbors.capacity=1", "time.steps=100"]
    if "bench" in config:
        small.append("lattice.n=4")
    setup = scenes.build(scenes.load_config(config, small))
    # simple cubic lattices: 6 face neighbours within the skin, +2 slots of headroom
    assert setup.sim.scene.capacity == 6 + 2
    assert int(setup.system.nbrs.max_count) == 6 and not bool(setup.system.nbrs.overflow)
    cfg = scenes.load_config(config, small + ["neighbors.on_overflow='error'"])
    with pytest.raises(ConfigError, match=r"raise neighbors.capacity to at least 6.*'grow'"):
        scenes.build(cfg)


def test_a_sufficient_capacity_is_kept():
    from dem_jax import scenes

    setup = scenes.build(scenes.load_config(LATTICE, ["neighbors.capacity=7", "time.steps=100"]))
    assert setup.sim.scene.capacity == 7


@pytest.mark.parametrize("duration, ok", [(1e-4, False), (1.9e-3, False), (2e-3, True)])
def test_duration_shorter_than_one_record_interval_is_refused(duration, ok):
    from dem_jax import scenes

    # lattice_creep: dt = 2e-5 s, record_every = 100: one record interval is 2e-3 s
    sets = [f"time.duration={duration!r}"]
    if ok:
        assert scenes.load_config(LATTICE, sets)["time"]["duration"] == duration
        return
    with pytest.raises(ConfigError, match=r"time.duration = .* time.record_every = 100"):
        scenes.load_config(LATTICE, sets)


# --------------------------------------------------------------------------- render --out PIC.png


def test_render_out_png_is_a_file_or_numbered_files(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    import json

    from test_render import R, synthetic

    h5 = tmp_path / "run.h5"
    synthetic(h5, 2)
    pic = tmp_path / "pic.png"
    assert main(["render", str(h5), "--frames", "-1", "-o", str(pic)]) == 0
    assert pic.is_file() and pic.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads(capsys.readouterr().out)["png"] == [str(pic)]
    pic.unlink()
    assert main(["render", str(h5), "--out", str(pic)]) == 0  # default frames 0,-1: two
    names = sorted(p.name for p in tmp_path.glob("pic*"))
    assert names == ["pic_00000.png", f"pic_{R - 1:05d}.png"]
    assert len(json.loads(capsys.readouterr().out)["png"]) == 2


# --------------------------------------------------------------------------- ensembles


def _runner_stops(monkeypatch):
    from dem_jax import ensemble

    def stop(*a, **k):
        raise ConfigError("stopped before running (test)")

    monkeypatch.setattr(ensemble, "run_batch", stop)


def test_ensemble_of_different_record_counts_refused_before_running(tmp_path, capsys, monkeypatch):
    _runner_stops(monkeypatch)  # reaching the run would print the test's own message
    csv = tmp_path / "m.csv"
    csv.write_text("time.dt\n2e-5\n1e-5\n")  # 0.004 s: 2 records at 2e-5 s, 4 at 1e-5 s
    sets = _sets(["lattice.counts=[3, 3, 2]", "time.duration=0.004"])
    assert (
        main(["run", LATTICE, "--ensemble", str(csv), "--out", str(tmp_path / "e.h5")] + sets) == 2
    )
    err = capsys.readouterr().err
    assert "2 vs 4 records" in err and "time.dt = 2e-05 / 1e-05" in err and "members [1]" in err
    assert "stopped before running" not in err and "different shapes" not in err


def test_ensemble_notes_are_one_line_warnings(tmp_path, capsys, monkeypatch):
    _runner_stops(monkeypatch)
    csv = tmp_path / "m.csv"
    csv.write_text("time.dt\n2e-5\n1e-5\n")  # same time.steps: two batches, same records
    sets = _sets(["lattice.counts=[3, 3, 2]", "time.steps=400"])
    assert (
        main(["run", LATTICE, "--ensemble", str(csv), "--out", str(tmp_path / "e.h5")] + sets) == 2
    )
    err = capsys.readouterr().err.splitlines()
    notes = [ln for ln in err if "batches" in ln]
    assert notes == [
        "dem-jax run: warning: the 2 ensemble members run as 2 batches ([[0], [1]]): their "
        "scenes differ (a non-material key, or a seed that changes the packing geometry)"
    ]
    assert not [ln for ln in err if "UserWarning" in ln or "warnings.warn" in ln]


def _hyperslab(item, base: Path) -> np.ndarray:
    """The array an XDMF HyperSlab DataItem selects (start, stride, count over its HDF item)."""
    sel, src = list(item)
    rows = np.array(sel.text.split(), int).reshape(3, -1)
    name, path = src.text.split(":")
    with h5py.File(base / name) as fh:
        data = fh[path][()]
    idx = tuple(slice(a, a + s * c, s) for a, s, c in rows.T)
    return data[idx].reshape([int(n) for n in item.get("Dimensions").split()])


def test_sweep_with_frames_writes_one_xdmf_per_member(tmp_path, capsys):
    import json
    import xml.etree.ElementTree as ET

    out = tmp_path / "sw.h5"
    sets = _sets(TINY + ["output.frames=true"])
    sweep = ["--sweep", "contact.normal.k_maxwell=1e3,2e3"]
    assert main(["run", LATTICE, "--out", str(out)] + sweep + sets) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["xdmf"] == [str(tmp_path / f"sw.member-{m}.xdmf") for m in (0, 1)]
    with h5py.File(out) as fh:
        pos, t = fh["frames/positions"][()], fh["frames/time"][()]
        radius = fh["particles/radius"][()]
    assert pos.shape[:2] == (2, 2) and radius.shape == (2, pos.shape[2])
    assert not np.allclose(pos[0, -1], pos[1, -1])  # the members differ: a wrong slab shows
    for m in (0, 1):
        grids = ET.parse(tmp_path / f"sw.member-{m}.xdmf").getroot().find("Domain/Grid")
        assert len(grids) == 2
        for r, g in enumerate(grids):
            assert float(g.find("Time").get("Value")) == t[m, r]
            geo = _hyperslab(g.find("Geometry/DataItem"), tmp_path)
            np.testing.assert_array_equal(geo, pos[m, r])
            rad = g.find("Attribute[@Name='radius']/DataItem")
            np.testing.assert_array_equal(_hyperslab(rad, tmp_path), radius[m])
