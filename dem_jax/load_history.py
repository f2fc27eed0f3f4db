"""Load histories of the stress-controlled platen: one pure function of time for every integrator.

A :class:`LoadHistory` is a list of knots (t_k, s_k) (s, Pa), t_k strictly increasing, the
stress held at s_0 before the first knot and at the last value after the last knot. Between
knots the stress is linear (``load.history``, the general form) or follows the smoothstep
3x^2 - 2x^3 of :func:`ramp_factor` (``smooth``: the shorthands below; ``load.smooth``):

* ``load.history = [[t0, s0], [t1, s1], ...]``: piecewise linear;
* ``load.stress`` + ``load.ramp``: a smoothstep from 0 at t = 0 to ``stress`` at ``ramp``
  (``ramp = 0``: ``stress`` from t = 0);
* plus ``load.unload_at = t1``: creep then recovery, the same smoothstep down from t1 to
  t1 + ramp.

:func:`stress_at` evaluates a history at t (jnp, traceable, any float dtype). The scenes hand
the walls the history divided by its reference stress (:func:`normalized`): the platen's load
vector is the load at the reference stress, and the factor multiplying it is
``stress_at(normalized history, t)``. Both integrators call that same function
(:func:`dem_jax.walls.advance` for the explicit one).

Which scenes can pull: a platen pressing on spheres (compression, ``lattice_creep``) cannot
carry tension, so a negative stress there is a config error; a shear stress may have either
sign.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import jax.numpy as jnp
import numpy as np

from dem_jax.config import ConfigError, Field


@dataclasses.dataclass(frozen=True)
class LoadHistory:
    """Knots of a stress history (module docstring); tuples, hashable and static.

    times: s, strictly increasing, >= 0. stresses: Pa (or, normalized, a factor), finite.
    smooth: segments follow the smoothstep instead of a straight line.
    shorthand: made from ``load.stress`` (+ ``load.ramp``) without unloading: the scenes then
      keep the smoothstep of :func:`ramp_factor` in the compiled step and divide
      the strain by the target stress at every time (the layout before histories existed).
    """

    times: tuple
    stresses: tuple
    smooth: bool = False
    shorthand: bool = False

    @property
    def reference(self) -> float:
        """The stress of largest magnitude, Pa (> 0): what the platen's load vector carries."""
        return float(max(abs(s) for s in self.stresses))

    def segments(self):
        """(t_a, t_b, s_a, s_b) of every segment between two knots."""
        t, s = self.times, self.stresses
        return list(zip(t[:-1], t[1:], s[:-1], s[1:], strict=True))


def ramp_factor(x):
    """Smoothstep: 0 for x <= 0, 3x^2 - 2x^3 on [0, 1], 1 beyond (works on NumPy and JAX)."""
    x = jnp.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def load_factor(t, ramp, history=None):
    """The fraction of its target load a load-controlled wall carries at time t (s): with a
    normalized ``history``, :func:`stress_at`; else the smoothstep :func:`ramp_factor` of
    t / ramp (1 for ramp <= 0). The one home of the prescribed load: the explicit step
    (:func:`dem_jax.walls.advance`) and the quasi-static step both call it."""
    if history is not None:
        return stress_at(history, t)
    return ramp_factor(t / ramp) if ramp > 0 else 1.0


def _shape(x, smooth: bool):
    """0 -> 1 over x in [0, 1]: the smoothstep or straight (clipped outside)."""
    return ramp_factor(x) if smooth else jnp.clip(x, 0.0, 1.0)


def stress_at(history: LoadHistory, t):
    """The stress of ``history`` at time ``t`` (s, any shape; jnp, traceable), in its units.

    s(t) = s_0 + sum_k (s_{k+1} - s_k) shape((t - t_k) / (t_{k+1} - t_k)), shape the straight
    line or the smoothstep, clipped to [0, 1]: held before the first and after the last knot.
    """
    if history.shorthand and history.smooth:  # load.stress + load.ramp: the old expression
        return history.stresses[1] * ramp_factor(t / history.times[1])
    t = jnp.asarray(t)
    out = jnp.full(t.shape, history.stresses[0], t.dtype if t.dtype.kind == "f" else None)
    for ta, tb, sa, sb in history.segments():
        if sb != sa:
            out = out + (sb - sa) * _shape((t - ta) / (tb - ta), history.smooth)
    return out


