"""Ensembles: B simulations that differ in contact parameters or seeds, run as one vmapped program.

The scene (:class:`dem_jax.simulate.Scene`: shapes, capacity, dt, features) is static and
shared within a batch; the members differ in their :class:`dem_jax.simulate.Material`, whose
array leaves get a leading ensemble axis (B, ...), and (seed ensembles) in their initial
:class:`dem_jax.simulate.System`. :func:`ensemble_rollout` is ``jax.vmap`` of
:func:`dem_jax.rollout.make_rollout` over that axis; :func:`run_batch` is the host driver (jit-
compiled chunks, overflow growth, optional sharding); :func:`run_ensemble` is the
``dem-jax run CONFIG --sweep key=v1,v2,... | --ensemble FILE.csv`` entry point (one HDF5 with a
leading ensemble axis). User guide: ``docs/ensembles.md``.

Members
-------
``--sweep contact.normal.k_maxwell=1e3,2e3`` (repeatable; several sweeps make their Cartesian
product, the first sweep varying slowest). Values use TOML syntax, split at top-level commas, so
a list-valued key reads ``--sweep "contact.normal.k_kelvin=[2e3,5e3],[3e3,6e3]"``. Sweeps take
material keys (``contact.normal.*``, ``contact.shear.*``, ``contact.wall.*``,
``contact.friction``) and seeds (:data:`SEED_KEYS`); other keys are refused with an error naming
them. ``--ensemble FILE.csv`` (:func:`read_ensemble_csv`): a header of config keys, one row per
member, any key. :func:`plan_batches` groups the members: material-only differences share one
built scene and initial system; seed differences give each member its own system and share a
batch when the scenes are identical (:func:`same_scene`); anything else runs as a separate
batch. Every member of a batch must have the same material structure (number of Kelvin units,
friction present in all or none) and pass the scene's dt stability check.

Neighbour rebuilds and overflow under vmap
------------------------------------------
The members' rebuild predicates are reduced over the vmap axis (:func:`batched`,
``Scene.ensemble_axis``): all members rebuild together when any needs it, and the rebuild stays
a ``lax.cond`` branch (with a per-member predicate vmap makes it a ``select`` that rebuilds
every step: ``sync_rebuild=False``, kept for the benchmark). An early rebuild is always valid.
The sticky overflow flag is per member: after every chunk the host reads the (B,) flags,
reports the overflowing members by index (a warning and ``info["overflows"]``), grows every
member's starting state of that chunk to the larger capacity (:func:`dem_jax.rollout.grow`, one
capacity for all, sized from the largest candidate count of any member) and re-runs the whole
chunk for the batch. Members that did not overflow give the same numbers as before: a larger
buffer does not change the contacts found.

Sharding and several processes
------------------------------
With ``shard=True`` (or a :class:`jax.sharding.Mesh`) the ensemble axis of the materials and
systems is placed with ``NamedSharding(Mesh(devices, ("ensemble",)), PartitionSpec("ensemble"))``
over all visible devices (:func:`ensemble_mesh`); ``jit`` then partitions the vmapped rollout
along that axis (the only communication: the joint rebuild predicate and the final gather).
B must be a multiple of the device count: ``pad=True`` (the default of :func:`run_batch`) pads
with copies of member 0 and drops them again; ``pad=False`` raises. Under ``jax.distributed``
(several processes, ``--distributed``) every process builds the same batch and places its own
shards (:func:`shard`), records are gathered to every process (:func:`to_host`) and only
process 0 writes the HDF5. Tested on the CPU with 4 forced host devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=4``) and with two local processes
(``tests/test_ensemble.py``); not run on GPUs. The particle axis is not sharded
(``docs/ensembles.md``).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import warnings
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from dem_jax import cache, scenes
from dem_jax.capacity import GROWTH, Overflow
from dem_jax.config import ConfigError, parse_override
from dem_jax.rollout import Progress, grow, make_rollout
from dem_jax.scenes.common import apply_field, material_from_cfg
from dem_jax.simulate import (
    Material,
    Simulation,
    System,
    check_dt,
    check_material,
    make_simulation,
)

AXIS = "ensemble"  # the device-mesh axis
MEMBER_AXIS = "members"  # the vmap axis (Scene.ensemble_axis)
MATERIAL_PREFIXES = ("contact.normal.", "contact.shear.", "contact.wall.")
MATERIAL_KEYS = ("contact.friction",)
SEED_KEYS = ("packing.seed", "scene.seed")


# --------------------------------------------------------------------------- pytree helpers


def stack(trees: Sequence) -> object:
    """Stack PyTrees of identical structure on a new leading axis."""
    return jax.tree_util.tree_map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *trees)


def member(tree, i: int):
    """Member ``i`` of a batched PyTree."""
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def broadcast(tree, b: int):
    """A shared PyTree repeated ``b`` times on a new leading axis."""
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (b,) + jnp.shape(x)), tree)


def _pad(tree, n: int):
    """Append ``n`` copies of member 0."""
    if n == 0:
        return tree
    return jax.tree_util.tree_map(
        lambda x: jnp.concatenate([x, jnp.broadcast_to(x[:1], (n,) + x.shape[1:])]), tree
    )


# --------------------------------------------------------------------------- the program


@functools.lru_cache(maxsize=16)
def batched(sim: Simulation) -> Simulation:
    """``sim`` rebuilt with ``Scene.ensemble_axis = MEMBER_AXIS``: inside the member ``vmap``
    the neighbour-rebuild predicate is reduced over the batch (all members rebuild together
    when any needs it), so the rebuild stays a ``lax.cond`` branch instead of a per-member
    ``select`` evaluated every step. Cached per simulation (one compile per scene)."""
    if sim.scene.ensemble_axis is not None:
        return sim
    return make_simulation(sim.scene.replace(ensemble_axis=MEMBER_AXIS))


def ensemble_rollout(
    sim: Simulation,
    measure: Callable,
    record_every: int,
    n_records: int,
    system_axis: int | None = None,
    checkpoint: bool = False,
    sync_rebuild: bool = True,
):
    """``rollout(materials, system) -> (systems, records)``, both with a leading ensemble axis.

    ``materials``: a :class:`Material` whose leaves carry a leading axis (B, ...) (see
    :func:`stack`). ``system``: shared by every member (``system_axis=None``) or batched
    (``system_axis=0``). The member function is :func:`dem_jax.rollout.make_rollout`; records
    are (B, n_records, ...). ``sync_rebuild`` (default): the members rebuild their neighbour
    lists together (:func:`batched`); False keeps the per-member predicate (a ``select``: every
    member evaluates the rebuild every step; kept for the benchmark's before/after). Not jitted:
    wrap in ``jax.jit`` (or use :func:`run_batch`).
    """
    sim = batched(sim) if sync_rebuild else sim
    one = make_rollout(sim, measure, record_every, n_records, checkpoint)
    axis = sim.scene.ensemble_axis or MEMBER_AXIS
    return jax.vmap(one, in_axes=(0, system_axis), axis_name=axis)


@functools.lru_cache(maxsize=16)
def _jitted(sim: Simulation, measure: Callable, record_every: int, length: int, sync: bool):
    return jax.jit(
        ensemble_rollout(sim, measure, record_every, length, system_axis=0, sync_rebuild=sync)
    )


def ensemble_mesh(devices=None) -> Mesh:
    """A 1-D mesh named ``"ensemble"`` over ``devices`` (default: all of ``jax.devices()``)."""
    devs = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devs), (AXIS,))


def shard(tree, mesh: Mesh):
    """Place a batched PyTree with its leading axis split over ``mesh``'s ensemble axis.

    One process: ``jax.device_put``. Several processes (``jax.distributed``): every process
    holds the same host values and builds its own shards (``jax.make_array_from_callback``).
    """
    sharding = NamedSharding(mesh, PartitionSpec(AXIS))
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def place(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    return jax.tree_util.tree_map(place, tree)


def to_host(x) -> np.ndarray:
    """A (possibly globally sharded) array as one NumPy array on every process: shards on
    other hosts are gathered first (``multihost_utils.process_allgather``)."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def _grow_batched(sim: Simulation, systems: System, b: int, capacity: int, cell_capacity: int):
    """Every member of a batched system moved onto ``capacity`` slots (one shape for all)."""
    systems = jax.tree_util.tree_map(to_host, systems)
    new_sim, out = None, []
    for i in range(b):
        s_i, m_i = grow(sim, member(systems, i), capacity, cell_capacity)
        new_sim = new_sim or s_i
        out.append(m_i)
    return new_sim, stack(out)


def run_batch(
    sim: Simulation,
    materials: Material,
    system: System,
    n_steps: int,
    record_every: int,
    measure: Callable,
    chunk_records: int | None = None,
    on_overflow: str = "grow",
    max_grow: int = GROWTH.retries,
    shard_over: bool | Mesh = False,
    pad: bool = True,
    system_batched: bool = False,
    progress: bool | None = None,
    sync_rebuild: bool = True,
):
    """Run a batch of B members for ``n_steps`` in jit-compiled chunks (cf. ``rollout.run``).

    materials: batched :class:`Material` (leading B). system: shared (default) or batched
    (``system_batched=True``). ``shard_over``: False (one device), True (all devices, see
    :func:`ensemble_mesh`) or a mesh. Overflow: see the module docstring.

    Returns (systems, records, sim, info): batched final systems and NumPy records (B, T, ...)
    with padding removed, the (possibly grown) simulation, and ``info`` with ``overflows``
    (a list of {"record": first record of the chunk, "members": [indices], "capacity": new})
    and ``padded`` (members added for the device count).
    """
    if n_steps % record_every:
        raise ValueError(f"steps ({n_steps}) must be a multiple of record_every ({record_every})")
    leaves = jax.tree_util.tree_leaves(materials)
    b = int(jnp.shape(leaves[0])[0])
    systems = system if system_batched else broadcast(system, b)
    mesh = ensemble_mesh() if shard_over is True else (shard_over or None)
    n_pad = 0
    if mesh is not None:
        n_dev = mesh.devices.size
        n_pad = (-b) % n_dev
        if n_pad and not pad:
            raise ValueError(
                f"the ensemble has {b} members, not a multiple of the {n_dev} devices it is "
                f"sharded over; use a multiple of {n_dev} or pad=True"
            )
        materials, systems = shard(_pad(materials, n_pad), mesh), shard(_pad(systems, n_pad), mesh)
    n_records = n_steps // record_every
    chunk = min(n_records, chunk_records or max(1, min(n_records, 200)))
    bar = Progress(n_steps, progress)
    out: list = []
    info: dict = {"overflows": [], "padded": n_pad}
    done, grown = 0, 0
    while done < n_records:
        length = min(chunk, n_records - done)
        new_sys, rec = _jitted(sim, measure, record_every, length, sync_rebuild)(materials, systems)
        flags = to_host(new_sys.nbrs.overflow)[:b]
        if flags.any():
            bad = [int(i) for i in np.flatnonzero(flags)]
            nb = jax.tree_util.tree_map(to_host, new_sys.nbrs)
            over = Overflow.of(nb, sim.scene.capacity)
            policy = dataclasses.replace(GROWTH, retries=max_grow)
            new_cap, new_ccap = policy.next(
                over, grown, on_overflow, f"in ensemble member(s) {bad}"
            )
            warnings.warn(
                f"ensemble member(s) {bad} overflowed the neighbour buffer ({over.need()}); "
                f"re-running records {done}..{done + length} of the batch with capacity "
                f"{new_cap}",
                stacklevel=2,
            )
            info["overflows"].append({"record": done, "members": bad, "capacity": new_cap})
            sim, systems = _grow_batched(sim, systems, b + n_pad, new_cap, new_ccap)
            if mesh is not None:
                systems = shard(systems, mesh)
            grown += 1
            continue
        systems, done = new_sys, done + length
        out.append(jax.tree_util.tree_map(lambda x: to_host(x)[:b], rec))
        bar.update(done * record_every)
    records = jax.tree_util.tree_map(lambda *x: np.concatenate(x, axis=1), *out)
    if n_pad:
        systems = jax.tree_util.tree_map(lambda x: x[:b], systems)
    return systems, records, sim, info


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


def _toml(v) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, str):
        return '"' + v.replace('"', '\\"') + '"'
    return repr(v)


