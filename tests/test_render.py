"""Pictures of a run: the /particles and /walls layout, the XDMF file beside the HDF5, PNGs."""

import os
import struct
import xml.etree.ElementTree as ET
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
import pytest

from dem_jax import scenes, xdmf
from dem_jax.driver import run_config, wall_records
from dem_jax.output import atomic_h5, write_particles, write_walls
from dem_jax.walls import Cylinder, Pin, PlaneWall

R, P = 4, 30  # records, particles of the synthetic files


def synthetic(path: Path, dim: int, seed: int = 0) -> dict:
    """A run file as ``dem-jax run`` writes it: particles in a barrel of radius 1 cm around a
    shaft (2 mm) with one turning pin and one fixed pin; a platen plane; per-particle ``strain``
    (R, P) and ``pressure`` (R, P), a per-record ``kinetic_energy`` (R,)."""
    rng = np.random.default_rng(seed)
    rho = rng.uniform(3e-3, 8e-3, P)
    phi = rng.uniform(0, 2 * np.pi, P)
    xy = np.stack([rho * np.cos(phi), rho * np.sin(phi)], -1)
    pos = xy[None] + 1e-4 * np.arange(R)[:, None, None]  # a drift: every record differs
    if dim == 3:
        pos = np.concatenate([pos, rng.uniform(0, 4e-3, (R, P, 1))], -1)
    zero = (0.0,) * dim
    a = (6e-3, 0.0) + ((2e-3,) if dim == 3 else ())
    b = (9e-3, 0.0, 2e-3) if dim == 3 else None
    walls = (
        Cylinder(radius=1e-2, center=zero, inside=True),
        Cylinder(radius=2e-3, center=zero, inside=False, omega=3.0),
        Pin(a=a, b=b, radius=5e-4, omega=3.0),
        Pin(a=(-6e-3,) + (0.0,) * (dim - 1), radius=5e-4),
        PlaneWall(normal=(0.0,) * (dim - 1) + (1.0,), origin=(0.0,) * dim),
    )
    time = 0.1 * np.arange(1, R + 1)
    angle = np.mod(np.outer(time, [0.0, 3.0, 3.0, 0.0, 0.0]), 2 * np.pi)
    rec = {"_wall_origin": np.zeros((R, len(walls), dim)), "_wall_angle": angle}
    frames = {
        "time": time,
        "positions": pos,
        "velocities": rng.normal(0, 1e-3, (R, P, dim)),
        "strain": rng.uniform(0, 2, (R, P)),
        "pressure": rng.uniform(0, 50, (R, P)),
        "kinetic_energy": rng.uniform(0, 1, R),
    }
    with atomic_h5(path) as fh:
        g = fh.create_group("frames")
        for k, v in frames.items():
            g.create_dataset(k, data=v)
        radius = rng.uniform(2e-4, 4e-4, P)
        scene = SimpleNamespace(radius=radius, dim=dim, box=(2e-2,) * dim, periodic=(False,) * dim)
        write_particles(fh, scene)
        write_walls(fh, walls, wall_records(walls, rec))
    return {"walls": walls, "angle": angle, **frames}


@pytest.mark.parametrize("dim", [2, 3])
def test_pin_ends_per_record_are_the_rigid_rotation(tmp_path, dim):
    """/walls/2/a, b: the pin's t = 0 ends turned about the rotor axis (the origin) by the
    recorded angle; exact rotation, so agreement to rounding (1e-15 m on 1e-2 m)."""
    d = synthetic(tmp_path / "s.h5", dim)
    pin = d["walls"][2]
    with h5py.File(tmp_path / "s.h5") as fh:
        assert [fh["walls"][k].attrs["kind"] for k in sorted(fh["walls"], key=int)] == [
            "cylinder",
            "cylinder",
            "pin",
            "pin",
            "plane",
        ]
        for end, p0 in (("a", pin.a), ("b", pin.a if pin.b is None else pin.b)):
            got = fh[f"walls/2/{end}"][()]
            for r, th in enumerate(d["angle"][:, 2]):
                c, s = np.cos(th), np.sin(th)
                want = np.array([c * p0[0] - s * p0[1], s * p0[0] + c * p0[1], *p0[2:]])
                np.testing.assert_allclose(got[r], want, rtol=0, atol=1e-15)
        assert fh["walls/1"].attrs["omega"] == 3.0 and not fh["walls/1"].attrs["inside"]
        assert "angle" not in fh["walls/4"]  # planes do not turn


