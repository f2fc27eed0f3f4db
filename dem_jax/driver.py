"""Run a configured scene and write its HDF5 file (``dem-jax run``)."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from dem_jax import rollout, scenes
from dem_jax.output import atomic_h5, write_config


def output_measure(setup, frames: bool):
    """The scene's measures plus what every output file records: ``overlap_max`` (m) and, with
    ``frames``, ``positions`` (m) and ``velocities`` (m/s)."""

    def measure(mat, s):
        m = setup.measure(mat, s)
        m["overlap_max"] = jnp.max(s.contacts.delta)
        if frames:
            m["positions"], m["velocities"] = s.pos, s.vel
        return m

    return measure


def run_config(cfg: dict, out: str | None = None, progress: bool | None = None) -> dict:
    """Build the scene of a resolved config, run it, write ``out`` (HDF5) if given.

    HDF5 layout: attributes ``config`` (JSON), ``dem_jax_version``; ``/frames/<name>`` for every
    recorded quantity (leading axis: records), including ``time`` (s), ``positions`` (m) and
    ``velocities`` (m/s) when ``output.frames``; scene groups such as ``/creep`` from the
    scene's ``post``. Returns the scene outputs and the records.
    """
    setup = scenes.build(cfg)
    measure = output_measure(setup, cfg["output"]["frames"])
    t0 = time.perf_counter()
    system, rec, sim = rollout.run(
        setup.sim,
        setup.material,
        setup.system,
        setup.steps,
        setup.record_every,
        measure,
        chunk_records=cfg["output"]["chunk_records"],
        on_overflow=cfg["neighbors"]["on_overflow"],
        progress=progress,
    )
    jax.block_until_ready(system.pos)
    wall = time.perf_counter() - t0
    groups = setup.post(rec)
    if out:
        with atomic_h5(out) as fh:
            write_config(fh, cfg)
            fh.attrs["wall_seconds"] = wall
            fh.attrs["capacity_final"] = sim.scene.capacity
            g = fh.create_group("frames")
            for k, v in rec.items():
                g.create_dataset(k, data=np.asarray(v))
            for name, data in groups.items():
                gg = fh.create_group(name)
                for k, v in data.items():
                    gg.create_dataset(k, data=np.asarray(v))
    return {"records": rec, "groups": groups, "system": system, "sim": sim, "seconds": wall}
