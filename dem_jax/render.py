"""PNG snapshots of a run's frames (``dem-jax render``): particles drawn to scale, coloured by a
per-particle quantity, with the walls at the record's position and angle.

2D runs: every disc, radius in data units (m). 3D runs: the slab |x_axis - mid| < width / 2
across ``axis`` (default z, the pin machine's axis), mid = ``slab_at`` or the middle of the
particles' extent along it at that record; the spheres whose centres lie in the slab are drawn
at full radius (a projection of the slab, the usual DEM slice picture). Walls (from ``/walls``,
written by :func:`dem_jax.output.write_walls`): plane walls as their line (in 3D: their
intersection with the slab's mid-plane; planes parallel to the view are not drawn), cylinders
as circles (the barrel's edge; the shaft filled; in 3D only when the view is across their z
axis), pins as filled discs (2D; capsules as their outline) or as the projection of their
capsule when it reaches into the slab (3D).

The colour quantity is ``speed`` (|velocities|, m/s) or any per-particle frame dataset: (R, P)
as is, (R, P, dim) by its magnitude. The colour scale is shared by all rendered frames (the
range over them), so a series is comparable. matplotlib is the optional ``plot`` extra; it is
imported inside the functions.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import h5py
import numpy as np

from dem_jax.config import ConfigError
from dem_jax.output import atomic_path

UNITS = {
    "speed": "m/s",
    "velocities": "m/s",
    "positions": "m",
    "strain": "1",
    "pressure": "Pa",
    "stress": "Pa",
    "von_mises": "Pa",
    "shear_rate": "1/s",
    "omega": "rad/s",
    "force": "N",
}
WALL_COLOR = "0.35"


def _frames(fh: h5py.File):
    g = fh.get("frames")
    if g is None or "positions" not in g or "time" not in g:
        raise ConfigError(
            f"{fh.filename}: no /frames/positions (and /frames/time) to draw; run with "
            "--set output.frames=true"
        )
    pos = g["positions"]
    if pos.ndim != 3 or pos.shape[2] not in (2, 3):
        raise ConfigError(
            f"{fh.filename}: /frames/positions has shape {pos.shape}, expected (records, "
            "particles, 2 or 3) (an ensemble file has a leading member axis: not supported)"
        )
    return g, pos.shape


def quantities(fh: h5py.File) -> list[str]:
    """The colour choices of a run file: ``speed`` (with velocities) and every per-particle
    frame dataset, (R, P) or (R, P, dim), other than positions."""
    g, (n_rec, n_p, dim) = _frames(fh)
    names = ["speed"] if "velocities" in g else []
    for name, ds in g.items():
        if name == "positions" or not isinstance(ds, h5py.Dataset):
            continue
        if ds.shape[:2] == (n_rec, n_p) and (ds.ndim == 2 or ds.shape[2:] == (dim,)):
            if ds.dtype.kind in "biuf":
                names.append(name)
    return names


def units_of(fh: h5py.File, name: str) -> str:
    """Units of a colour quantity: the dataset's ``units`` attribute, else the table ``UNITS``,
    else an empty string."""
    ds = fh["frames"].get("velocities" if name == "speed" else name)
    if ds is not None and "units" in ds.attrs:
        u = ds.attrs["units"]
        return u.decode() if isinstance(u, bytes) else str(u)
    return UNITS.get(name, "")


def values(fh: h5py.File, name: str, r: int) -> np.ndarray:
    """(P,) values of quantity ``name`` at record r (vectors: magnitude)."""
    v = fh["frames"]["velocities" if name == "speed" else name][r]
    v = np.asarray(v, float)
    return np.linalg.norm(v, axis=-1) if v.ndim == 2 else v


def record_indices(spec, n_records: int) -> list[int]:
    """Records to draw: ``"all"``, a comma list ``"0,-1"`` or a sequence of ints (negative:
    from the end). Raises ValueError naming the record count for an index out of range."""
    if isinstance(spec, str):
        if spec.strip() == "all":
            return list(range(n_records))
        try:
            spec = [int(s) for s in spec.split(",") if s.strip()]
        except ValueError:
            raise ConfigError(
                f"--frames must be 'all' or integers like 0,-1; got {spec!r}"
            ) from None
    out = []
    for i in spec:
        if not -n_records <= int(i) < n_records:
            raise ConfigError(
                f"--frames: record {i} out of range; the file has {n_records} records "
                f"(0..{n_records - 1}, or -1 for the last)"
            )
        out.append(int(i) % n_records)
    if not out:
        raise ConfigError("--frames: no record selected")
    return sorted(set(out))


def slab_mask(pos: np.ndarray, axis: int, width: float, at: float | None = None):
    """(mask (P,), mid) of the particles of ``pos`` (P, 3) m whose centres lie in the slab
    |pos[:, axis] - mid| < width / 2; mid = ``at``, or the middle of their extent along
    ``axis``."""
    z = pos[:, axis]
    mid = 0.5 * (z.min() + z.max()) if at is None else float(at)
    return np.abs(z - mid) < 0.5 * width, mid


def _walls(fh: h5py.File) -> list[h5py.Group]:
    g = fh.get("walls")
    if g is None:
        return []
    return [g[k] for k in sorted(g, key=int)]


def _attr_str(x) -> str:
    return x.decode() if isinstance(x, bytes) else str(x)


def _capsule(a, b, radius, n=24) -> np.ndarray:
    """(M, 2) outline of the 2D stadium of points within ``radius`` of the segment a-b."""
    d = b - a
    length = np.hypot(*d)
    phi = np.arctan2(d[1], d[0]) if length > 0 else 0.0
    s1 = phi + np.linspace(-np.pi / 2, np.pi / 2, n)
    s2 = phi + np.linspace(np.pi / 2, 3 * np.pi / 2, n)
    return np.concatenate(
        [b + radius * np.stack([np.cos(s1), np.sin(s1)], 1)]
        + [a + radius * np.stack([np.cos(s2), np.sin(s2)], 1)]
    )


def _draw_walls(ax, walls, r, dim, view, axis, mid, half, span):
    """Walls at record r on ``ax`` (view axes ``view``; 3D: slab across ``axis`` at ``mid``,
    half-width ``half``). ``span``: a length longer than the picture, for plane lines. Returns
    the kinds not drawn."""
    from matplotlib.patches import Circle, Polygon

    skipped = set()
    i, j = view
    for w in walls:
        kind = _attr_str(w.attrs["kind"])
        origin = np.asarray(w["origin"][r], float)
        if kind == "plane":
            n = np.asarray(w.attrs["normal"], float)
            nv = n[[i, j]]
            if np.hypot(*nv) < 1e-12:
                continue  # parallel to the view: its trace is the whole picture or nothing
            off = 0.0 if dim == 2 else n[axis] * (mid - origin[axis])
            p = origin[[i, j]] - nv * off / np.dot(nv, nv)
            t = np.array([-nv[1], nv[0]]) / np.hypot(*nv)
            q = np.stack([p - span * t, p + span * t])
            ax.plot(q[:, 0], q[:, 1], color=WALL_COLOR, lw=2.0, zorder=3)
        elif kind == "cylinder":
            if dim == 3 and axis != 2:
                skipped.add("cylinder (view along its axis only)")
                continue
            rad = float(w.attrs["radius"])
            inside = bool(w.attrs.get("inside", True))
            c = origin[[0, 1]]
            ax.add_patch(Circle(c, rad, fill=not inside, fc="0.8", ec=WALL_COLOR, lw=2.0, zorder=3))
        elif kind == "pin":
            rad = float(w.attrs["radius"])
            a = np.asarray(w["a"][r], float)
            b = np.asarray(w["b"][r], float)
            if dim == 3:
                za, zb = a[axis] - mid, b[axis] - mid
                near = 0.0 if za * zb <= 0 else min(abs(za), abs(zb))
                if near > rad + half:
                    continue
            outline = _capsule(a[[i, j]], b[[i, j]], rad)
            ax.add_patch(Polygon(outline, closed=True, fc="0.8", ec=WALL_COLOR, lw=1.5, zorder=3))
        else:
            skipped.add(kind)
    return skipped


def is_png(out) -> bool:
    """``--out`` names a PNG file (ends in ``.png``, any case), not a folder."""
    return out is not None and str(out).lower().endswith(".png")


def png_paths(out_dir, h5_path: Path, color: str, recs: list[int]) -> list[Path]:
    """Where the PNGs of records ``recs`` go. ``out_dir`` a folder (default: the run file's):
    ``STEM_COLOR_RRRRR.png``; a path ending in ``.png``: that file for one record, else
    ``PIC_RRRRR.png`` beside it (RRRRR: the record index)."""
    if is_png(out_dir):
        pic = Path(out_dir)
        if len(recs) == 1:
            return [pic]
        return [pic.with_name(f"{pic.stem}_{r:05d}{pic.suffix}") for r in recs]
    folder = h5_path.parent if out_dir is None else Path(out_dir)
    return [folder / f"{h5_path.stem}_{color}_{r:05d}.png" for r in recs]


def render(
    h5_path,
    color: str = "speed",
    frames="0,-1",
    slab: float | None = None,
    out_dir=None,
    axis: int = 2,
    slab_at: float | None = None,
    dpi: int = 100,
    figsize: tuple = (6.4, 5.6),
    cmap: str = "viridis",
) -> list[Path]:
    """Write one PNG per selected record of the run file ``h5_path``; return their paths.

    color: ``speed`` or a per-particle frame dataset (:func:`quantities`); an unknown name is a
      ValueError listing the available ones.
    frames: see :func:`record_indices`. slab: 3D only, the slab width, m (default: 2 x the mean
      radius). axis: 3D only, the slab's normal axis (0, 1, 2). slab_at: 3D only, the slab's
      mid-plane coordinate along ``axis``, m (default: the middle of the particles' extent at
      each record; a pin row's z to see its pins). out_dir: a folder (default the run file's;
      files ``STEM_COLOR_RRRRR.png``, RRRRR the record index) or a path ending in ``.png``
      (that file for one record; several: ``PIC_RRRRR.png`` beside it) (:func:`png_paths`).
      figsize x dpi pixels, written atomically.
    """
    try:
        from matplotlib.collections import EllipseCollection
        from matplotlib.colors import Normalize
        from matplotlib.figure import Figure
    except ImportError:
        raise ImportError("dem-jax render needs matplotlib: pip install 'dem-jax[plot]'") from None
    h5_path = Path(h5_path)
    written = []
    with h5py.File(h5_path, "r") as fh:
        g, (n_rec, n_p, dim) = _frames(fh)
        names = quantities(fh)
        if color not in names:
            raise ConfigError(
                f"--color {color!r} is not a per-particle quantity of {h5_path.name}; "
                f"available: {', '.join(names) or 'none'}"
            )
        if "particles" not in fh or "radius" not in fh["particles"]:
            raise ConfigError(
                f"{h5_path.name} has no /particles/radius (written by dem-jax run since the "
                "pictures were added): rerun the config"
            )
        radius = np.asarray(fh["particles/radius"][()], float)
        if dim == 3 and axis not in (0, 1, 2):
            raise ConfigError(f"slab axis must be 0, 1 or 2 (x, y, z), got {axis}")
        if slab is not None and not slab > 0:
            raise ConfigError(f"--slab must be a width > 0 in m, got {slab}")
        width = 2.0 * float(np.mean(radius)) if slab is None else float(slab)
        view = (0, 1) if dim == 2 else tuple(c for c in range(3) if c != axis)
        recs = record_indices(frames, n_rec)
        pngs = dict(zip(recs, png_paths(out_dir, h5_path, color, recs), strict=True))
        times = g["time"][()]
        walls = _walls(fh)
        sel, vals, mids = {}, {}, {}
        for r in recs:
            pos = np.asarray(g["positions"][r], float)
            keep = np.ones(n_p, bool)
            if dim == 3:
                keep, mids[r] = slab_mask(pos, axis, width, slab_at)
            sel[r], vals[r] = keep, values(fh, color, r)
        allv = np.concatenate([vals[r][sel[r]] for r in recs])
        allv = allv[np.isfinite(allv)]
        lo, hi = (float(allv.min()), float(allv.max())) if allv.size else (0.0, 1.0)
        if hi <= lo:
            lo, hi = lo - 0.5 * abs(lo or 1.0), hi + 0.5 * abs(hi or 1.0)
        norm = Normalize(lo, hi)
        units = units_of(fh, color)
        label = f"{color}, {units}" if units else color
        for r in recs:
            pos = np.asarray(g["positions"][r], float)[:, list(view)]
            keep = np.flatnonzero(sel[r])
            if dim == 3:  # the spheres nearest the mid-plane drawn last (on top)
                dz = np.abs(np.asarray(g["positions"][r], float)[keep, axis] - mids[r])
                keep = keep[np.argsort(-dz, kind="stable")]
            p, rad = pos[keep], radius[keep]
            ext = [p - rad[:, None], p + rad[:, None]]
            for w in walls:
                kind = _attr_str(w.attrs["kind"])
                if kind == "cylinder" and (dim == 2 or axis == 2):
                    c, rr = np.asarray(w["origin"][r], float)[[0, 1]], float(w.attrs["radius"])
                    ext += [(c - rr)[None], (c + rr)[None]]
                elif kind == "pin":
                    for end in ("a", "b"):
                        e = np.asarray(w[end][r], float)[list(view)]
                        rr = float(w.attrs["radius"])
                        ext += [(e - rr)[None], (e + rr)[None]]
            ext = np.concatenate(ext)
            if not len(ext):  # an empty slab and no walls: the whole frame's extent
                ext = pos
            lo_xy, hi_xy = ext.min(0), ext.max(0)
            pad = 0.04 * float(np.max(hi_xy - lo_xy) or 1.0)
            lo_xy, hi_xy = lo_xy - pad, hi_xy + pad
            fig = Figure(figsize=figsize, dpi=dpi, layout="constrained")
            ax = fig.add_subplot(1, 1, 1)
            coll = EllipseCollection(
                2 * rad,
                2 * rad,
                np.zeros_like(rad),
                units="xy",
                offsets=p,
                offset_transform=ax.transData,
                cmap=cmap,
                norm=norm,
                edgecolors="0.15",
                linewidths=0.2,
            )
            coll.set_array(vals[r][keep])
            ax.add_collection(coll)
            span = 4.0 * float(np.max(hi_xy - lo_xy))
            skipped = _draw_walls(
                ax, walls, r, dim, view, axis, mids.get(r, 0.0), 0.5 * width, span
            )
            if skipped and r == recs[0]:
                warnings.warn(f"walls not drawn: {', '.join(sorted(skipped))}", stacklevel=2)
            ax.set_xlim(lo_xy[0], hi_xy[0])
            ax.set_ylim(lo_xy[1], hi_xy[1])
            ax.set_aspect("equal")
            ax.ticklabel_format(style="sci", scilimits=(-2, 3), useMathText=True)
            ax.locator_params(nbins=6)
            xyz = "xyz"
            ax.set_xlabel(f"{xyz[view[0]]}, m")
            ax.set_ylabel(f"{xyz[view[1]]}, m")
            title = f"{h5_path.stem}: t = {times[r]:.4g} s (record {r + 1}/{n_rec})"
            if dim == 3:
                title += (
                    f"\nslab |{xyz[axis]} - {mids[r]:.3g} m| < {0.5 * width:.3g} m, "
                    f"{keep.size} of {n_p} particles"
                )
            ax.set_title(title, fontsize=9)
            fig.colorbar(coll, ax=ax, label=label, shrink=0.9)
            png = pngs[r]
            with atomic_path(png, suffix=".png") as tmp:
                fig.savefig(tmp, dpi=dpi)
            written.append(png)
    return written
