"""Read a run's XDMF file with VTK's XDMF reader (vtkXdmfReader: ParaView's "XDMF Reader") and
check that every time step gives what the HDF5 file holds for that record.

    pip install vtk h5py numpy        # vtk is not a dependency of dem-jax
    python docs/check_xdmf_vtk.py RUN.xdmf
    python docs/check_xdmf_vtk.py RUN.member-1.xdmf   # member 1 of an ensemble file RUN.h5

Per step: points = /frames/positions[r] (2D: z = 0), one vertex cell per particle, every
point array equal to its /frames dataset at r (2D vectors: a zero third component) or to
/particles/radius. Prints one line per step; exits 1 on the first mismatch.
"""

import sys
from pathlib import Path

import h5py
import numpy as np
from vtkmodules.util.numpy_support import vtk_to_numpy
from vtkmodules.vtkCommonExecutionModel import vtkStreamingDemandDrivenPipeline
from vtkmodules.vtkIOXdmf2 import vtkXdmfReader


def main(path: str) -> int:
    import vtkmodules

    reader = vtkXdmfReader()
    reader.SetFileName(path)
    reader.UpdateInformation()
    info = reader.GetOutputInformation(0)
    steps = info.Get(vtkStreamingDemandDrivenPipeline.TIME_STEPS())
    stem, _, member = Path(path).stem.partition(".member-")
    fh = h5py.File(Path(path).with_name(stem + ".h5"), "r")
    pick = (lambda ds: ds[int(member)]) if member else (lambda ds: ds[()])
    frames = {k: pick(v) for k, v in fh["frames"].items()}
    particles = {k: pick(v) if v.ndim == 2 else v[()] for k, v in fh["particles"].items()}
    print(f"VTK {vtkmodules.__version__}: {len(steps)} time steps")
    if not np.allclose(steps, frames["time"], rtol=1e-15, atol=0):
        print("time values differ from /frames/time")
        return 1
    for r, t in enumerate(steps):
        reader.UpdateTimeStep(t)
        grid = reader.GetOutputDataObject(0)
        pts = vtk_to_numpy(grid.GetPoints().GetData())
        ref = frames["positions"][r]
        n, d = ref.shape
        ok = pts.shape == (n, 3) and np.array_equal(pts[:, :d], ref)
        ok &= d == 3 or not np.any(pts[:, 2])
        ok &= grid.GetNumberOfCells() == n  # one vertex cell per particle, cell i = point i
        conn = vtk_to_numpy(grid.GetCells().GetConnectivityArray())
        ok &= np.array_equal(conn, np.arange(n))
        pd = grid.GetPointData()
        arrays = {}
        for i in range(pd.GetNumberOfArrays()):
            name, a = pd.GetArrayName(i), vtk_to_numpy(pd.GetArray(i))
            src = frames[name][r] if name in frames else particles[name]
            if src.ndim == 2:  # vectors: 3 components, the file's d first
                same = a.shape == (n, 3) and np.array_equal(a[:, :d], src)
                same &= d == 3 or not np.any(a[:, 2])
            else:
                same = np.array_equal(a, src)
            arrays[name] = a.shape
            ok &= bool(same)
        print(
            f"step {r}: t = {t:.6g} s, {grid.GetClassName()}, {len(pts)} points, {arrays}: "
            f"{'matches' if ok else 'MISMATCH'}"
        )
        if not ok:
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