def _slab_select(ds: h5py.Dataset, text: str) -> np.ndarray:
    """Apply an XDMF hyperslab (3 rows: start, stride, count) to the dataset with NumPy."""
    start, stride, count = np.array(text.split(), int).reshape(3, ds.ndim)
    idx = tuple(slice(a, a + s * c, s) for a, s, c in zip(start, stride, count, strict=True))
    return ds[idx]


@pytest.mark.parametrize("dim", [2, 3])
def test_xdmf_references_every_record_by_hyperslab(tmp_path, dim):
    """Every HDF dataset the XDMF names exists with the stated dimensions, and grid r's
    hyperslabs select exactly record r (bitwise: the data is the file's, not a copy)."""
    d = synthetic(tmp_path / "run.h5", dim)
    out = xdmf.write_xdmf(tmp_path / "run.h5")
    assert out == tmp_path / "run.xdmf" and not list(tmp_path.glob("*.tmp-*"))
    root = ET.parse(out).getroot()
    grids = root.findall("./Domain/Grid/Grid")
    assert root.find("./Domain/Grid").get("CollectionType") == "Temporal"
    assert len(grids) == R
    with h5py.File(tmp_path / "run.h5") as fh:
        for item in root.iter("DataItem"):
            if item.get("Format") != "HDF":
                continue
            fname, dset = item.text.strip().split(":")
            assert (out.parent / fname).resolve() == (tmp_path / "run.h5").resolve()
            dims = tuple(int(n) for n in item.get("Dimensions").split())
            assert fh[dset].shape == dims
        for r, grid in enumerate(grids):
            assert float(grid.find("Time").get("Value")) == d["time"][r]
            topo = grid.find("Topology")
            assert topo.get("TopologyType") == "Polyvertex"
            assert int(topo.get("NumberOfElements")) == P
            sel, src = topo.find("DataItem").findall("DataItem")  # one vertex cell per particle
            np.testing.assert_array_equal(
                _slab_select(fh[src.text.split(":")[1]], sel.text), np.arange(P)
            )
            geo = grid.find("Geometry")
            assert geo.get("GeometryType") == ("XY" if dim == 2 else "XYZ")
            found = {"positions": geo.find("DataItem")}
            kinds = {}
            for att in grid.findall("Attribute"):
                found[att.get("Name")] = att.find("DataItem")
                kinds[att.get("Name")] = att.get("AttributeType")
            assert kinds == {
                "velocities": "Vector",
                "strain": "Scalar",
                "pressure": "Scalar",
                "radius": "Scalar",
            }  # kinetic_energy (R,) is not per particle
            for name, item in found.items():
                if name == "radius":
                    continue
                sel, src = item.findall("DataItem")
                assert item.get("ItemType") == "HyperSlab"
                want = d[name][r]
                assert tuple(int(n) for n in item.get("Dimensions").split()) == want.shape
                got = _slab_select(fh[src.text.split(":")[1]], sel.text)
                np.testing.assert_array_equal(got.reshape(want.shape), want)


def test_xdmf_of_a_file_without_frames_names_the_key(tmp_path):
    with atomic_h5(tmp_path / "x.h5") as fh:
        fh.create_dataset("frames/time", data=np.arange(3.0))
    with pytest.raises(ValueError, match="output.frames"):
        xdmf.write_xdmf(tmp_path / "x.h5")


