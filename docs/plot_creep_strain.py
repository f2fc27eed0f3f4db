"""Strain and applied stress vs time from the /creep group of a ``dem-jax run`` file (a creep,
creep-recovery or stepped-load run), as a PNG:

    python docs/plot_creep_strain.py RUN.h5 OUT.png

Needs matplotlib (the ``plot`` extra). The PNG is written to a temporary name and renamed.
"""

from __future__ import annotations

import sys
from pathlib import Path

import h5py
import numpy as np


def plot(h5: str, png: str) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    with h5py.File(h5, "r") as fh:
        c = fh["creep"]
        t, strain, stress = (np.asarray(c[k]) for k in ("time", "strain", "stress"))
        measured = np.asarray(c["measured_stress"]) if "measured_stress" in c else None
        title = str(c["mode"][()].decode()) if "mode" in c else "lattice"
    fig = Figure(figsize=(6.4, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    ax.plot(t, strain, "-", color="C0", label="strain")
    ax.set_xlabel("time, s")
    ax.set_ylabel("strain", color="C0")
    axs = ax.twinx()
    axs.plot(t, stress, "--", color="0.4", lw=1.0, label="applied stress")
    if measured is not None:
        axs.plot(t, measured, ":", color="C1", lw=1.0, label="measured stress (plate)")
    axs.set_ylabel("stress, Pa")
    axs.legend(loc="center right", fontsize=8)
    ax.set_title(f"creep and recovery, {title} ({Path(h5).name})", fontsize=10)
    out = Path(png)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    tmp.replace(out)


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python docs/plot_creep_strain.py RUN.h5 OUT.png")
    plot(sys.argv[1], sys.argv[2])