def member_configs(raw: dict, sweeps: list[tuple[str, list]]) -> list[dict]:
    """Resolved configs of every member: ``raw`` (an unresolved config dict, overrides already
    applied) with each sweep point set."""
    from dem_jax.config import apply_overrides

    keys = [k for k, _ in sweeps]
    return [
        scenes.resolve_config(
            apply_overrides(raw, [f"{k}={_toml(v)}" for k, v in zip(keys, point, strict=True)])
        )
        for point in sweep_points(sweeps)
    ]


def member_materials(cfgs: list[dict], sim: Simulation, index: Sequence[int] | None = None):
    """The batched material of ``cfgs`` for the (shared) scene of ``sim``: same structure for
    every member, each checked against the scene (parameters, dt stability). ``index``: the
    members' numbers in the ensemble, for the error messages (default 0, 1, ...)."""
    scene = sim.scene
    index = list(range(len(cfgs))) if index is None else list(index)
    mats = []
    for i, cfg in zip(index, cfgs, strict=True):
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


def _lattice_analytic(cfg: dict, material: Material, t) -> dict:
    """/creep/analytic_strain and analytic_compliance of a lattice_creep member (its own
    contact parameters and load history)."""
    from dem_jax import load_history as ld
    from dem_jax.scenes import lattice

    dim, r = cfg["scene"]["dim"], cfg["particles"]["radius"]
    a = 2.0 * r * (1.0 + cfg["lattice"]["gap"])
    n_z = cfg["lattice"]["counts"][-1]
    thick = cfg["particles"]["thickness"] or 2.0 * r
    area_col = a ** (dim - 1) if dim == 3 else a * thick
    history = ld.from_cfg(cfg["load"], can_pull=False)
    return lattice.closed_form(material, n_z, area_col, 2.0 * r * n_z, t, history)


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
    from dem_jax.config import apply_overrides

    cfgs = []
    for r, vals in enumerate(rows):
        sets = [f"{k}={_toml(v)}" for k, v in zip(keys, vals, strict=True)]
        try:
            cfgs.append(scenes.resolve_config(apply_overrides(raw, sets)))
        except ConfigError as e:
            raise ConfigError(f"{where or 'ensemble'} member {r}: {e}") from None
    return cfgs