def test_run_writes_radius_walls_and_xdmf(tmp_path):
    """``dem-jax run`` of the lattice creep scene with frames: /particles/radius from the scene,
    /walls per record (the platen gap equals the scene's own ``height`` record: the same
    numbers, so to rounding), an XDMF beside it with one grid per record."""
    small = ["lattice.counts=[3, 3, 3]", "time.duration=0.004", "time.record_every=50"]
    cfg = scenes.load_config("configs/lattice_creep.toml", small + ["output.frames=true"])
    out = tmp_path / "lat.h5"
    res = run_config(cfg, out=str(out))
    assert "_wall_origin" not in res["records"]
    with h5py.File(out) as fh:
        np.testing.assert_array_equal(fh["particles/radius"][()], res["sim"].scene.radius)
        n_rec = fh["frames/time"].shape[0]
        gap = fh["walls/1/origin"][:, -1] - fh["walls/0/origin"][:, -1]
        assert gap.shape == (n_rec,)
        np.testing.assert_allclose(gap, fh["frames/height"][()], rtol=1e-15, atol=0)
        assert fh["walls/0"].attrs["kind"] == "plane"
    root = ET.parse(tmp_path / "lat.xdmf").getroot()
    assert len(root.findall("./Domain/Grid/Grid")) == n_rec


def test_remove_stale_removes_only_our_xdmf(tmp_path):
    """A run without frames removes the XDMF an earlier run wrote (driver.run_config), never a
    file of the same name that dem-jax did not write."""
    synthetic(tmp_path / "run.h5", 2)
    ours = xdmf.write_xdmf(tmp_path / "run.h5")
    foreign = tmp_path / "other.xdmf"
    foreign.write_text('<?xml version="1.0" ?>\n<Xdmf Version="3.0"><Domain/></Xdmf>\n')
    assert not xdmf.remove_stale(foreign) and foreign.exists()
    assert xdmf.remove_stale(ours) and not ours.exists()


def _png_size(path: Path) -> tuple[int, int]:
    with open(path, "rb") as f:
        head = f.read(24)
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", head[16:24])


@pytest.mark.parametrize("dim", [2, 3])
def test_render_writes_pngs_of_the_figure_size(tmp_path, dim):
    pytest.importorskip("matplotlib")
    from dem_jax.render import render

    synthetic(tmp_path / "run.h5", dim)
    paths = render(tmp_path / "run.h5", "strain", "0,-1", out_dir=tmp_path / "png", dpi=50)
    assert [p.name for p in paths] == [f"run_strain_{r:05d}.png" for r in (0, R - 1)]
    for p in paths:
        assert _png_size(p) == (320, 280)  # figsize 6.4 x 5.6 in at 50 dpi
    assert not list((tmp_path / "png").glob("*.tmp-*"))


def test_slab_of_a_3d_frame(tmp_path):
    """The 3D section keeps exactly the centres with |z - mid| < width / 2 (mid: the middle of
    the extent, or the given plane), and the PNG title's count follows it."""
    pytest.importorskip("matplotlib")
    from dem_jax.render import render, slab_mask

    d = synthetic(tmp_path / "run.h5", 3)
    z = d["positions"][-1][:, 2]
    mask, mid = slab_mask(d["positions"][-1], 2, 1e-3)
    assert mid == pytest.approx(0.5 * (z.min() + z.max()), rel=1e-15)
    np.testing.assert_array_equal(mask, np.abs(z - mid) < 5e-4)
    mask, mid = slab_mask(d["positions"][-1], 2, 1e-3, at=1e-3)
    assert mid == 1e-3 and np.array_equal(mask, np.abs(z - 1e-3) < 5e-4)
    assert 0 < mask.sum() < P  # the synthetic z spread (4 mm) is wider than the slab
    with pytest.raises(ValueError, match="--slab"):
        render(tmp_path / "run.h5", slab=-1.0)


def test_render_unknown_colour_lists_the_available_ones(tmp_path):
    pytest.importorskip("matplotlib")
    from dem_jax.render import render
    from dem_jax_cli import main

    synthetic(tmp_path / "run.h5", 2)
    msg = "available: speed, pressure, strain, velocities"
    with pytest.raises(ValueError, match=msg):
        render(tmp_path / "run.h5", "kinetic_energy")
    assert main(["render", str(tmp_path / "run.h5"), "--color", "torque"]) == 2
    with pytest.raises(ValueError, match="4 records"):
        render(tmp_path / "run.h5", "speed", "0,7")
    assert not list(tmp_path.glob("*.png"))
    assert os.path.exists(tmp_path / "run.h5")
