"""Progress lines of ``dem-jax fit`` on a terminal: one printer per callback signature.

The optimisers call ``progress(info)`` with a dict whose shape depends on the fit:

* bulk (:func:`fitting.bulk.fit_bulk`): ``phase``, ``iter``, ``elapsed`` (s) and ``loss``,
  ``grad_norm`` as ``{n_kelvin: float}``, one entry per model size being fitted;
* DEM (:func:`fitting.dem.refine`): ``iter``, ``elapsed`` (s) and ``loss``, ``grad_norm`` as
  floats (Levenberg–Marquardt adds ``lambda``).

:func:`for_terminal` hands a printer to a fit only when the stream is a terminal (a pipe or a
file gets no progress: stdout carries the JSON summary, stderr stays clean for logs).
"""

from __future__ import annotations

import sys
from collections.abc import Callable


def on_terminal(stream) -> bool:
    """Whether progress goes to ``stream`` (the one place that decides; tests force it)."""
    return stream.isatty()


def bulk_printer(stream) -> Callable[[dict], None]:
    """Printer of the bulk fit's info (losses per N), at most every 0.5 s (Adam: every call)."""
    last = [-1.0]

    def show(info: dict) -> None:
        if info["elapsed"] - last[0] < 0.5 and info["phase"] != "adam":
            return
        last[0] = info["elapsed"]
        parts = "  ".join(
            f"N={n} loss {v:.3e} |g| {info['grad_norm'][n]:.1e}" for n, v in info["loss"].items()
        )
        print(
            f"[fit] {info['phase']:5s} iter {info['iter']:5d}  {parts}  {info['elapsed']:6.1f} s",
            file=stream,
        )

    return show


def dem_printer(stream) -> Callable[[dict], None]:
    """Printer of the DEM refinement's info (one loss), every iteration (each is a rollout)."""

    def show(info: dict) -> None:
        lam = f"  lambda {info['lambda']:.1e}" if "lambda" in info else ""
        print(
            f"[fit dem] iter {info['iter']:3d}  loss {info['loss']:.3e}  |g| "
            f"{info['grad_norm']:.2e}{lam}  {info['elapsed']:7.1f} s",
            file=stream,
        )

    return show


def for_terminal(printer: Callable, stream=None) -> Callable[[dict], None] | None:
    """``printer(stream)`` when ``stream`` (default: the current ``sys.stderr``) is a terminal,
    else None."""
    stream = sys.stderr if stream is None else stream
    return printer(stream) if on_terminal(stream) else None