# --------------------------------------------------------------------------- batches


def same_scene(a, b) -> bool:
    """Two :class:`Scene` objects describe the same compiled program (field by field, arrays
    by value)."""
    import dataclasses

    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if np.shape(x) != np.shape(y) or not np.array_equal(x, y):
                return False
        elif x != y:
            return False
    return True


class Batch:
    """Members that share one compiled program: ``members`` (ensemble indices), ``setups``
    (each member's built scene; members differing only in material share one object)."""

    def __init__(self, members, setups):
        self.members, self.setups = members, setups

    @property
    def shared_system(self) -> bool:
        return all(s is self.setups[0] for s in self.setups)


def plan_batches(cfgs: list[dict], keys: Sequence[str]) -> list[Batch]:
    """Group members into batches that can run as one vmapped program.

    ``keys``: the keys that vary. Members whose non-material values are equal share one built
    scene and initial system. Members that differ in seeds (:data:`SEED_KEYS`) only are built
    each with its own system and share a batch when their scenes are the same
    (:func:`same_scene`; e.g. ``scene.seed`` of ``lattice_bench``: initial velocities); a seed
    that changes the scene (``packing.seed`` of a polydisperse ``creep_test``: radii, plate gap,
    capacity) and any other non-material key (particle count, dt, load) make separate batches.
    """
    other = [k for k in keys if not is_material_key(k)]
    import json

    built: dict = {}
    setups = []
    for cfg in cfgs:
        sig = json.dumps([_value(cfg, k) for k in other])
        if sig not in built:
            built[sig] = scenes.build(cfg)
        setups.append(built[sig])
    batches: list[tuple[str, Batch]] = []
    for i, (cfg, st) in enumerate(zip(cfgs, setups, strict=True)):
        fixed = json.dumps([_value(cfg, k) for k in other if not is_seed_key(k)])
        for sig, bt in batches:
            if sig == fixed and (
                st is bt.setups[0] or same_scene(st.sim.scene, bt.setups[0].sim.scene)
            ):
                bt.members.append(i)
                bt.setups.append(st)
                break
        else:
            batches.append((fixed, Batch([i], [st])))
    return [bt for _, bt in batches]


