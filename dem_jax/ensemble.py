"""Ensembles: B simulations that differ in contact parameters or seeds, run as one vmapped program.

The scene (:class:`dem_jax.simulate.Scene`: shapes, capacity, dt, features) is static and
shared within a batch; the members differ in their :class:`dem_jax.simulate.Material`, whose
array leaves get a leading ensemble axis (B, ...), and (seed ensembles) in their initial
:class:`dem_jax.simulate.System` (positions, velocities and the particles' radius, mass and
inertia, ``System.particles``). :func:`ensemble_rollout` is ``jax.vmap`` of
:func:`dem_jax.rollout.make_rollout` over that axis; :func:`run_batch` is the host driver (jit-
compiled chunks, overflow growth, optional sharding); :func:`run_ensemble` is the
``dem-jax run CONFIG --sweep key=v1,v2,... | --ensemble FILE.csv`` entry point (one HDF5 with a
leading ensemble axis). User guide: ``docs/ensembles.md``.

The pieces live in their own modules and are importable from here: :mod:`dem_jax.batching`
(PyTree batching, the vmapped rollout, sharding), :mod:`dem_jax.sweeps` (``--sweep`` and CSV
members, their configs and batched material), :mod:`dem_jax.batch_plan` (which members share
a program); this module is the driver. The command line: :mod:`dem_jax_cli.commands`.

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
batch when the scenes are equal up to the particles' radius, mass and inertia (state leaves,
``System.particles``) and the neighbour sizes, which the batch makes equal
(:func:`dem_jax.batch_plan.merge_scenes`); anything else runs as a separate batch. Every
member of a batch must have the same material structure (number of Kelvin units, friction
present in all or none) and pass its own scene's dt stability check.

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
import warnings
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from dem_jax import cache, scenes
from dem_jax.batch_plan import Batch, check_same_records, plan_batches, same_scene
from dem_jax.batching import (
    AXIS,
    MEMBER_AXIS,
    batched,
    broadcast,
    ensemble_mesh,
    ensemble_rollout,
    member,
    shard,
    stack,
    to_host,
)
from dem_jax.capacity import GROWTH, Overflow
from dem_jax.config import ConfigError
from dem_jax.rollout import Progress, grow
from dem_jax.simulate import Material, Simulation, System
from dem_jax.sweeps import (
    MATERIAL_KEYS,
    MATERIAL_PREFIXES,
    SEED_KEYS,
    configs_from_rows,
    is_material_key,
    is_seed_key,
    member_configs,
    member_materials,
    parse_sweep,
    read_ensemble_csv,
    sweep_points,
)

__all__ = [  # the ensemble API in one namespace (its homes: batching, sweeps, batch_plan)
    "AXIS",
    "MATERIAL_KEYS",
    "MATERIAL_PREFIXES",
    "MEMBER_AXIS",
    "SEED_KEYS",
    "Batch",
    "batched",
    "broadcast",
    "check_same_records",
    "configs_from_rows",
    "ensemble_mesh",
    "ensemble_rollout",
    "is_material_key",
    "is_seed_key",
    "member",
    "member_configs",
    "member_materials",
    "parse_sweep",
    "plan_batches",
    "read_ensemble_csv",
    "run_batch",
    "run_ensemble",
    "same_scene",
    "shard",
    "stack",
    "sweep_points",
    "to_host",
    "write_member_particles",
]


# --------------------------------------------------------------------------- the driver


def _pad(tree, n: int):
    """Append ``n`` copies of member 0."""
    if n == 0:
        return tree
    return jax.tree_util.tree_map(
        lambda x: jnp.concatenate([x, jnp.broadcast_to(x[:1], (n,) + x.shape[1:])]), tree
    )


@functools.lru_cache(maxsize=16)
def _jitted(sim: Simulation, measure: Callable, record_every: int, length: int, sync: bool):
    return jax.jit(
        ensemble_rollout(sim, measure, record_every, length, system_axis=0, sync_rebuild=sync)
    )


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


# --------------------------------------------------------------------------- the ensemble file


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
        mats = member_materials(
            [cfgs[i] for i in bt.members],
            st0.sim,
            bt.members,
            [s.sim.scene for s in bt.setups],
        )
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
        per_member.append(scenes.member_groups(cfgs[i], m_i, st.post(r_i)))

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
