"""XDMF 3 description of a run's frames, so ParaView opens the HDF5 file without a data copy.

:func:`write_xdmf` writes ``RUN.xdmf`` beside ``RUN.h5``: a temporal collection with one grid
per record r (``<Time Value="/frames/time[r]"/>``), Polyvertex topology over the P particles
(one cell per particle, connectivity ``/particles/index``; the Xdmf3 reader makes no cells
without it, the legacy XDMF reader does),
Geometry from ``/frames/positions`` (R, P, dim) - "XYZ" in 3D, "XY" in 2D (the reader puts
the particles at z = 0) - and one Attribute per per-particle frame dataset: scalar for (R, P),
vector for (R, P, dim), plus ``radius`` from ``/particles/radius`` (P,) on every grid (for
ParaView's Glyph filter: scale by ``radius``, scale factor 2 for spheres of diameter 1).
Every array is a HyperSlab of the HDF5 dataset, start (r, 0, 0), stride (1, 1, 1), count
(1, P, dim), referenced by the HDF5 file's name relative to the XDMF file.

The connectivity is a HyperSlab too (of the whole dataset): the legacy XDMF reader caches a
grid's topology and geometry by the text of their first DataItem and, with a plain HDF
connectivity item, reports an error on every step (it cannot name the hyperslab geometry);
with a hyperslab in both it reads each step afresh, silently.

Conventions checked with VTK's XDMF reader (vtkXdmfReader, ParaView's "XDMF Reader"): the XY
geometry and 2-component vectors are read as 3-component arrays with a zero z; ParaView's
Xdmf3 reader pads XY geometry the same way but keeps 2D vectors as 2-component arrays (from
its source; not run here). See docs/output.md.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import numpy as np

from dem_jax import __version__
from dem_jax.output import atomic_path

GENERATOR = f"dem-jax {__version__}"


def _number_type(dtype) -> tuple[str, int] | None:
    kind = np.dtype(dtype).kind
    names = {"f": "Float", "i": "Int", "u": "UInt"}
    if kind not in names:
        return None
    return names[kind], np.dtype(dtype).itemsize


def per_particle(frames: h5py.Group, lead: tuple, n_particles: int, dim: int) -> dict:
    """``{name: "Scalar" | "Vector"}`` for the frame datasets (*lead, P) and (*lead, P, dim)
    other than positions (numeric types only); ``lead``: (R,), or (B, R) in an ensemble file."""
    out = {}
    k = len(lead)
    for name, ds in frames.items():
        if name == "positions" or not isinstance(ds, h5py.Dataset):
            continue
        if ds.shape[: k + 1] != (*lead, n_particles) or _number_type(ds.dtype) is None:
            continue
        if ds.ndim == k + 1:
            out[name] = "Scalar"
        elif ds.ndim == k + 2 and ds.shape[-1] == dim:
            out[name] = "Vector"
    return out


def _data(parent, ref: str, ds: h5py.Dataset) -> ET.Element:
    ntype, prec = _number_type(ds.dtype)
    e = ET.SubElement(parent, "DataItem")
    e.set("Dimensions", " ".join(str(n) for n in ds.shape))
    e.set("NumberType", ntype)
    e.set("Precision", str(prec))
    e.set("Format", "HDF")
    e.text = f"{ref}:{ds.name}"
    return e


def _slab(parent, ref: str, ds: h5py.Dataset, lead: tuple = ()) -> ET.Element:
    """HyperSlab of ``ds`` at the leading indices ``lead`` (record r: ``(r,)``; member m, record
    r of an ensemble file: ``(m, r)``; ``()``: the whole dataset): start (*lead, 0...), stride
    1, count (1..., *rest), Dimensions the rest of the shape."""
    rest = ds.shape[len(lead) :]
    e = ET.SubElement(parent, "DataItem")
    e.set("ItemType", "HyperSlab")
    e.set("Dimensions", " ".join(str(n) for n in rest))
    e.set("Type", "HyperSlab")
    sel = ET.SubElement(e, "DataItem")
    sel.set("Dimensions", f"3 {ds.ndim}")
    sel.set("Format", "XML")
    start = list(lead) + [0] * len(rest)
    stride = [1] * ds.ndim
    count = [1] * len(lead) + list(rest)
    sel.text = " ".join(" ".join(str(v) for v in row) for row in (start, stride, count))
    _data(e, ref, ds)
    return e


def build_tree(fh: h5py.File, ref: str, member: int | None = None) -> ET.ElementTree:
    """The XDMF tree of the run file ``fh``; ``ref``: its name as the XDMF file refers to it.
    ``member``: in an ensemble file (leading member axis, ``dem-jax run --sweep/--ensemble``)
    the member to describe; None for a single run's file."""
    frames = fh.get("frames")
    if frames is None or "positions" not in frames or "time" not in frames:
        raise ValueError(
            f"{fh.filename}: no /frames/positions and /frames/time to describe; run with "
            "output.frames = true"
        )
    pos, t = frames["positions"], frames["time"][()]
    lead = () if member is None else (member,)
    k = len(lead) + 1  # axes before the particles: (records) or (members, records)
    if pos.ndim != k + 2 or pos.shape[-1] not in (2, 3) or pos.shape[:k] != t.shape:
        raise ValueError(
            f"{fh.filename}: /frames/positions has shape {pos.shape}; expected "
            f"({'members, ' if member is not None else ''}records, particles, 2 or 3) with "
            f"/frames/time of shape {t.shape}"
            + ("" if member is not None or pos.ndim != 4 else " (an ensemble file: give member)")
        )
    if member is not None:
        t = t[member]
    n_rec, n_p, dim = t.shape[0], pos.shape[-2], pos.shape[-1]
    attrs = per_particle(frames, pos.shape[:k], n_p, dim)
    radius = fh.get("particles/radius")
    if radius is not None and radius.shape != (*pos.shape[: k - 1], n_p):
        radius = None
    index = fh.get("particles/index")
    if index is not None and (index.shape != (n_p,) or index.dtype.kind not in "iu"):
        index = None
    root = ET.Element("Xdmf", {"Version": "3.0", "xmlns:xi": "http://www.w3.org/2001/XInclude"})
    dom = ET.SubElement(root, "Domain")
    ET.SubElement(dom, "Information", {"Name": "generator", "Value": GENERATOR})
    name = "frames" if member is None else f"member {member}"
    coll = ET.SubElement(
        dom, "Grid", {"Name": name, "GridType": "Collection", "CollectionType": "Temporal"}
    )
    for r in range(n_rec):
        grid = ET.SubElement(coll, "Grid", {"Name": f"record {r}", "GridType": "Uniform"})
        ET.SubElement(grid, "Time", {"Value": repr(float(t[r]))})
        topo = ET.SubElement(
            grid,
            "Topology",
            {"TopologyType": "Polyvertex", "NumberOfElements": str(n_p), "NodesPerElement": "1"},
        )
        if index is not None:  # as a hyperslab: see the module notes (legacy reader cache)
            _slab(topo, ref, index)
        geo = ET.SubElement(grid, "Geometry", {"GeometryType": "XYZ" if dim == 3 else "XY"})
        _slab(geo, ref, pos, (*lead, r))
        for name, kind in attrs.items():
            a = ET.SubElement(
                grid, "Attribute", {"Name": name, "AttributeType": kind, "Center": "Node"}
            )
            _slab(a, ref, frames[name], (*lead, r))
        if radius is not None:
            a = ET.SubElement(
                grid, "Attribute", {"Name": "radius", "AttributeType": "Scalar", "Center": "Node"}
            )
            if member is None:
                _data(a, ref, radius)
            else:
                _slab(a, ref, radius, lead)
    ET.indent(root)
    return ET.ElementTree(root)


