"""Scene registry: ``scene.kind`` -> :class:`Kind` (schema, builder, optional hooks)."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

from dem_jax.config import ConfigError, apply_overrides, load_toml, resolve
from dem_jax.scenes import creep_test, lattice, pin_machine
from dem_jax.scenes.common import check_duration


class Kind(NamedTuple):
    """One scene kind.

    schema: ``schema() -> dict`` (:mod:`dem_jax.config`); build: ``build(cfg, **kw) ->
    Setup``. member_groups (optional): ``member_groups(cfg, material, groups) -> groups``, the
    derived output groups of one ensemble member whose material differs from the one the scene
    was built with (:func:`dem_jax.ensemble.run_ensemble` shares one built scene between
    material members): the scene replaces whatever its ``post`` derived from the built material
    (the lattice's closed-form creep curve).
    """

    schema: Callable
    build: Callable
    member_groups: Callable | None = None


SCENES: dict[str, Kind] = {
    "lattice_creep": Kind(lattice.creep_schema, lattice.build_creep, lattice.member_groups),
    "lattice_bench": Kind(lattice.bench_schema, lattice.build_bench),
    "creep_test": Kind(creep_test.schema, creep_test.build),
    "pin_machine": Kind(pin_machine.schema, pin_machine.build),
}


def register(kind: str, schema_fn, build_fn, member_groups=None) -> None:
    SCENES[kind] = Kind(schema_fn, build_fn, member_groups)


def resolve_config(raw: dict) -> dict:
    """Validate a raw config dict against the schema of its ``scene.kind``."""
    kind = raw.get("scene", {}).get("kind") if isinstance(raw.get("scene"), dict) else None
    if kind not in SCENES:
        raise ConfigError(f"scene.kind must be one of {sorted(SCENES)}, got {kind!r}")
    cfg = resolve(raw, SCENES[kind].schema())
    check_duration(cfg)  # at load, not after a pin machine's fill
    return cfg


def load_config(path, overrides=None) -> dict:
    return resolve_config(apply_overrides(load_toml(path), overrides))


def build(cfg: dict, **kw):
    """The :class:`~dem_jax.scenes.setup.Setup` of a resolved config.

    The builders turn config values into engine objects, whose constructors and checks
    (material, stable dt, walls, packing, neighbour settings) raise ``ValueError`` for values
    they refuse: here that is the user's config, so it is raised again as a
    :class:`ConfigError` with the same message (the original chained). A ``TypeError`` or any
    other exception is a bug and passes unchanged.
    """
    try:
        return SCENES[cfg["scene"]["kind"]].build(cfg, **kw)
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError(str(e)) from e


def member_groups(cfg: dict, material, groups: dict) -> dict:
    """``groups`` (a member's ``Setup.post`` output) with the scene kind's
    :attr:`Kind.member_groups` hook applied for ``material``; unchanged for kinds without."""
    hook = SCENES[cfg["scene"]["kind"]].member_groups
    return groups if hook is None else hook(cfg, material, groups)