def check_same_records(plan: list[Batch], cfgs: list[dict], keys: Sequence[str], frames: bool):
    """Refuse, before any run, members whose records cannot share the file's member axis: a
    different number of records (time.dt, time.steps, time.duration or time.record_every
    differ) or, with output.frames, a different particle count. The ConfigError names the
    members and the varied keys that cause it."""
    shapes = {}
    for bt in plan:
        for i, st in zip(bt.members, bt.setups, strict=True):
            shapes[i] = (st.steps // st.record_every, st.sim.scene.n if frames else None)
    first = shapes[min(shapes)]
    odd = sorted(i for i, v in shapes.items() if v != first)
    if not odd:
        return
    j = odd[0]
    rec0, rec_j = first[0], shapes[j][0]
    if rec0 != rec_j:
        varied = [k for k in keys if k.startswith("time.")] or ["time.dt"]
        what = f"{rec0} vs {rec_j} records"
        fix = (
            "give every member the same number of records (time.steps / time.record_every "
            "equal for all), or run them as separate configs"
        )
    else:
        varied = [k for k in keys if not is_material_key(k)]
        what = f"{first[1]} vs {shapes[j][1]} particles in /frames"
        fix = "set output.frames = false, or run them as separate configs"
    vals = ", ".join(
        f"{k} = {_toml(_value(cfgs[0], k))} / {_toml(_value(cfgs[j], k))}" for k in varied
    )
    raise ConfigError(
        f"ensemble members 0 and {j} cannot share the ensemble file's member axis: {what} "
        f"({vals}; members {odd} differ from member 0); {fix}"
    )


def _value(cfg: dict, key: str):
    v = cfg
    for part in key.split("."):
        v = v[part]
    return v


# --------------------------------------------------------------------------- CLI entry point


def add_run_arguments(parser) -> None:
    """``--sweep``, ``--ensemble`` and ``--shard`` for the ``dem-jax run`` parser."""
    parser.add_argument(
        "--sweep",
        action="append",
        default=[],
        metavar="KEY.PATH=V1,V2,...",
        help="run an ensemble over contact parameters or seeds (repeatable: Cartesian "
        "product); one HDF5 with a leading ensemble axis",
    )
    parser.add_argument(
        "--ensemble",
        default=None,
        metavar="FILE.csv",
        help="run an ensemble given as a CSV: a header of config keys, one row per member",
    )
    parser.add_argument(
        "--shard",
        action="store_true",
        help="with --sweep / --ensemble: shard the ensemble axis over all JAX devices",
    )
    parser.add_argument(
        "--distributed",
        action="store_true",
        help="with --sweep / --ensemble: call jax.distributed.initialize() first (several "
        "processes / hosts; settings from JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, "
        "JAX_PROCESS_ID or detected under SLURM / Open MPI); process 0 writes the output",
    )


def _dataset(values: list) -> np.ndarray:
    """Per-member values of one key as an HDF5-able array (numbers, or JSON strings)."""
    import json

    try:
        arr = np.asarray(values)
        if arr.dtype.kind in "biuf":
            return arr
    except ValueError:
        pass
    return np.asarray([json.dumps(v) for v in values], dtype="S")


def write_member_particles(fh, radii: Sequence) -> None:
    """``/particles`` of an ensemble file with frames: ``radius`` (B, P) m, each member's radii
    (a seed can change them), and ``index`` (P,) int64 = 0..P-1 (the XDMF connectivity)."""
    g = fh.create_group("particles")
    g.create_dataset("radius", data=np.stack([np.asarray(r, float) for r in radii]))
    g["radius"].attrs["units"] = "m"
    g.create_dataset("index", data=np.arange(len(radii[0]), dtype=np.int64))


def run_ensemble(
    raw: dict,
    sweep: Sequence[str] = (),
    out: str | None = None,
    shard_over: bool | Mesh = False,
    progress: bool | None = None,
    ensemble_csv: str | None = None,
) -> dict:
    """Run every member of a ``--sweep`` or an ``--ensemble`` CSV, write ``out``.

    raw: the unresolved config dict (``apply_overrides(load_toml(path), --set)``). The members
    run in as few batches as :func:`plan_batches` allows (one for a material / seed sweep).
    HDF5 layout: attributes ``config`` (JSON of member 0), ``ensemble_size``,
    ``ensemble_keys`` (JSON list), ``batches`` (JSON list of member lists), ``wall_seconds``,
    ``capacity_final`` (largest over the batches), ``overflows`` (JSON, member indices of the
    ensemble); ``/sweep/<key>`` the value of each varied key per member (B, ...; lists of
    unequal length and strings as JSON strings) and ``/sweep/member``; ``/frames/<name>``
    (B, records, ...); scene groups such as ``/creep/<name>`` (B, ...); with frames
    ``/particles/radius`` (B, P) and ``/particles/index`` (P,), and one XDMF file per member
    beside the HDF5 (``RUN.member-M.xdmf``, :func:`dem_jax.xdmf.write_members`; paths in
    ``info["xdmf"]``). Members must record the same number of records (and, with frames,
    particles): else a ConfigError before any run (:func:`check_same_records`). With several
    processes (``jax.distributed``) every process runs the same command and only process 0
    writes (records are gathered first).
    Returns {"records", "groups", "sim", "systems", "configs", "points", "seconds", "info"}
    (``sim``/``systems``: of the first batch).
    """
    cache.enable()  # before the first compile: a later process loads it
    import json
    import time

    from dem_jax import xdmf
    from dem_jax.driver import output_measure
    from dem_jax.output import atomic_h5, write_config

    if bool(sweep) == bool(ensemble_csv):
        raise ConfigError("give either --sweep or --ensemble (not both, not neither)")
    if sweep:
        sweeps = parse_sweep(sweep)
        keys = [k for k, _ in sweeps]
        points = [list(p) for p in sweep_points(sweeps)]
        cfgs = configs_from_rows(raw, keys, points, "--sweep")
    else:
        keys, points = read_ensemble_csv(ensemble_csv)
        cfgs = configs_from_rows(raw, keys, points, f"--ensemble {ensemble_csv}")
    b = len(cfgs)
    plan = plan_batches(cfgs, keys)
    check_same_records(plan, cfgs, keys, frames=cfgs[0]["output"]["frames"])
    if len(plan) > 1:
        warnings.warn(
            f"the {b} ensemble members run as {len(plan)} batches "
            f"({[bt.members for bt in plan]}): their scenes differ (a non-material key, or a "
            "seed that changes the packing geometry)",
            stacklevel=2,
        )
    frames = cfgs[0]["output"]["frames"]
    rec_m: list = [None] * b
    info: dict = {"overflows": [], "padded": 0, "batches": [bt.members for bt in plan]}
    first = None
    cap_final = 0
    t0 = time.perf_counter()
    for bt in plan:
        st0 = bt.setups[0]
        mats = member_materials([cfgs[i] for i in bt.members], st0.sim, bt.members)
        system = st0.system if bt.shared_system else stack([s.system for s in bt.setups])
        systems, rec, sim, inf = run_batch(
            st0.sim,
            mats,
            system,
            st0.steps,
            st0.record_every,
            output_measure(st0, frames),
            chunk_records=cfgs[bt.members[0]]["output"]["chunk_records"],
            on_overflow=cfgs[bt.members[0]]["neighbors"]["on_overflow"],
            shard_over=shard_over,
            system_batched=not bt.shared_system,
            progress=progress,
        )
        jax.block_until_ready(systems.pos)
        for o in inf["overflows"]:
            info["overflows"].append({**o, "members": [bt.members[j] for j in o["members"]]})
        info["padded"] += inf["padded"]
        cap_final = max(cap_final, sim.scene.capacity)
        first = first or (sim, systems)
        for j, i in enumerate(bt.members):
            rec_m[i] = (member(rec, j), member(mats, j), bt.setups[j])
    wall = time.perf_counter() - t0
    per_member = []
    for i, (r_i, m_i, st) in enumerate(rec_m):
        g = st.post(r_i)
        if cfgs[i]["scene"]["kind"] == "lattice_creep" and "creep" in g:
            g["creep"].update(_lattice_analytic(cfgs[i], m_i, g["creep"]["time"]))
        per_member.append(g)

    def stack_np(arrays):  # equal shapes: check_same_records ran before the work
        return np.stack([np.asarray(a) for a in arrays])

    rec = {k: stack_np([r[0][k] for r in rec_m]) for k in rec_m[0][0]}
    groups = {
        name: {k: stack_np([pm[name][k] for pm in per_member]) for k in data}
        for name, data in per_member[0].items()
    }
    if out and jax.process_index() == 0:
        with atomic_h5(out) as fh:
            write_config(fh, cfgs[0])
            fh.attrs["ensemble_size"] = b
            fh.attrs["ensemble_keys"] = json.dumps(keys)
            fh.attrs["batches"] = json.dumps(info["batches"])
            fh.attrs["wall_seconds"] = wall
            fh.attrs["capacity_final"] = cap_final
            fh.attrs["overflows"] = json.dumps(info["overflows"])
            sw = fh.create_group("sweep")
            sw.create_dataset("member", data=np.arange(b))
            for j, k in enumerate(keys):
                sw.create_dataset(k, data=_dataset([p[j] for p in points]))
            g = fh.create_group("frames")
            for k, v in rec.items():
                g.create_dataset(k, data=v)
            for name, data in groups.items():
                gg = fh.create_group(name)
                for k, v in data.items():
                    gg.create_dataset(k, data=v)
            if frames:  # what the XDMF files need: the radii (B, P) of each member's scene
                write_member_particles(fh, [r[2].sim.scene.radius for r in rec_m])
        xdmf.remove_stale_members(out, keep=b if frames else 0)
        if frames:
            info["xdmf"] = [str(x) for x in xdmf.write_members(out, b)]
    return {
        "records": rec,
        "groups": groups,
        "sim": first[0],
        "systems": first[1],
        "configs": cfgs,
        "points": [tuple(p) for p in points],
        "seconds": wall,
        "info": info,
    }


def run_from_args(args) -> int:
    """``dem-jax run CONFIG --sweep ... | --ensemble FILE.csv``: run the ensemble, print a JSON
    summary line (process 0 only). ``args``: the ``run`` namespace (config, set, out, sweep,
    ensemble, shard; dtype already applied). ConfigError: message on stderr, exit status 2.
    """
    import json
    import sys
    from pathlib import Path

    from dem_jax.config import apply_overrides, load_toml

    if getattr(args, "distributed", False):
        jax.distributed.initialize()  # before any computation; arguments from the environment
    try:
        raw = apply_overrides(load_toml(args.config), args.set)
        out = args.out or Path(args.config).with_suffix(".h5").name
        res = run_ensemble(
            raw,
            args.sweep,
            out=out,
            shard_over=bool(args.shard),
            ensemble_csv=getattr(args, "ensemble", None),
        )
    except ConfigError as e:
        print(f"dem-jax run: error: {e}", file=sys.stderr)
        return 2
    summary = {
        "config": args.config,
        "out": str(out),
        "ensemble_size": len(res["configs"]),
        "batches": len(res["info"]["batches"]),
        "devices": jax.device_count() if args.shard else 1,
        "processes": jax.process_count(),
        "seconds": res["seconds"],
        "overflows": res["info"]["overflows"],
    }
    if res["info"].get("xdmf"):
        summary["xdmf"] = res["info"]["xdmf"]
    creep = res["groups"].get("creep")
    if creep is not None:
        summary["compliance_final_per_Pa"] = [float(x) for x in creep["compliance"][:, -1]]
    if jax.process_index() == 0:
        print(json.dumps(summary))
    return 0
