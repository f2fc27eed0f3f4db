"""HDF5 output written atomically: a temporary file in the same folder, renamed at the end."""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

import h5py

from dem_jax import __version__


@contextlib.contextmanager
def atomic_h5(path: str | Path):
    """Open ``path`` for writing as ``PATH.tmp-PID``; ``os.replace`` it onto ``path`` on success.

    An exception (or an interrupt) inside the block removes the temporary file, so no
    half-written file ever stands under the final name.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    try:
        with h5py.File(tmp, "w") as fh:
            fh.attrs["dem_jax_version"] = __version__
            yield fh
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_config(fh: h5py.File, cfg: dict) -> None:
    """Store the resolved config as a JSON attribute ``config``."""
    fh.attrs["config"] = json.dumps(cfg, sort_keys=True)
