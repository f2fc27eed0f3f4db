"""Run a configured scene and write its HDF5 file (``dem-jax run``), with the XDMF file beside it
when frames are recorded (layout: docs/output.md)."""

from __future__ import annotations

import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dem_jax import cache, rollout, scenes
from dem_jax import walls as wl
from dem_jax.output import atomic_h5, write_config, write_particles, write_walls
from dem_jax.simulate import positions

WALL_KEYS = ("_wall_origin", "_wall_angle")  # records the driver moves to /walls


def output_measure(setup, frames: bool):
    """The scene's measures plus what every output file records: ``overlap_max`` (m) and, with
    ``frames``, ``positions`` (m; ``pos + pos_lo`` in a compensated scene, rounded to the working
    dtype) and ``velocities`` (m/s)."""

    def measure(mat, s):
        m = setup.measure(mat, s)
        m["overlap_max"] = jnp.max(s.contacts.delta)
        if frames:
            m["positions"], m["velocities"] = positions(s), s.vel
        return m

    return measure


def with_wall_state(measure):
    """``measure`` plus the walls' state per record: ``_wall_origin`` (W, dim) m and, with
    curved walls, ``_wall_angle`` (W,) rad (taken out of the records by :func:`wall_records`)."""

    def m(mat, s):
        out = measure(mat, s)
        out["_wall_origin"] = wl.origins(s.walls)
        if s.walls.angle is not None:
            out["_wall_angle"] = s.walls.angle
        return out

    return m


def wall_records(walls: tuple, rec: dict) -> dict | None:
    """Pop the wall keys of :func:`with_wall_state` from ``rec``; return the records
    :func:`dem_jax.output.write_walls` takes, pin ends placed by :func:`walls.pin_segment`."""
    if WALL_KEYS[0] not in rec:
        return None
    origin = np.asarray(rec.pop(WALL_KEYS[0]))
    angle = rec.pop(WALL_KEYS[1], None)
    out = {"origin": origin, "angle": None if angle is None else np.asarray(angle), "a": {}}
    out["b"] = {}
    for i, w in enumerate(walls):
        if isinstance(w, wl.Pin):

            def ends(o, ang, w=w, i=i):
                return wl.pin_segment(w, wl.WallState(o, o, ang), i)

            a, b = jax.vmap(ends)(jnp.asarray(origin), jnp.asarray(angle))
            out["a"][i], out["b"][i] = np.asarray(a), np.asarray(b)
    return out


def run_config(cfg: dict, out: str | None = None, progress: bool | None = None, setup=None) -> dict:
    """Build the scene of a resolved config (or take ``setup``, its build), run it, write ``out``
    (HDF5) if given.

    HDF5 layout (docs/output.md): attributes ``config`` (JSON), ``dem_jax_version``,
    ``wall_seconds``, ``capacity_final``; ``/frames/<name>`` for every recorded quantity
    (leading axis: records), including ``time`` (s), ``positions`` (m) and ``velocities`` (m/s)
    when ``output.frames``; ``/particles/radius`` (P,) m; with frames and walls ``/walls/<i>``
    (geometry per record, :func:`dem_jax.output.write_walls`); scene groups such as ``/creep``
    from the scene's ``post``. With frames, ``OUT.xdmf`` (same stem) is written beside it for
    ParaView (:mod:`dem_jax.xdmf`); without, a stale ``OUT.xdmf`` of an earlier dem-jax run is
    removed. Returns the scene
    outputs, the records and ``xdmf`` (the XDMF path written, or None).
    """
    cache.enable()  # before the first compile: a later process loads it
    setup = scenes.build(cfg) if setup is None else setup
    frames = cfg["output"]["frames"]
    walls = setup.sim.scene.walls
    measure = output_measure(setup, frames)
    if frames and walls:
        measure = with_wall_state(measure)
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
    wall_rec = wall_records(walls, rec)
    groups = setup.post(rec)
    side = None
    if out:
        with atomic_h5(out) as fh:
            write_config(fh, cfg)
            fh.attrs["wall_seconds"] = wall
            fh.attrs["capacity_final"] = sim.scene.capacity
            g = fh.create_group("frames")
            for k, v in rec.items():
                g.create_dataset(k, data=np.asarray(v))
            for k, units in (("time", "s"), ("positions", "m"), ("velocities", "m/s")):
                if k in g:
                    g[k].attrs["units"] = units
            write_particles(fh, sim.scene)
            if wall_rec is not None:
                write_walls(fh, walls, wall_rec)
            for name, data in groups.items():
                gg = fh.create_group(name)
                for k, v in data.items():
                    gg.create_dataset(k, data=np.asarray(v))
        from dem_jax import xdmf

        side = Path(out).with_suffix(".xdmf")
        if frames:
            xdmf.write_xdmf(out, side)
        else:
            xdmf.remove_stale(side)
            side = None
    return {
        "records": rec,
        "groups": groups,
        "system": system,
        "sim": sim,
        "seconds": wall,
        "xdmf": side,
    }
