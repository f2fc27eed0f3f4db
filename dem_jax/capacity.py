"""Neighbour-buffer overflow: the one growth policy and the one exception of every driver.

The neighbour list has two fixed-size buffers (:mod:`dem_jax.neighbors`): ``capacity`` partner
slots per particle (``neighbors.capacity``) and, for the cell search, ``cell_capacity`` slots
per cell strip (``neighbors.cell_capacity``). A build that meets more sets the sticky
``overflow`` flag; the host drivers (``rollout.run``, ``ensemble.run_batch``, the packing's
compression, ``bench.run_bench``, and ``scenes.common.init_system`` at allocation) read it, and
either grow the buffers by :class:`Growth` and repeat the work from a state that fitted, or
raise :class:`CapacityError` naming the key to set.

The rule (:meth:`Growth.sizes`): new size = max(factor x old, observed maximum + margin), the
slots always (their observed maximum is only a lower bound once a strip overflowed), the strip
slots when a strip overflowed. At allocation the counts are exact and the old size is kept as
the floor instead of multiplied: the stable-step bound (:func:`dem_jax.simulate.stable_dt`)
counts the slots, so allocation takes no more than the data need.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from dem_jax.config import ConfigError

__all__ = ["CapacityError", "Growth", "Overflow", "GROWTH"]


class CapacityError(ConfigError, RuntimeError):
    """The neighbour buffers overflowed and were not grown (``neighbors.on_overflow = 'error'``
    or the retries spent). The message names the key to raise; ``overflow`` is the
    :class:`Overflow` met. A :class:`dem_jax.config.ConfigError` (the fix is a config value) and
    a ``RuntimeError`` (what it was before the policy had one home)."""

    def __init__(self, message: str, overflow: Overflow | None = None):
        super().__init__(message)
        self.overflow = overflow


class Overflow(NamedTuple):
    """What a build met (host ints): ``count`` the largest partner count (a lower bound when a
    strip overflowed), ``capacity`` the slots it had; ``cell_count`` the largest strip
    occupancy, ``cell_capacity`` its slots (both 0 for all_pairs); ``cells``: a strip
    overflowed."""

    count: int
    capacity: int
    cell_count: int
    cell_capacity: int

    @property
    def cells(self) -> bool:
        return self.cell_count > self.cell_capacity

    @classmethod
    def of(cls, nbrs, capacity: int) -> Overflow:
        """From a (possibly batched: maxima over the members) :class:`NeighborList` built with
        ``capacity`` slots."""
        return cls(
            int(np.max(np.asarray(nbrs.max_count))),
            int(capacity),
            int(np.max(np.asarray(nbrs.max_cell_count))),
            int(nbrs.cell_capacity),
        )

    def need(self) -> str:
        """Which key to raise and to what, for a message."""
        if self.cells:
            return (
                f"a cell strip holds {self.cell_count} particles, more than its "
                f"neighbors.cell_capacity = {self.cell_capacity} slots; raise "
                f"neighbors.cell_capacity to at least {self.cell_count} (0: sized from the data)"
            )
        return (
            f"a particle has {self.count} neighbour candidates, more than neighbors.capacity = "
            f"{self.capacity}; raise neighbors.capacity to at least {self.count}"
        )


@dataclass(frozen=True)
class Growth:
    """The growth policy (module docstring): ``factor`` x the old size at least, the observed
    maximum + ``margin`` at least, ``retries`` growths per driver call before giving up."""

    factor: float = 2.0
    margin: int = 2
    retries: int = 6

    def sizes(self, over: Overflow, exact: bool = False) -> tuple[int, int | None]:
        """New ``(capacity, cell_capacity)`` after ``over``; cell_capacity None: unchanged.
        ``exact``: the counts are exact (at allocation), the old size is the floor."""

        def new(old: int, seen: int) -> int:
            floor = old if exact else int(math.ceil(self.factor * old))
            return max(floor, seen + self.margin)

        cap = new(over.capacity, over.count)
        ccap = new(over.cell_capacity, over.cell_count) if over.cells else None
        return cap, ccap

    def next(
        self,
        over: Overflow,
        grown: int,
        on_overflow: str = "grow",
        where: str = "",
        exact: bool = False,
    ) -> tuple[int, int | None]:
        """The sizes to retry with after the ``grown``-th growth met ``over``, or raise
        :class:`CapacityError` (``on_overflow`` not ``"grow"``, or ``retries`` spent).
        ``where``: what overflowed, for the message (e.g. ``"in ensemble member(s) [0]"``)."""
        if on_overflow == "grow" and grown < self.retries:
            return self.sizes(over, exact)
        head = f"neighbour buffer overflow{' ' + where if where else ''}: {over.need()}"
        if on_overflow == "grow":
            tail = f" (still overflowing after {grown} growths)"
        else:
            tail = ", or set neighbors.on_overflow = 'grow' (the default)"
        raise CapacityError(head + tail, over)


GROWTH = Growth()  # the policy of every driver
