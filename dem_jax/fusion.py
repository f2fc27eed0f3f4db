"""A workaround for XLA:CPU's fusion: keep a shared intermediate in memory.

XLA:CPU fuses a cheap producer chain (the cell coordinates of the positions, the contact
normals and overlaps) into every consumer that reads it, and so recomputes it there, up to once
per candidate or slot. ``lax.optimization_barrier`` does not prevent that: XLA:CPU removes it
before fusion. A one-element scatter of an array into itself does: its operand must exist as a
buffer, so every consumer reads the stored value. The measured effect on the engine's step is
in benchmarks/results/engine_profile.md.
"""

from __future__ import annotations

import jax


def materialize(*xs: jax.Array):
    """``xs`` unchanged in value, each stored once in memory (a no-op scatter per array).

    Returns the single array for one argument, else a tuple. Differentiable (the scatter's
    derivative is the identity on the tangent) and free of effect on results, bit for bit.
    """
    out = []
    for x in xs:
        first = (0,) * x.ndim
        out.append(x.at[first].set(x[first], mode="promise_in_bounds"))
    return tuple(out) if len(out) > 1 else out[0]