def held(history: LoadHistory, t) -> np.ndarray:
    """Boolean mask (NumPy) of the times at which the stress is held (not ramping) and != 0."""
    t = np.asarray(t, float)
    ramping = np.zeros(t.shape, bool)
    for ta, tb, sa, sb in history.segments():
        if sb != sa:
            ramping |= (t > ta) & (t < tb)
    s = np.asarray(stress_at(history, t))
    return ~ramping & (s != 0)


def compliance(history: LoadHistory, t, strain) -> np.ndarray:
    """``/creep/compliance``: strain / stress where the stress is held and non-zero, NaN
    elsewhere (ramps, zero-stress recovery). The ``load.stress`` shorthand without unloading
    keeps strain / target stress at every time, ramp included."""
    strain = np.asarray(strain, float)
    if history.shorthand:
        return strain / history.stresses[-1]
    s = np.asarray(stress_at(history, np.asarray(t, float)), float)
    m = held(history, t)
    return np.where(m, strain / np.where(m, s, 1.0), np.nan)


def normalized(history: LoadHistory) -> LoadHistory:
    """The history divided by its reference stress (a dimensionless factor of the wall load)."""
    ref = history.reference
    return dataclasses.replace(history, stresses=tuple(s / ref for s in history.stresses))


def from_knots(points, key: str = "load.history", can_pull: bool = True) -> LoadHistory:
    """A piecewise-linear :class:`LoadHistory` from ``[[t0, s0], [t1, s1], ...]``.

    Raises ConfigError naming ``key`` (and the point) when the list is malformed, a time is
    negative or not strictly increasing, a stress is not finite, a stress is negative where the
    scene cannot pull (``can_pull`` False), or every stress is zero.
    """
    if not isinstance(points, list | tuple) or not points:
        raise ConfigError(f"{key} must be a non-empty list of [time_s, stress_Pa] pairs")
    times, stresses = [], []
    for i, p in enumerate(points):
        ok = isinstance(p, list | tuple) and len(p) == 2
        ok = ok and all(isinstance(v, int | float) and not isinstance(v, bool) for v in p)
        if not ok:
            raise ConfigError(f"{key}[{i}] must be a pair [time_s, stress_Pa], got {p!r}")
        t, s = float(p[0]), float(p[1])
        if not (math.isfinite(t) and t >= 0):
            raise ConfigError(f"{key}[{i}]: time {p[0]!r} must be finite and >= 0 (s)")
        if not math.isfinite(s):
            raise ConfigError(f"{key}[{i}]: stress {p[1]!r} is not finite")
        if i and not t > times[-1]:
            raise ConfigError(
                f"{key}[{i}]: time {t!r} is not greater than the previous {times[-1]!r}; "
                "the times of a load history must be strictly increasing"
            )
        if s < 0 and not can_pull:
            raise ConfigError(
                f"{key}[{i}]: stress {s!r} < 0 is a tension, but this scene's platen presses "
                "on the spheres and cannot pull; give compressive stresses >= 0"
            )
        times.append(t)
        stresses.append(s)
    if not any(stresses):
        raise ConfigError(f"{key}: every stress is zero; give at least one non-zero stress")
    return LoadHistory(tuple(times), tuple(stresses))


def schema(stress_doc: str, ramp: float) -> dict:
    """The ``[load]`` keys of a stress-controlled scene (the scene adds its own); ``ramp``: the
    default ``load.ramp``, s."""
    return {
        "stress": Field(float, None, positive=True, doc=stress_doc),
        "ramp": Field(float, ramp, nonneg=True, doc="s, smoothstep ramp of load.stress"),
        "unload_at": Field(
            float, None, positive=True, doc="s: load.stress removed from here (creep-recovery)"
        ),
        "history": Field(
            "any", None, doc="[[t_s, stress_Pa], ...] piecewise linear (instead of load.stress)"
        ),
        "smooth": Field(bool, False, doc="load.history: smoothstep segments instead of lines"),
    }


