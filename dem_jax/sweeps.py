"""Ensemble members from the command line: ``--sweep`` items (their Cartesian product) and
``--ensemble`` CSV rows, resolved into one config per member, and the members' batched
material (the overview: :mod:`dem_jax.ensemble`; user guide: docs/ensembles.md)."""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import jax
import numpy as np

from dem_jax import scenes
from dem_jax.batching import stack
from dem_jax.config import ConfigError, apply_overrides, parse_override, toml_value
from dem_jax.scenes.common import apply_field, material_from_cfg
from dem_jax.simulate import Simulation, check_dt, check_material

MATERIAL_PREFIXES = ("contact.normal.", "contact.shear.", "contact.wall.")
MATERIAL_KEYS = ("contact.friction",)
SEED_KEYS = ("packing.seed", "scene.seed")


# --------------------------------------------------------------------------- sweeps


def _split_top(raw: str) -> list[str]:
    """Split at commas outside brackets / quotes."""
    parts, depth, cur, quote = [], 0, [], None
    for ch in raw:
        if quote:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
            continue
        cur.append(ch)
    parts.append("".join(cur))
    return [p.strip() for p in parts]


def is_material_key(key: str) -> bool:
    return key in MATERIAL_KEYS or key.startswith(MATERIAL_PREFIXES)


def is_seed_key(key: str) -> bool:
    """Keys that change only the initial state (the packing / initial velocities)."""
    return key in SEED_KEYS


def parse_sweep(items: Sequence[str]) -> list[tuple[str, list]]:
    """``["key=v1,v2", ...]`` -> [(key, [v1, v2]), ...] (TOML values); material and seed keys
    only."""
    out = []
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--sweep expects key.path=v1,v2,..., got {item!r}")
        key, raw = item.split("=", 1)
        key = key.strip()
        if not (is_material_key(key) or is_seed_key(key)):
            raise ConfigError(
                f"--sweep {key}: only contact parameters "
                f"({', '.join(p + '*' for p in MATERIAL_PREFIXES)}, {', '.join(MATERIAL_KEYS)}) "
                f"and seeds ({', '.join(SEED_KEYS)}) can be swept; {key} changes the compiled "
                "scene (give the members in an --ensemble CSV, which runs such members as "
                "separate batches, or run separate configs)"
            )
        if key in [k for k, _ in out]:
            raise ConfigError(f"--sweep {key} is given twice")
        parts = _split_top(raw)
        if not parts or any(not p for p in parts):
            raise ConfigError(f"--sweep {key}: empty value in {raw!r}")
        values = [parse_override(f"{key}={p}")[1] for p in parts]
        out.append((key, values))
    if not out:
        raise ConfigError("--sweep: no sweep given")
    return out


def sweep_points(sweeps: list[tuple[str, list]]) -> list[tuple]:
    """The Cartesian product of the sweeps' values (first sweep slowest)."""
    return list(itertools.product(*[v for _, v in sweeps]))


def member_configs(raw: dict, sweeps: list[tuple[str, list]]) -> list[dict]:
    """Resolved configs of every member: ``raw`` (an unresolved config dict, overrides already
    applied) with each sweep point set."""
    keys = [k for k, _ in sweeps]
    return [
        scenes.resolve_config(
            apply_overrides(raw, [f"{k}={toml_value(v)}" for k, v in zip(keys, point, strict=True)])
        )
        for point in sweep_points(sweeps)
    ]


