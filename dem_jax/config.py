"""TOML scene configuration: schemas with defaults, ``--set`` overrides, errors that name the key.

A schema is a nested ``dict``: a key maps either to a sub-schema (a table), to
``Optional(sub-schema)`` (a table that may be absent, resolved to ``None``) or to a
:class:`Field`. :func:`resolve` returns a plain nested ``dict`` with every default filled in.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REQUIRED = object()


class ConfigError(ValueError):
    """A configuration value is unknown, mistyped or non-physical; the message names the key."""


@dataclass(frozen=True)
class Field:
    """One config value.

    kind: ``float``, ``int``, ``bool``, ``str``, ``"floats"`` (list of float), ``"ints"``,
      ``"bools"``, ``"auto_bool"`` (true, false or the string ``"auto"``) or ``"any"``.
    positive / nonneg: numeric bounds (each element for lists).
    choices: allowed values of a ``str``.
    length: required list length (``None``: any, at least one).
    """

    kind: Any
    default: Any = REQUIRED
    positive: bool = False
    nonneg: bool = False
    choices: tuple | None = None
    length: int | None = None
    doc: str = ""


@dataclass(frozen=True)
class Optional:
    schema: dict


def load_toml(path: str | Path) -> dict:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"config file {str(path)!r} does not exist") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config file {str(path)!r} is not valid TOML: {e}") from None


def shipped(name: str) -> dict:
    """A shipped config, ``configs/NAME.toml`` (``NAME`` with or without ``.toml``), read from
    the installed package (package data ``dem_jax.configs``: the files of the source tree's
    ``configs/``, mapped in pyproject.toml). Raises :class:`ConfigError` for an unknown name."""
    import importlib.resources

    stem = name.removesuffix(".toml")
    res = importlib.resources.files("dem_jax.configs") / f"{stem}.toml"
    if not res.is_file():
        known = sorted(p.name[:-5] for p in shipped_files())
        raise ConfigError(f"no shipped config {stem!r}; shipped: {', '.join(known)}")
    return tomllib.loads(res.read_text(encoding="utf-8"))


def shipped_files() -> list:
    """The shipped configs (``importlib.resources`` entries of ``dem_jax.configs``), sorted."""
    import importlib.resources

    files = importlib.resources.files("dem_jax.configs").iterdir()
    return sorted((p for p in files if p.name.endswith(".toml")), key=lambda p: p.name)


def parse_override(item: str) -> tuple[list[str], Any]:
    """``"a.b.c=VALUE"`` -> (["a", "b", "c"], value); TOML syntax, bare words as strings."""
    if "=" not in item:
        raise ConfigError(f"--set expects key.path=value, got {item!r}")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not p for p in key.split(".")):
        raise ConfigError(f"--set key {key!r} is not a dotted key path")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()  # a bare word such as exponential
    return key.split("."), value


def apply_overrides(cfg: dict, overrides: list[str] | None) -> dict:
    """Return a copy of ``cfg`` with each ``key.path=value`` set (tables created as needed)."""
    import copy

    out = copy.deepcopy(cfg)
    for item in overrides or []:
        path, value = parse_override(item)
        node = out
        for p in path[:-1]:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"--set {item!r}: {p!r} is a value, not a table")
            node = nxt
        node[path[-1]] = value
    return out


def _check_number(key: str, v, field: Field, integer: bool):
    if (
        isinstance(v, bool)
        or not isinstance(v, int | float)
        or (integer and not isinstance(v, int))
    ):
        want = "an integer" if integer else "a number"
        raise ConfigError(f"{key} must be {want}, got {v!r}")
    if not integer and not math.isfinite(v):
        raise ConfigError(f"{key} must be finite, got {v!r}")
    if field.positive and not v > 0:
        raise ConfigError(f"{key} must be > 0, got {v!r}")
    if field.nonneg and not v >= 0:
        raise ConfigError(f"{key} must be >= 0, got {v!r}")
    return int(v) if integer else float(v)


def _check_field(key: str, v, field: Field):
    k = field.kind
    if k == "any":
        return v
    if k is bool:
        if not isinstance(v, bool):
            raise ConfigError(f"{key} must be true or false, got {v!r}")
        return v
    if k == "auto_bool":
        if not isinstance(v, bool) and v != "auto":
            raise ConfigError(f'{key} must be true, false or "auto", got {v!r}')
        return v
    if k is str:
        if not isinstance(v, str):
            raise ConfigError(f"{key} must be a string, got {v!r}")
        if field.choices and v not in field.choices:
            raise ConfigError(f"{key} = {v!r} is not one of {list(field.choices)}")
        return v
    if k in (float, int):
        return _check_number(key, v, field, k is int)
    if k in ("floats", "ints", "bools"):
        if not isinstance(v, list) or not v:
            raise ConfigError(f"{key} must be a non-empty list, got {v!r}")
        if field.length is not None and len(v) != field.length:
            raise ConfigError(f"{key} must have {field.length} entries, got {len(v)}")
        if k == "bools":
            return [_check_field(f"{key}[{i}]", x, Field(bool)) for i, x in enumerate(v)]
        sub = Field(float if k == "floats" else int, positive=field.positive, nonneg=field.nonneg)
        return [_check_field(f"{key}[{i}]", x, sub) for i, x in enumerate(v)]
    raise TypeError(f"bad schema kind {k!r} for {key}")


def resolve(cfg: dict, schema: dict, prefix: str = "") -> dict:
    """Validate ``cfg`` against ``schema`` and fill in defaults; raise :class:`ConfigError`."""
    if not isinstance(cfg, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'config'} must be a table")
    unknown = sorted(set(cfg) - set(schema))
    if unknown:
        raise ConfigError(
            f"unknown config key {prefix + unknown[0]!r}; known keys here: "
            f"{', '.join(prefix + k for k in schema)}"
        )
    out = {}
    for name, spec in schema.items():
        key = prefix + name
        if isinstance(spec, Optional):
            out[name] = resolve(cfg[name], spec.schema, key + ".") if name in cfg else None
        elif isinstance(spec, dict):
            out[name] = resolve(cfg.get(name, {}), spec, key + ".")
        elif name in cfg:
            out[name] = _check_field(key, cfg[name], spec)
        elif spec.default is REQUIRED:
            raise ConfigError(
                f"missing config key {key!r}" + (f" ({spec.doc})" if spec.doc else "")
            )
        else:
            out[name] = spec.default
    return out


def load(path: str | Path, schema: dict, overrides: list[str] | None = None) -> dict:
    """Load a TOML file, apply ``--set`` overrides, resolve against ``schema``."""
    return resolve(apply_overrides(load_toml(path), overrides), schema)


def without_none(cfg: dict) -> dict:
    """A copy of a (resolved) config without its None values, at every depth: what a TOML file
    (which has no null) holds, and what :func:`resolve` reads back to the same config."""
    return {
        k: without_none(v) if isinstance(v, dict) else v for k, v in cfg.items() if v is not None
    }


def _toml_key(k: str) -> str:
    import json

    return k if k and all(c.isalnum() or c in "_-" for c in k) else json.dumps(k)


def toml_value(v, key: str = "value") -> str:
    """A value as TOML text (what ``--set`` / ``--sweep`` / the ensemble CSV read back);
    ``key`` names it in the error for a type TOML cannot hold."""
    import json

    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if v != v else ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return json.dumps(v)  # JSON string escapes are TOML basic-string escapes
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x, key) for x in v) + "]"
    raise TypeError(f"{key}: a {type(v).__name__} cannot be written to TOML")


def dumps_toml(cfg: dict) -> str:
    """TOML text of a config (tables; str, bool, int, float and lists of them; None values
    left out): ``tomllib.loads(dumps_toml(c)) == without_none(c)``."""
    lines: list[str] = []

    def table(d: dict, prefix: str) -> None:
        items = [(k, v) for k, v in d.items() if v is not None and not isinstance(v, dict)]
        subs = [(k, v) for k, v in d.items() if isinstance(v, dict)]
        if prefix and (items or not subs):
            lines.append(f"[{prefix}]")
        lines.extend(f"{_toml_key(k)} = {toml_value(v, prefix + '.' + k)}" for k, v in items)
        if items:
            lines.append("")
        for k, v in subs:
            table(v, f"{prefix}.{_toml_key(k)}" if prefix else _toml_key(k))

    table(cfg, "")
    return "\n".join(lines).rstrip("\n") + "\n"
