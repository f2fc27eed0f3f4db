"""The persistent compilation cache (dem_jax.cache): where it lives, that a second process
loads what the first compiled, and that a bad folder or a corrupt entry degrades to compiling."""

import json
import os
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest

from dem_jax import cache

# One process: enable the cache the way the drivers do, compile a small program, report the
# cache events JAX recorded (public jax.monitoring listener) and the result.
CHILD = textwrap.dedent(
    """
    import json, warnings
    import jax, jax.numpy as jnp
    events = []
    jax.monitoring.register_event_listener(lambda name, **kw: events.append(name))
    from dem_jax import cache
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        folder = cache.enable()
        y = jax.jit(lambda x: jnp.sin(x) @ jnp.cos(x).T + 1.0)(jnp.ones((8, 8)))
    print(json.dumps({
        "dir": None if folder is None else str(folder),
        "hits": sum(e.endswith("cache_hits") for e in events),
        "misses": sum(e.endswith("cache_misses") for e in events),
        "warnings": [str(x.message) for x in w],
        "y": float(y[0, 0]),
    }))
    """
)


def _child(env_value, **extra_env):
    env = {**os.environ, "DEM_JAX_CACHE_DIR": env_value, **extra_env}
    p = subprocess.run(
        [sys.executable, "-c", CHILD], capture_output=True, text=True, env=env, timeout=120
    )
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_cache_dir_from_environment(monkeypatch, tmp_path):
    monkeypatch.setenv(cache.ENV, "off")
    assert cache.cache_dir() is None
    monkeypatch.setenv(cache.ENV, " OFF ")
    assert cache.cache_dir() is None
    monkeypatch.setenv(cache.ENV, str(tmp_path / "c"))
    assert cache.cache_dir() == tmp_path / "c"
    monkeypatch.delenv(cache.ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cache.cache_dir() == tmp_path / "dem-jax" / "xla"


def test_second_process_loads_the_compiled_program(tmp_path):
    folder = tmp_path / "xla"
    first = _child(str(folder))
    assert first["dir"] == str(folder) and first["hits"] == 0 and first["misses"] >= 1
    assert any(folder.iterdir()), "the first process wrote no cache entry"
    second = _child(str(folder))
    assert second["hits"] >= 1 and second["misses"] == 0
    assert second["y"] == first["y"]


def test_programs_under_a_second_are_cached_unless_the_user_says_otherwise(tmp_path):
    # the child's program compiles in milliseconds, under JAX's own 1 s threshold: enable()
    # lowers it to 0 (the test above shows the entry is written and loaded) ...
    folder = tmp_path / "xla"
    res = _child(str(folder), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="100")
    # ... but keeps a threshold the user set: nothing compiles for 100 s, nothing is written
    assert res["dir"] == str(folder) and res["hits"] == 0
    assert not folder.exists() or not [p for p in folder.iterdir() if p.is_file()]


def test_off_writes_nothing(tmp_path):
    # the per-user default folder would be under tmp_path: "off" must leave it empty
    res = _child("off", XDG_CACHE_HOME=str(tmp_path))
    assert res["dir"] is None and res["hits"] == 0
    assert not list(tmp_path.iterdir())
    on = _child("", XDG_CACHE_HOME=str(tmp_path))  # unset: the default folder is used
    assert on["dir"] == str(tmp_path / "dem-jax" / "xla") and on["misses"] >= 1


def test_unwritable_folder_warns_and_compiles(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    res = _child(str(blocker / "xla"))  # its parent is a file: cannot be created
    assert res["dir"] is None
    assert any("compilation cache off" in m and "DEM_JAX_CACHE_DIR" in m for m in res["warnings"])
    assert res["y"] == pytest.approx(_child("off")["y"], rel=0, abs=0)


def test_corrupt_entry_warns_and_compiles(tmp_path):
    folder = tmp_path / "xla"
    good = _child(str(folder))
    entries = [p for p in folder.iterdir() if p.is_file()]
    assert entries
    for p in entries:
        p.write_bytes(b"not an executable")
    res = _child(str(folder))
    assert res["y"] == good["y"]
    assert any("cache" in m.lower() for m in res["warnings"]), res


# One process: the cache enabled as the drivers do, one small packing made (or loaded); reports
# whether the engine ran (the compression phase called) and the packing's bytes.
PACKING_CHILD = textwrap.dedent(
    """
    import hashlib, json, warnings
    import jax
    jax.config.update("jax_enable_x64", True)
    from dem_jax import cache, packing
    calls = []
    compress = packing._compress
    packing._compress = lambda *a, **k: calls.append(1) or compress(*a, **k)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        cache.enable()
        p = packing.make_packing(2, 24, 1e-3, polydispersity=0.2, seed=3, max_steps=4000)
    print(json.dumps({
        "made": len(calls),
        "pos": hashlib.sha256(p.pos.tobytes() + p.radius.tobytes()).hexdigest(),
        "box": list(p.box), "fraction": p.fraction, "steps": p.info["steps"],
        "warnings": [str(x.message) for x in w],
    }))
    """
)


def _packing_child(env_value):
    env = {**os.environ, "DEM_JAX_CACHE_DIR": env_value}
    p = subprocess.run(
        [sys.executable, "-c", PACKING_CHILD], capture_output=True, text=True, env=env, timeout=300
    )
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_second_process_loads_the_packing_bit_for_bit(tmp_path):
    folder = tmp_path / "xla"
    first = _packing_child(str(folder))
    assert first["made"] == 1
    assert len(list((folder / "packings").glob("*.npz"))) == 1
    second = _packing_child(str(folder))
    assert second["made"] == 0, "the second process made the packing again"
    for k in ("pos", "box", "fraction", "steps"):
        assert second[k] == first[k], k
    # a damaged entry: a warning naming it, the packing made again (the same one)
    for p in (folder / "packings").glob("*.npz"):
        p.write_bytes(b"PK not a zip")
    third = _packing_child(str(folder))
    assert third["made"] == 1 and third["pos"] == first["pos"]
    assert any("unreadable" in m for m in third["warnings"]), third["warnings"]
    # off: made in every process
    off = _packing_child("off")
    assert off["made"] == 1 and off["pos"] == first["pos"]


def test_packing_entries_are_keyed_by_the_code(monkeypatch, tmp_path):
    monkeypatch.setitem(cache._state, "dir", tmp_path)
    monkeypatch.setitem(cache._state, "code", "a")
    a = cache.entry("packings", (2, 24))
    assert a.parent == tmp_path / "packings" and a == cache.entry("packings", (2, 24))
    assert a != cache.entry("packings", (2, 25))
    monkeypatch.setitem(cache._state, "code", "b")  # another version of the package
    assert cache.entry("packings", (2, 24)) != a
    monkeypatch.setitem(cache._state, "dir", None)  # not enabled: nothing on disk
    assert cache.entry("packings", (2, 24)) is None


def test_an_unwritable_packing_folder_warns_once_and_keeps_nothing(monkeypatch, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    monkeypatch.setitem(cache._state, "dir", blocker)  # packings/ would be under a file
    monkeypatch.setitem(cache._state, "warned", False)
    path = cache.entry("packings", ("key",))
    arrays = {"pos": np.zeros((2, 3))}
    with pytest.warns(UserWarning, match="cache entry not written"):
        cache.store(path, arrays, {"box": [1.0, 2.0]})
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once per process
        cache.store(path, arrays, {"box": [1.0, 2.0]})
    assert cache.load(path) is None and blocker.read_text() == "not a folder"
    # and a value JSON cannot hold is a bug, with its traceback
    with pytest.raises(TypeError, match="object is not JSON"):
        cache.store(tmp_path / "x.npz", arrays, {"bad": object()})
    assert not list(tmp_path.glob("x.npz*"))
