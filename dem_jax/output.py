"""Run output written atomically (a temporary file in the same folder, renamed at the end), and
the static parts of a run's HDF5 layout: particles and walls (full layout: docs/output.md)."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
from pathlib import Path

import h5py
import numpy as np

from dem_jax import __version__


@contextlib.contextmanager
def atomic_path(path: str | Path, suffix: str = ""):
    """Yield a temporary path ``PATH.tmp-PID[suffix]`` beside ``path``; ``os.replace`` it onto
    ``path`` when the block ends without an exception, remove it otherwise.

    ``suffix`` lets writers that pick a format by extension (matplotlib: ``".png"``) see one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}{suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


@contextlib.contextmanager
def atomic_h5(path: str | Path):
    """Open ``path`` for writing as ``PATH.tmp-PID``; ``os.replace`` it onto ``path`` on success.

    An exception (or an interrupt) inside the block removes the temporary file, so no
    half-written file ever stands under the final name.
    """
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as fh:
            fh.attrs["dem_jax_version"] = __version__
            yield fh


def write_config(fh: h5py.File, cfg: dict) -> None:
    """Store the resolved config as a JSON attribute ``config``."""
    fh.attrs["config"] = json.dumps(cfg, sort_keys=True)


def write_particles(fh: h5py.File, scene) -> None:
    """``/particles``: datasets ``radius`` (P,) m and ``index`` (P,) int64 = 0..P-1 (the
    particle ids: the XDMF connectivity); attributes ``dim``, ``box`` (dim,) m (the periodic
    cell / neighbour grid extent) and ``periodic`` (dim,) bool."""
    g = fh.create_group("particles")
    g.create_dataset("radius", data=np.asarray(scene.radius, float))
    g["radius"].attrs["units"] = "m"
    g.create_dataset("index", data=np.arange(len(scene.radius), dtype=np.int64))
    g.attrs["dim"] = int(scene.dim)
    g.attrs["box"] = np.asarray(scene.box, float)
    g.attrs["periodic"] = np.asarray(scene.periodic, bool)


WALL_KINDS = {"PlaneWall": "plane", "Cylinder": "cylinder", "Pin": "pin"}


def wall_static(wall) -> tuple[str, dict]:
    """(kind, attributes) of one wall: its class's HDF5 name ("plane", "cylinder", "pin"; other
    classes: the class name in lower case) and its numeric/boolean dataclass fields."""
    kind = WALL_KINDS.get(type(wall).__name__, type(wall).__name__.lower())
    attrs = {}
    for f in dataclasses.fields(wall):
        v = getattr(wall, f.name)
        if v is None or (isinstance(v, tuple) and len(v) == 0):
            continue
        arr = np.asarray(v)
        if arr.dtype.kind in "biuf":
            attrs[f.name] = arr
    return kind, attrs


def write_walls(fh: h5py.File, walls: tuple, records: dict) -> None:
    """``/walls/<i>`` for wall i of the scene (i = 0, 1, ...; sort by ``int(name)``).

    Attributes: ``kind`` ("plane" | "cylinder" | "pin" | other class name), ``index`` and the
    wall's static fields (``normal``, ``radius``, ``inside``, ``omega``, ...: see
    :mod:`dem_jax.walls`, SI units) as at t = 0. Datasets per record (leading axis R, the
    records of ``/frames/time``): ``origin`` (R, dim) m (a curved wall's axis point), and for
    curved walls ``angle`` (R,) rad turned since t = 0; pins also ``a``, ``b`` (R, dim) m, the
    ends of the pin's segment at that record (``b = a`` for a disc or sphere).

    records: ``{"origin": (R, W, dim), "angle": (R, W) or absent, "a"/"b": {i: (R, dim)}}``.
    """
    g = fh.create_group("walls")
    g.attrs["count"] = len(walls)
    for i, wall in enumerate(walls):
        kind, attrs = wall_static(wall)
        w = g.create_group(str(i))
        w.attrs["kind"] = kind
        w.attrs["index"] = i
        for k, v in attrs.items():
            w.attrs[k] = v
        w.create_dataset("origin", data=np.asarray(records["origin"])[:, i])
        if kind != "plane" and records.get("angle") is not None:
            w.create_dataset("angle", data=np.asarray(records["angle"])[:, i])
        for end in ("a", "b"):
            if i in records.get(end, {}):
                w.create_dataset(end, data=np.asarray(records[end][i]))
