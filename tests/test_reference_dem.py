"""The C reference DEM (benchmarks/reference/lattice_dem.c) does the same physics as the engine.

Both start from the same bits (the input is written from the JAX scene and initial system by
benchmarks/bench_reference.py) and are compared after a short run in float64: the mean applied
normal force over the active contacts, the contact count, and the final positions, velocities
and spins. Skipped without gcc.
"""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not available")


def _load_driver():
    spec = importlib.util.spec_from_file_location(
        "bench_reference", ROOT / "benchmarks" / "bench_reference.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


br = _load_driver()


# the LAMMPS-style build (scalar pair loop) and the vectorised pair pass
BUILDS = ["O3-native", "O3-native-simd"]


@pytest.fixture(scope="module", params=BUILDS)
def exe(request, tmp_path_factory):
    assert jax.config.jax_enable_x64, "tests run in float64 (conftest)"
    out = tmp_path_factory.mktemp("ref") / f"lattice_dem_{request.param}"
    return br.compile_reference(out, br.BUILDS[request.param])


_JAX_CACHE: dict = {}


def _jax_bench(n, steps, overrides):
    """``run_bench`` of the scene, once per scene for all builds."""
    from dem_jax.bench import run_bench

    key = (n, steps, tuple(overrides or ()))
    if key not in _JAX_CACHE:
        cfg, _ = br.bench_setup(n, steps, overrides)
        _JAX_CACHE[key] = run_bench(cfg, "float64")
    return _JAX_CACHE[key]


def _run_both(exe, tmp_path, n, steps, overrides=None):
    cfg, setup = br.bench_setup(n, steps, overrides)
    inp = tmp_path / "in.bin"
    br.write_input(inp, setup)
    c = br.run_reference(exe, inp, steps, tmp_path / "dump.bin")
    return cfg, setup, c, _jax_bench(n, steps, overrides)


def _rel(a, b):
    return abs(a - b) / abs(b)


def test_bench_scene_mean_force_and_contacts(exe, tmp_path):
    _, _, c, j = _run_both(exe, tmp_path, 6, 50)
    assert c["particles"] == j["particles"] == 216
    assert c["steps"] == j["steps"] == 50
    assert c["mean_normal_force_final"] > 0
    assert _rel(c["mean_normal_force_final"], j["mean_normal_force_final"]) < 1e-9
    assert c["contacts_mean"] == j["contacts_mean"]
    assert c["rebuilds"] == 0  # the list of t = 0 lasts these 50 steps (moves << skin/2)
    for key in ("seconds", "particle_steps_per_s", "contact_updates_per_s"):
        assert c[key] > 0


_ROLLOUT_CACHE: dict = {}


def test_final_state_matches_engine(exe, tmp_path):
    """Positions, velocities and spins after 50 steps, against a rollout of the same scene."""
    from dem_jax.rollout import make_rollout

    steps = 50
    cfg, setup = br.bench_setup(6, steps)
    inp = tmp_path / "in.bin"
    br.write_input(inp, setup)
    br.run_reference(exe, inp, steps, tmp_path / "dump.bin")
    d = br.read_dump(tmp_path / "dump.bin")
    if "s" not in _ROLLOUT_CACHE:
        fn = jax.jit(make_rollout(setup.sim, lambda m, s: {}, steps, 1))
        _ROLLOUT_CACHE["s"] = fn(setup.material, setup.system)[0]
    s = _ROLLOUT_CACHE["s"]
    box = np.asarray(setup.sim.scene.box)
    dpos = np.asarray(s.pos) - d["pos"]
    dpos -= box * np.round(dpos / box)
    assert np.max(np.abs(dpos)) < 1e-12 * box[0]
    for name in ("vel", "omega"):
        a = np.asarray(getattr(s, name))
        # round-off only: the overlaps (2e-5 m) are differences of millimetre distances, so
        # the forces carry ~1e-14 relative noise, which the rotational dynamics amplify
        assert np.max(np.abs(a - d[name])) < 1e-8 * np.max(np.abs(a)), name
    # every listed pair is an active contact here, with a compressive normal force
    assert np.all(d["delta"] > 0) and np.all(d["f_n"] > 0)


def test_collisional_scene_exercises_every_rule(exe, tmp_path):
    """1 m/s initial velocities: contacts are lost and made, pull (tension rule), slip on the
    Coulomb cap, and the list is rebuilt with history carried by partner id."""
    _, _, c, j = _run_both(exe, tmp_path, 6, 50, ["lattice.velocity=1.0"])
    assert c["rebuilds"] > 0
    assert c["losses"] > 0
    assert c["tension"] > 0
    assert c["slips"] > 0
    assert c["contacts_mean"] < 6.0
    assert c["contacts_mean"] == j["contacts_mean"]
    assert _rel(c["mean_normal_force_final"], j["mean_normal_force_final"]) < 1e-9
