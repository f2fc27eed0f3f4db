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


def per_particle(frames: h5py.Group, n_records: int, n_particles: int, dim: int) -> dict:
    """``{name: "Scalar" | "Vector"}`` for the frame datasets (R, P) and (R, P, dim) other than
    positions (numeric types only)."""
    out = {}
    for name, ds in frames.items():
        if name == "positions" or not isinstance(ds, h5py.Dataset):
            continue
        if ds.shape[:2] != (n_records, n_particles) or _number_type(ds.dtype) is None:
            continue
        if ds.ndim == 2:
            out[name] = "Scalar"
        elif ds.ndim == 3 and ds.shape[2] == dim:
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


def _slab(parent, ref: str, ds: h5py.Dataset, r: int | None) -> ET.Element:
    """HyperSlab of record r of ``ds`` (R, ...): start (r, 0...), stride 1, count (1, ...);
    r None: the whole dataset."""
    if r is None:
        e = ET.SubElement(parent, "DataItem")
        e.set("ItemType", "HyperSlab")
        e.set("Dimensions", " ".join(str(n) for n in ds.shape))
        e.set("Type", "HyperSlab")
        sel = ET.SubElement(e, "DataItem", {"Dimensions": f"3 {ds.ndim}", "Format": "XML"})
        rows = ([0] * ds.ndim, [1] * ds.ndim, list(ds.shape))
        sel.text = " ".join(" ".join(str(v) for v in row) for row in rows)
        _data(e, ref, ds)
        return e
    rest = ds.shape[1:]
    e = ET.SubElement(parent, "DataItem")
    e.set("ItemType", "HyperSlab")
    e.set("Dimensions", " ".join(str(n) for n in rest))
    e.set("Type", "HyperSlab")
    sel = ET.SubElement(e, "DataItem")
    sel.set("Dimensions", f"3 {ds.ndim}")
    sel.set("Format", "XML")
    start = [r] + [0] * len(rest)
    stride = [1] * ds.ndim
    count = [1] + list(rest)
    sel.text = " ".join(" ".join(str(v) for v in row) for row in (start, stride, count))
    _data(e, ref, ds)
    return e


def build_tree(fh: h5py.File, ref: str) -> ET.ElementTree:
    """The XDMF tree of the run file ``fh``; ``ref``: its name as the XDMF file refers to it."""
    frames = fh.get("frames")
    if frames is None or "positions" not in frames or "time" not in frames:
        raise ValueError(
            f"{fh.filename}: no /frames/positions and /frames/time to describe; run with "
            "output.frames = true"
        )
    pos, t = frames["positions"], frames["time"][()]
    if pos.ndim != 3 or pos.shape[2] not in (2, 3) or pos.shape[0] != t.shape[0]:
        raise ValueError(
            f"{fh.filename}: /frames/positions has shape {pos.shape}; expected (records, "
            f"particles, 2 or 3) with {t.shape[0]} records (an ensemble file has a leading "
            "member axis: not supported)"
        )
    n_rec, n_p, dim = pos.shape
    attrs = per_particle(frames, n_rec, n_p, dim)
    radius = fh.get("particles/radius")
    index = fh.get("particles/index")
    if index is not None and (index.shape != (n_p,) or index.dtype.kind not in "iu"):
        index = None
    root = ET.Element("Xdmf", {"Version": "3.0", "xmlns:xi": "http://www.w3.org/2001/XInclude"})
    dom = ET.SubElement(root, "Domain")
    ET.SubElement(dom, "Information", {"Name": "generator", "Value": GENERATOR})
    coll = ET.SubElement(
        dom, "Grid", {"Name": "frames", "GridType": "Collection", "CollectionType": "Temporal"}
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
            _slab(topo, ref, index, None)
        geo = ET.SubElement(grid, "Geometry", {"GeometryType": "XYZ" if dim == 3 else "XY"})
        _slab(geo, ref, pos, r)
        for name, kind in attrs.items():
            a = ET.SubElement(
                grid, "Attribute", {"Name": name, "AttributeType": kind, "Center": "Node"}
            )
            _slab(a, ref, frames[name], r)
        if radius is not None and radius.shape == (n_p,):
            a = ET.SubElement(
                grid, "Attribute", {"Name": "radius", "AttributeType": "Scalar", "Center": "Node"}
            )
            _data(a, ref, radius)
    ET.indent(root)
    return ET.ElementTree(root)


def write_xdmf(h5_path: str | Path, xdmf_path: str | Path | None = None) -> Path:
    """Write the XDMF file of the run file ``h5_path`` (default ``xdmf_path``: same stem,
    ``.xdmf``) atomically; return its path. Raises ValueError when the file has no frames."""
    h5_path = Path(h5_path)
    xdmf_path = h5_path.with_suffix(".xdmf") if xdmf_path is None else Path(xdmf_path)
    ref = os.path.relpath(h5_path.resolve(), xdmf_path.resolve().parent)
    with h5py.File(h5_path, "r") as fh:
        tree = build_tree(fh, Path(ref).as_posix())
    with atomic_path(xdmf_path) as tmp:
        with open(tmp, "wb") as f:
            f.write(b'<?xml version="1.0" ?>\n<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>\n')
            tree.write(f, encoding="utf-8", xml_declaration=False)
            f.write(b"\n")
    return xdmf_path


def remove_stale(xdmf_path: str | Path) -> bool:
    """Remove ``xdmf_path`` if this package wrote it (its generator tag); True if removed."""
    p = Path(xdmf_path)
    if p.is_file() and b'Name="generator" Value="dem-jax' in p.read_bytes()[:4096]:
        p.unlink()
        return True
    return False
