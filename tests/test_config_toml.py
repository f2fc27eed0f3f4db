"""dem_jax.config.dumps_toml: a resolved config written as TOML reads back to itself (what the
DEM fit's OUT.scene.toml relies on for `dem-jax run`)."""

import tomllib
from pathlib import Path

import pytest

from dem_jax import scenes
from dem_jax.config import dumps_toml, without_none

SCENE_CONFIGS = sorted(
    p.name
    for p in (Path(__file__).resolve().parent.parent / "configs").glob("*.toml")
    if not p.name.startswith("fit_")
)


@pytest.mark.parametrize("name", SCENE_CONFIGS)
def test_resolved_scene_config_round_trips(name):
    cfg = scenes.load_config(Path("configs") / name)
    text = dumps_toml(cfg)
    assert tomllib.loads(text) == without_none(cfg)
    assert scenes.resolve_config(tomllib.loads(text)) == cfg


def test_escaped_strings_extreme_floats_odd_keys_round_trip_other_types_refused():
    cfg = {"a": {"s": 'say "hi"\n', "x": 1e-300, "big": 1e300, "inf": float("inf"), "n": None}}
    cfg["a"]["odd key"] = [1, 2.5, True]
    back = tomllib.loads(dumps_toml(cfg))
    assert back == {
        "a": {
            "s": 'say "hi"\n',
            "x": 1e-300,
            "big": 1e300,
            "inf": float("inf"),
            "odd key": [1, 2.5, True],
        }
    }
    with pytest.raises(TypeError, match="a.b: a complex cannot be written"):
        dumps_toml({"a": {"b": 1j}})
