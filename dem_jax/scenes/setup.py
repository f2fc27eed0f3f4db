"""What a scene builder hands the driver."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

from dem_jax.simulate import Material, Simulation, System


class Setup(NamedTuple):
    """A ready-to-run scene.

    sim, material, system: the pure step, parameters, initial state.
    steps, record_every: run length and record interval.
    measure: ``measure(material, system) -> dict`` recorded every ``record_every`` steps.
    post: ``post(records) -> {hdf5 group: {dataset: array}}``: derived outputs (e.g. /creep).
    cfg: the resolved config.
    compliance: ``compliance(records) -> (n_records,)`` creep compliance (1/Pa), traceable by
      JAX (creep scenes; what :mod:`fitting.dem` differentiates). None for other scenes.
    """

    sim: Simulation
    material: Material
    system: System
    steps: int
    record_every: int
    measure: Callable
    post: Callable
    cfg: dict
    compliance: Callable | None = None

    def run(self, out=None) -> dict:
        """Run the scene as ``dem-jax run`` does (chunked, neighbour overflow recovery) and
        write ``out`` (HDF5) if given. Returns ``{"records": /frames datasets, "groups": derived
        groups such as "creep", "seconds": wall time, ...}``
        (:func:`dem_jax.driver.run_config`)."""
        from dem_jax.driver import run_config

        return run_config(self.cfg, out=out, setup=self)

    def curve(self, material: Material | None = None, checkpoint: bool = False):
        """Creep compliance (1/Pa) at every record, shape ``(steps // record_every,)``, at the
        times (k + 1) record_every dt; a pure function of ``material`` (default: the config's),
        differentiable by ``jax.grad`` / ``jax.jacfwd``. One ``lax.scan`` over the whole run
        (fixed neighbour capacity; ``checkpoint``: remat every record block in reverse mode).
        Creep scenes only (``compliance`` set)."""
        from dem_jax.rollout import make_rollout

        if self.compliance is None:
            kind = self.cfg["scene"]["kind"]
            raise ValueError(f"scene kind {kind!r} records no creep compliance")
        n_rec = self.steps // self.record_every
        roll = make_rollout(self.sim, self.measure, self.record_every, n_rec, checkpoint)
        _, rec = roll(self.material if material is None else material, self.system)
        return self.compliance(rec)