def write_xdmf(
    h5_path: str | Path, xdmf_path: str | Path | None = None, member: int | None = None
) -> Path:
    """Write the XDMF file of the run file ``h5_path`` (default ``xdmf_path``: same stem,
    ``.xdmf``) atomically; return its path. ``member``: one member of an ensemble file
    (:func:`member_path` names its file). Raises ValueError when the file has no frames."""
    h5_path = Path(h5_path)
    xdmf_path = h5_path.with_suffix(".xdmf") if xdmf_path is None else Path(xdmf_path)
    ref = os.path.relpath(h5_path.resolve(), xdmf_path.resolve().parent)
    with h5py.File(h5_path, "r") as fh:
        tree = build_tree(fh, Path(ref).as_posix(), member)
    with atomic_path(xdmf_path) as tmp:
        with open(tmp, "wb") as f:
            f.write(b'<?xml version="1.0" ?>\n<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>\n')
            tree.write(f, encoding="utf-8", xml_declaration=False)
            f.write(b"\n")
    return xdmf_path


def member_path(h5_path: str | Path, member: int) -> Path:
    """``RUN.member-M.xdmf``: the XDMF file of member M of the ensemble file ``RUN.h5``."""
    h5_path = Path(h5_path)
    return h5_path.with_name(f"{h5_path.stem}.member-{member}.xdmf")


def write_members(h5_path: str | Path, n_members: int) -> list[Path]:
    """One XDMF file per member of an ensemble file (:func:`member_path`); returns the paths."""
    return [write_xdmf(h5_path, member_path(h5_path, m), m) for m in range(n_members)]


def remove_stale_members(h5_path: str | Path, keep: int = 0) -> list[Path]:
    """Remove the member XDMF files of ``h5_path`` that this package wrote, from member ``keep``
    on (an earlier, larger ensemble's, or all when the new run has no frames)."""
    h5_path = Path(h5_path)
    out = []
    for f in h5_path.parent.glob(f"{h5_path.stem}.member-*.xdmf"):
        m = f.name[len(h5_path.stem) + len(".member-") : -len(".xdmf")]
        if m.isdigit() and int(m) >= keep and remove_stale(f):
            out.append(f)
    return out


def remove_stale(xdmf_path: str | Path) -> bool:
    """Remove ``xdmf_path`` if this package wrote it (its generator tag); True if removed."""
    p = Path(xdmf_path)
    if p.is_file() and b'Name="generator" Value="dem-jax' in p.read_bytes()[:4096]:
        p.unlink()
        return True
    return False
