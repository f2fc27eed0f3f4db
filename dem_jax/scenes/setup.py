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
