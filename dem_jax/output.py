"""Run output written atomically (a temporary file in the same folder, renamed at the end), the
check of an output path before any work (:func:`check_output_path`), and the static parts of a
run's HDF5 layout: particles and walls (full layout: docs/output.md)."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import re
import sys
import tempfile
from pathlib import Path

import h5py
import numpy as np

from dem_jax import __version__


class Interrupted(BaseException):
    """SIGINT / SIGTERM arrived (raised by the handlers of :func:`dem_jax_cli.main.main`). A
    BaseException, like KeyboardInterrupt, so that ``except Exception`` does not catch it."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


# Process-wide state the CLI's signal handling reads (dem_jax_cli.interrupts): the signal
# received (a handler's exception can be swallowed when it fires inside a finalizer, e.g. h5py's
# WeakValueDictionary callbacks, so atomic_path checks this flag before it renames), the
# temporary files open now (removed by the CLI's exit path when the main thread is stuck in C++),
# the output path the command checked and the paths renamed into place.
STATE: dict = {"signal": None, "temps": set(), "out": None, "written": []}


def raise_if_interrupted() -> None:
    """Raise :class:`Interrupted` if a signal arrived (its exception may have been swallowed)."""
    if STATE["signal"] is not None:
        raise Interrupted(STATE["signal"])


@contextlib.contextmanager
def atomic_path(path: str | Path, suffix: str = ""):
    """Yield a temporary path ``PATH.tmp-PID[suffix]`` beside ``path``; ``os.replace`` it onto
    ``path`` when the block ends without an exception (and no signal arrived), remove it
    otherwise.

    ``suffix`` lets writers that pick a format by extension (matplotlib: ``".png"``) see one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}{suffix}")
    STATE["temps"].add(tmp)
    try:
        yield tmp
        raise_if_interrupted()
        os.replace(tmp, path)
        STATE["written"].append(path)
    finally:
        STATE["temps"].discard(tmp)
        if tmp.exists():
            tmp.unlink()


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, another user's
        return True
    return True


def remove_stale_temps(path: str | Path) -> list[Path]:
    """Remove ``PATH.tmp-PID[.ext]`` files beside ``path`` whose process ``PID`` is no longer
    running on this machine (left by a SIGKILL or a crash during a write); one line on stderr
    per file removed. Returns the removed paths."""
    path = Path(path)
    pattern = re.compile(re.escape(path.name) + r"\.tmp-(\d+)(\.[^.]+)?")
    removed = []
    try:
        entries = list(path.parent.iterdir())
    except OSError:
        return removed
    for f in entries:
        m = pattern.fullmatch(f.name)
        if m is None or _pid_alive(int(m.group(1))) or not f.is_file():
            continue
        try:
            f.unlink()
        except OSError:
            continue
        removed.append(f)
        print(
            f"dem-jax: note: removed {f}, a temporary file left by process {m.group(1)} "
            "(no longer running)",
            file=sys.stderr,
        )
    return removed


def check_output_path(path: str | Path, key: str = "--out", folder: bool = False) -> Path:
    """Check, before any work, that ``path`` (a file; ``folder=True``: a folder) can be written:
    not an existing folder (file) itself, its nearest existing ancestor a folder in which a file
    can be created (missing folders below it are created at the write). Raises ConfigError
    naming ``key`` and the path. Then removes stale temporary files of ``path``
    (:func:`remove_stale_temps`) and records it for the CLI's interrupt message."""
    from dem_jax.config import ConfigError

    p = Path(path).expanduser()
    where = f"{key} {str(path)!r}"
    if folder and p.exists() and not p.is_dir():
        raise ConfigError(f"{where} is an existing file, not a folder; give a folder path")
    if not folder and p.is_dir():
        raise ConfigError(
            f"{where} is an existing folder; give a file path (e.g. {str(p / 'run.h5')!r})"
        )
    anc = p if folder else p.parent
    anc = anc.absolute()
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise ConfigError(f"{where}: {str(anc)!r} is a file, not a folder; choose another path")
    try:  # a real file: permission bits do not bind root, and /proc refuses regular files
        fd, probe = tempfile.mkstemp(prefix=f".{p.name}.probe-", dir=anc)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise ConfigError(
            f"{where}: cannot create a file in {str(anc)!r} ({e.strerror}); choose a writable "
            "folder"
        ) from None
    if not folder:
        remove_stale_temps(p)
    STATE["out"] = p
    return p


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


def json_safe(obj):
    """``obj`` (nested lists/dicts/tuples of numbers) with every non-finite float as None: JSON
    has no NaN or Infinity, and a consumer must see "undefined", not a number."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
