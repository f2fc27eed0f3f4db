"""Rollouts: ``lax.scan`` over steps with records every k steps, and the host driver that runs
them in chunks (bounded memory, progress, neighbour-capacity overflow recovery)."""

from __future__ import annotations

import dataclasses
import functools
import sys
import time
from collections.abc import Callable

import jax
import numpy as np

from dem_jax import quasistatic, reorder
from dem_jax.capacity import (
    GROWTH,
    CapacityError,  # noqa: F401  (public here: rollout.CapacityError)
    Overflow,
)
from dem_jax.simulate import Material, Simulation, System, make_simulation, prepare, remap_contacts


def make_rollout(
    sim: Simulation,
    measure: Callable,
    record_every: int,
    n_records: int,
    checkpoint: bool = False,
):
    """``rollout(material, system) -> (system, records)``: n_records * record_every steps.

    measure(material, system) -> PyTree of arrays, evaluated after every ``record_every`` steps;
    records stack them on a leading axis (n_records, ...). With ``checkpoint`` each block of
    ``record_every`` steps is rematerialised in the backward pass (``jax.checkpoint``): reverse-
    mode memory then holds one system per record plus one block, instead of one per step. Each
    step of a block is checkpointed too (nested remat): the block's backward recomputes one step
    at a time from the systems of the block, so only one step's residuals are live. One more
    forward step per step, but cheaper than re-reading a block's stored residuals, which fall out
    of cache (measured: benchmarks/results/gradient_bench_lattice.md).

    A scene that ``reorder``s is renumbered in cell order at the start of every block
    (:mod:`dem_jax.reorder`); ``measure`` reads, and the rollout returns, systems in user order
    (:func:`dem_jax.reorder.in_user_order`), so records, final states and gradients carry the
    particles' own ids.
    """
    scene = sim.scene
    view = reorder.in_user_order if scene.reorder else (lambda s: s)

    def rollout(material: Material, system: System):
        prep = prepare(scene, material)

        def steps(s, p):
            def inner(c, _):
                return sim.step(p, c), None

            inner = jax.checkpoint(inner) if checkpoint else inner
            return jax.lax.scan(inner, s, None, length=record_every)[0]

        def block(s, _):
            p = prep
            if scene.reorder:
                s = reorder.in_cell_order(scene, s)
                p = reorder.prepared_in_storage_order(scene, prep, s.order)
            s = steps(s, p)
            return s, measure(material, view(s))

        body = jax.checkpoint(block) if checkpoint else block
        final, records = jax.lax.scan(body, system, None, length=n_records)
        return view(final), records

    return rollout


def grow(
    sim: Simulation, system: System, capacity: int, cell_capacity: int | None = None
) -> tuple[Simulation, System]:
    """A simulation with ``capacity`` slots (and ``cell_capacity`` strip slots, if given) and
    the system moved onto it, history kept."""
    scene = sim.scene.replace(capacity=capacity)
    if cell_capacity is not None:
        scene = scene.replace(cell_capacity=cell_capacity)
    new_sim = make_simulation(scene)
    return new_sim, move_to(new_sim, system)


def move_to(sim: Simulation, system: System) -> System:
    """``system`` moved onto the neighbour buffers of ``sim`` (a fresh allocation at its
    positions), every contact's history carried to the slot of its partner."""
    nbrs = sim.neighbor_fns.allocate(system.pos, system.particles.radius, previous=system.nbrs)
    cs = remap_contacts(system.nbrs.idx, nbrs.idx, system.contacts, sim.scene.n)
    return system._replace(nbrs=nbrs, contacts=cs)


@functools.lru_cache(maxsize=16)
def _jitted(sim: Simulation, measure: Callable, record_every: int, length: int):
    """One compiled rollout per (simulation, measure, record interval, chunk length), kept
    across calls of :func:`run` (a fit that reruns a scene compiles once)."""
    return jax.jit(make_rollout(sim, measure, record_every, length))


class Progress:
    """steps, steps/s and ETA on stderr when it is a terminal; silent otherwise."""

    def __init__(self, total: int, enabled: bool | None = None):
        self.total, self.t0 = total, time.perf_counter()
        self.enabled = sys.stderr.isatty() if enabled is None else enabled

    def update(self, done: int):
        if not self.enabled:
            return
        el = time.perf_counter() - self.t0
        rate = done / el if el > 0 else 0.0
        eta = (self.total - done) / rate if rate > 0 else float("nan")
        frac = done / self.total
        bar = "#" * int(30 * frac)
        sys.stderr.write(
            f"\r[{bar:<30}] {done}/{self.total} steps  {rate:,.0f} steps/s  ETA {eta:,.0f} s "
        )
        sys.stderr.flush()
        if done >= self.total:
            sys.stderr.write("\n")


def run(
    sim: Simulation,
    material: Material,
    system: System,
    n_steps: int,
    record_every: int,
    measure: Callable,
    chunk_records: int | None = None,
    on_overflow: str = "grow",
    progress: bool | None = None,
    max_grow: int = GROWTH.retries,
):
    """Run ``n_steps`` in jit-compiled chunks of ``chunk_records`` records.

    After each chunk the host checks the neighbour overflow flag. ``on_overflow="grow"`` grows
    the buffers by the drivers' policy (:mod:`dem_jax.capacity`: double, or the largest count
    seen + 2), moves the chunk's starting state onto them (:func:`grow`, history kept) and
    repeats the chunk, at most ``max_grow`` times; ``"error"`` raises
    :class:`~dem_jax.capacity.CapacityError` naming the config key to raise. Returns (final
    system, records as NumPy arrays, simulation — a new one if the capacity grew).
    """
    if n_steps % record_every:
        raise ValueError(f"steps ({n_steps}) must be a multiple of record_every ({record_every})")
    n_records = n_steps // record_every
    chunk = min(n_records, chunk_records or max(1, min(n_records, 200)))
    bar = Progress(n_steps, progress)
    out: list = []
    done, grown = 0, 0
    while done < n_records:
        length = min(chunk, n_records - done)
        new_system, rec = _jitted(sim, measure, record_every, length)(material, system)
        if bool(new_system.nbrs.overflow):
            over = Overflow.of(new_system.nbrs, sim.scene.capacity)
            sizes = dataclasses.replace(GROWTH, retries=max_grow).next(over, grown, on_overflow)
            sim, system = grow(sim, system, *sizes)
            grown += 1
            continue
        quasistatic.check(new_system)  # a failed quasi-static step stops the run
        system, done = new_system, done + length
        out.append(jax.tree_util.tree_map(np.asarray, rec))
        bar.update(done * record_every)
    records = jax.tree_util.tree_map(lambda *x: np.concatenate(x, axis=0), *out)
    return system, records, sim
