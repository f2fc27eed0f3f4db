"""Batch planning of an ensemble: which members share one compiled program (one vmapped
batch), and the check, before any run, that every member's records fit the file's member axis
(the overview: :mod:`dem_jax.ensemble`).

Per-particle radius, mass and inertia are state leaves (``System.particles``), so scenes that
differ only in them (and in the neighbour sizes below) share one program: the batch's scenes
are made equal in those sizes (:func:`merge_scenes`: capacity and cell capacity the largest,
the grid radius the largest, the skin the smallest of the members), each member's system is
moved onto the merged neighbour buffers (history kept), and every member keeps its own
particles in its state."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence

import numpy as np

from dem_jax import scenes
from dem_jax.config import ConfigError, toml_value
from dem_jax.sweeps import is_material_key, is_seed_key

# Scene fields that are state leaves (System.particles): a program depends on their shapes only
PARTICLE_FIELDS = ("radius", "mass", "inertia")
# neighbour sizes a batch makes equal (merge_scenes): the program depends on them, the
# results do not (a larger buffer, grid or an earlier rebuild finds the same contacts)
MERGED_FIELDS = ("capacity", "cell_capacity", "skin", "r_max")


def same_scene(a, b) -> bool:
    """Two :class:`Scene` objects describe the same compiled program: every field equal (arrays
    by value), except the particles' radius, mass and inertia, state leaves that must only have
    the same shape."""
    return _equal(a, b, skip=())


def batchable(a, b) -> bool:
    """Two scenes can run in one batch: :func:`same_scene` up to the neighbour sizes
    :func:`merge_scenes` makes equal."""
    return _equal(a, b, skip=MERGED_FIELDS)


def _equal(a, b, skip) -> bool:
    for f in dataclasses.fields(a):
        if f.name in skip:
            continue
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name in PARTICLE_FIELDS:
            if np.shape(x) != np.shape(y):
                return False
        elif isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if np.shape(x) != np.shape(y) or not np.array_equal(x, y):
                return False
        elif x != y:
            return False
    return True


def merge_scenes(members) -> list:
    """The scenes of one batch (:func:`batchable`) with equal neighbour sizes: capacity and
    cell capacity the largest of the members (None if any leaves it to the allocation), grid
    radius the largest, skin the smallest (a member's rebuild rule stays valid with a smaller
    skin). Each scene keeps its own particles (what ``init`` and the host checks read)."""
    caps = [s.cell_capacity for s in members]
    common = {
        "capacity": max(s.capacity for s in members),
        "cell_capacity": None if None in caps else max(caps),
        "skin": min(s.skin for s in members),
        "r_max": max(s.grid_radius for s in members),
    }
    return [s.replace(**common) for s in members]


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
    each with its own system and share a batch when their scenes are :func:`batchable` (e.g.
    ``scene.seed`` of ``lattice_bench``: initial velocities; packings that differ in radii,
    mass, inertia and neighbour sizes only); the batch's scenes are then merged
    (:func:`merge_scenes`) and every member's system moved onto the common neighbour buffers. A
    seed that changes the scene's box or walls (``packing.seed`` of a polydisperse
    ``creep_test``: the periodic cell and the plate gap follow the packing) and any other
    non-material key (particle count, dt, load) make separate batches.
    """
    other = [k for k in keys if not is_material_key(k)]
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
                st is bt.setups[0] or batchable(st.sim.scene, bt.setups[0].sim.scene)
            ):
                bt.members.append(i)
                bt.setups.append(st)
                break
        else:
            batches.append((fixed, Batch([i], [st])))
    return [_merged(bt) for _, bt in batches]


def _merged(bt: Batch) -> Batch:
    """``bt`` with its members' scenes merged (:func:`merge_scenes`) and their systems moved
    onto one neighbour buffer shape; a batch of one built scene is returned as it is."""
    if bt.shared_system:
        return bt
    from dem_jax.rollout import move_to
    from dem_jax.simulate import make_simulation

    uniq = list({id(s): s for s in bt.setups}.values())
    if all(same_scene(s.sim.scene, uniq[0].sim.scene) for s in uniq):
        return bt
    new = {}
    for st, sc in zip(uniq, merge_scenes([s.sim.scene for s in uniq]), strict=True):
        sim = make_simulation(sc)
        new[id(st)] = st._replace(sim=sim, system=move_to(sim, st.system))
    return Batch(bt.members, [new[id(s)] for s in bt.setups])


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
        f"{k} = {toml_value(_value(cfgs[0], k))} / {toml_value(_value(cfgs[j], k))}" for k in varied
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
