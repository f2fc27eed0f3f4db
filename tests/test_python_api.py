"""The Python facade (dem_jax.load, Setup.run, Setup.curve) and its documented example."""

import re
from pathlib import Path

import jax
import numpy as np
import pytest

import dem_jax
from dem_jax.config import ConfigError

DOC = Path(__file__).resolve().parent.parent / "docs" / "python_api.md"


def doc_example() -> str:
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    assert len(blocks) == 1, "docs/python_api.md should hold one python example"
    return blocks[0]


def test_documented_example_runs_and_its_gradient_equals_central_differences():
    ns: dict = {}
    exec(compile(doc_example(), str(DOC), "exec"), ns)
    setup, final = ns["setup"], ns["final_compliance"]
    # run() (chunked driver, the CLI's records) and curve() (one scan) simulate the same thing
    d_run = ns["out"]["groups"]["creep"]["compliance"]
    np.testing.assert_allclose(np.asarray(setup.curve()), d_run, rtol=1e-10)
    # central difference, h = 1e-4 relative: truncation ~ h^2 = 1e-8, rounding ~ 1e-16 / h
    k, h = 1e3, 0.1
    f = jax.jit(final)
    fd = (float(f(k + h)) - float(f(k - h))) / (2 * h)
    assert float(ns["dD_dk"]) == pytest.approx(fd, rel=1e-5)
    assert float(ns["dD_dk"]) < 0  # a stiffer Maxwell spring: less compliance


def test_load_takes_a_path_a_dict_and_names_bad_keys(tmp_path):
    import tomllib

    path = "configs/lattice_creep.toml"
    with open(path, "rb") as fh:
        raw = tomllib.load(fh)
    a = dem_jax.load(path, ["lattice.counts=[3, 3, 3]"])
    b = dem_jax.load(raw, ["lattice.counts=[3, 3, 3]"])
    assert a.cfg == b.cfg and a.steps == b.steps
    with pytest.raises(ConfigError, match="unknown config key 'time.dtt'"):
        dem_jax.load("lattice_creep", ["time.dtt=1"])
    with pytest.raises(ConfigError, match="does not exist"):
        dem_jax.load(tmp_path / "none.toml")