def member_materials(
    cfgs: list[dict], sim: Simulation, index: Sequence[int] | None = None, member_scenes=None
):
    """The batched material of ``cfgs`` for the (shared) scene of ``sim``: same structure for
    every member, each checked against the scene (parameters, dt stability). ``index``: the
    members' numbers in the ensemble, for the error messages (default 0, 1, ...).
    ``member_scenes``: each member's own scene to check it against (a batch of packings: each
    has its own masses, which bound the stable dt); default ``sim.scene`` for all."""
    index = list(range(len(cfgs))) if index is None else list(index)
    member_scenes = [sim.scene] * len(cfgs) if member_scenes is None else list(member_scenes)
    mats = []
    for i, cfg, scene in zip(index, cfgs, member_scenes, strict=True):
        m, _ = apply_field(material_from_cfg(cfg, walls=bool(scene.walls)), cfg, scene.n)
        try:
            check_material(scene, m)
            check_dt(scene, m, cfg["time"]["allow_unstable_dt"])
        except (ValueError, TypeError) as e:
            raise ConfigError(f"ensemble member {i}: {e}") from None
        mats.append(jax.tree_util.tree_map(lambda x: np.asarray(x, float), m))
    ref = jax.tree_util.tree_structure(mats[0])
    shapes0 = [np.shape(x) for x in jax.tree_util.tree_leaves(mats[0])]
    for i, m in zip(index[1:], mats[1:], strict=True):
        same = jax.tree_util.tree_structure(m) == ref and shapes0 == [
            np.shape(x) for x in jax.tree_util.tree_leaves(m)
        ]
        if not same:
            raise ConfigError(
                f"ensemble member {i} has a different contact law structure from member "
                f"{index[0]} "
                "(number of Kelvin units, or friction set in one but not the other); every "
                "member of one batch must have the same"
            )
    return stack(mats)


# --------------------------------------------------------------------------- CSV ensembles


def read_ensemble_csv(path) -> tuple[list[str], list[list]]:
    """``--ensemble FILE.csv`` -> (keys, rows of values).

    The header names config keys (dotted paths, e.g. ``contact.normal.k_maxwell``,
    ``packing.seed``); each further row is one member, its cells TOML values (quote a cell
    that holds a list: ``"[2e3, 5e3]"``; a bare word is a string). Lines starting with ``#``
    and blank lines are skipped. Errors (ConfigError) name the file, row and key.
    """
    import csv
    from pathlib import Path

    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigError(f"--ensemble {str(path)!r}: cannot read it ({e.strerror})") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    rows = list(csv.reader(lines, skipinitialspace=True))
    if not rows:
        raise ConfigError(f"--ensemble {path}: no header row (config keys) found")
    keys = [k.strip() for k in rows[0]]
    where = f"--ensemble {path}"
    for k in keys:
        if not k or any(not part for part in k.split(".")):
            raise ConfigError(f"{where}: header entry {k!r} is not a dotted config key")
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise ConfigError(f"{where}: key(s) {dup} given twice in the header")
    if len(rows) < 2:
        raise ConfigError(f"{where}: no member rows after the header")
    out = []
    for r, row in enumerate(rows[1:], 2):
        if len(row) != len(keys):
            raise ConfigError(
                f"{where} row {r}: {len(row)} values for the {len(keys)} keys of the header"
            )
        vals = []
        for k, cell in zip(keys, row, strict=True):
            if not cell.strip():
                raise ConfigError(f"{where} row {r}: empty value for {k}")
            try:
                vals.append(parse_override(f"{k}={cell.strip()}")[1])
            except ConfigError as e:
                raise ConfigError(f"{where} row {r}: {e}") from None
        out.append(vals)
    return keys, out


def configs_from_rows(raw: dict, keys: Sequence[str], rows: Sequence, where: str = "") -> list:
    """Resolved configs of members given as rows of values for ``keys`` (errors name the row:
    unknown keys, wrong types and bad values come from the scene's schema)."""
    cfgs = []
    for r, vals in enumerate(rows):
        sets = [f"{k}={toml_value(v)}" for k, v in zip(keys, vals, strict=True)]
        try:
            cfgs.append(scenes.resolve_config(apply_overrides(raw, sets)))
        except ConfigError as e:
            raise ConfigError(f"{where or 'ensemble'} member {r}: {e}") from None
    return cfgs
