"""Scene registry: ``scene.kind`` -> (schema, builder)."""

from __future__ import annotations

from dem_jax.config import ConfigError, apply_overrides, load_toml, resolve
from dem_jax.scenes import creep_test, lattice, pin_machine
from dem_jax.scenes.common import check_duration

SCENES = {
    "lattice_creep": (lattice.creep_schema, lattice.build_creep),
    "lattice_bench": (lattice.bench_schema, lattice.build_bench),
    "creep_test": (creep_test.schema, creep_test.build),
    "pin_machine": (pin_machine.schema, pin_machine.build),
}


def register(kind: str, schema_fn, build_fn) -> None:
    SCENES[kind] = (schema_fn, build_fn)


def resolve_config(raw: dict) -> dict:
    """Validate a raw config dict against the schema of its ``scene.kind``."""
    kind = raw.get("scene", {}).get("kind") if isinstance(raw.get("scene"), dict) else None
    if kind not in SCENES:
        raise ConfigError(f"scene.kind must be one of {sorted(SCENES)}, got {kind!r}")
    cfg = resolve(raw, SCENES[kind][0]())
    check_duration(cfg)  # at load, not after a pin machine's fill
    return cfg


def load_config(path, overrides=None) -> dict:
    return resolve_config(apply_overrides(load_toml(path), overrides))


def build(cfg: dict, **kw):
    return SCENES[cfg["scene"]["kind"]][1](cfg, **kw)