def warn_free_platen(history: LoadHistory, key: str) -> None:
    """Warn when a platen that cannot pull is left at zero stress after a load: nothing then
    decelerates it as the recovery slows, so it leaves the sample (its inertia); holding a
    small stress (~1 % of the load, with ``load.smooth``) keeps it on the recovering sample."""
    s = history.stresses
    loaded = np.maximum.accumulate(np.abs(s)) > 0
    if s[-1] == 0 and loaded[-1]:
        warnings.warn(
            f"{key}: the stress returns to 0 after the load, but the platen cannot pull: once "
            "the recovery slows it separates from the sample (its momentum), and the strain no "
            "longer follows the recovery. Hold a small stress instead (e.g. 1 % of the load "
            "as the last point of load.history, with load.smooth = true).",
            UserWarning,
            stacklevel=2,
        )


def from_cfg(load: dict, can_pull: bool, prefix: str = "load") -> LoadHistory:
    """The history of a resolved ``[load]`` table: ``history``, or ``stress`` + ``ramp``
    (+ ``unload_at``). Errors name the key (ConfigError); a platen that cannot pull left at
    zero stress after the load gets a warning (:func:`warn_free_platen`)."""
    h = _from_cfg(load, can_pull, prefix)
    if not can_pull:
        key = f"{prefix}.unload_at" if load["unload_at"] is not None else f"{prefix}.history"
        warn_free_platen(h, key)
    return h


def _from_cfg(load: dict, can_pull: bool, prefix: str) -> LoadHistory:
    hist, sigma, ramp, t1 = load["history"], load["stress"], load["ramp"], load["unload_at"]
    if hist is not None:
        if sigma is not None:
            raise ConfigError(
                f"{prefix}.history and {prefix}.stress are exclusive: give the held stress as "
                f"a point of {prefix}.history, or drop {prefix}.history"
            )
        if t1 is not None:
            raise ConfigError(
                f"{prefix}.unload_at goes with {prefix}.stress; with {prefix}.history give the "
                "unloading as points of the history"
            )
        h = from_knots(hist, f"{prefix}.history", can_pull)
        return dataclasses.replace(h, smooth=bool(load["smooth"]))
    if sigma is None:
        raise ConfigError(
            f"missing config key '{prefix}.stress' (applied stress, Pa), or give "
            f"{prefix}.history = [[t_s, stress_Pa], ...]"
        )
    if t1 is None:
        if ramp > 0:
            return LoadHistory((0.0, ramp), (0.0, sigma), smooth=True, shorthand=True)
        return LoadHistory((0.0,), (sigma,), shorthand=True)
    if not ramp > 0:
        raise ConfigError(
            f"{prefix}.unload_at needs {prefix}.ramp > 0 (the smoothstep ramp of the unloading); "
            f"for a sudden unloading give {prefix}.history"
        )
    if not t1 > ramp:
        raise ConfigError(
            f"{prefix}.unload_at = {t1!r} must be later than {prefix}.ramp = {ramp!r} (the load "
            "reaches its target before it is removed)"
        )
    return LoadHistory((0.0, ramp, t1, t1 + ramp), (0.0, sigma, sigma, 0.0), smooth=True)


def simplify(history: LoadHistory, rtol: float = 1e-12) -> LoadHistory:
    """The same piecewise-linear history without the knots that lie on the straight line
    through their neighbours (within ``rtol`` of the largest stress): a sampled hold or ramp
    becomes its two end points, so the compiled step evaluates few segments."""
    if history.smooth or len(history.times) < 3:
        return history
    t, s = history.times, history.stresses
    tol = rtol * history.reference
    keep = [0]
    for k in range(1, len(t) - 1):
        a = keep[-1]
        line = s[a] + (s[k + 1] - s[a]) * (t[k] - t[a]) / (t[k + 1] - t[a])
        if abs(s[k] - line) > tol:
            keep.append(k)
    keep.append(len(t) - 1)
    return dataclasses.replace(
        history, times=tuple(t[k] for k in keep), stresses=tuple(s[k] for k in keep)
    )
