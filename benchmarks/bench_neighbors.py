"""Time one neighbour-list build (jitted, steady state, best of 5) for 2D/3D scenes.

Usage: PYTHONPATH=. python benchmarks/bench_neighbors.py [--n 20] [--repeat 30] [--float32]

Scenes, all periodic, radius R = 0.5 m, skin 0.1 R, capacity 12 slots:
  lattice: simple cubic (square) lattice, spacing 2R, jitter 0.01 R, ids shuffled
  random:  polydisperse (R in [0.8, 1] * 0.5 m) uniformly at random, packing fraction 0.3
Columns: cells per axis, C = cell_capacity (particles read per strip, auto-sized), K =
candidates per particle (3^(dim-1) strips x C), ms per build, ms per update that does not
rebuild (the displacement check alone; includes the ~0.1 ms dispatch of a jitted call).

Results on the 2-core development machine (shared with other jobs: load average ~6, so
these are upper bounds; the machine also switches between two speeds ~1.8x apart):

  scene    dim     P    grid      C    K  build ms (f64)  build ms (f32)  update ms
  lattice    3  8000  19x19x38   17  153       3.5             2.9           0.21
  random     3  8000  20x20x41   17  153       3.8-4.5         3.5           0.22
  lattice    2  6400  76x152     10   30       1.7             1.7           0.14
  random     2  6400  111x222    11   33       1.6             1.5           0.15

For scale, first versions of the same search measured on this machine: 27 cells x fixed cell
capacity + row gathers + top_k: 32 ms; + 1-D gathers and bit-packed selection: 19 ms.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from dem_jax.neighbors import neighbor_list


def scene(kind: str, n: int, dim: int, rng):
    r = 0.5
    if kind == "lattice":
        g = np.stack(np.meshgrid(*[np.arange(n)] * dim, indexing="ij"), -1).reshape(-1, dim)
        pos = (g + 0.5) * 2 * r + rng.normal(0, 0.01 * r, g.shape)
        rad = np.full(len(pos), r)
        box = np.full(dim, n * 2 * r)
    else:
        p = n**dim
        rad = rng.uniform(0.8, 1.0, p) * r
        vol = np.sum(4 / 3 * np.pi * rad**3) if dim == 3 else np.sum(np.pi * rad**2)
        side = (vol / 0.3) ** (1 / dim)
        box = np.full(dim, side)
        pos = rng.uniform(0, side, (p, dim))
    perm = rng.permutation(len(pos))
    return pos[perm], rad[perm], box, r


def best_ms(fn, args, repeat, rounds=5):
    out = fn(*args)
    jax.block_until_ready(out)
    best = np.inf
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(repeat):
            out = fn(*args)
        jax.block_until_ready(out)
        best = min(best, (time.perf_counter() - t0) / repeat)
    return best * 1e3


def time_build(fns, pos, rad, repeat):
    """Best-of-5 ms per build (fns.build is jitted by the factory), and the list."""
    nl = fns.allocate(pos, rad)
    return best_ms(fns.build, (pos, rad, nl), repeat), nl


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=20, help="particles per axis (3D: n^3)")
    ap.add_argument("--repeat", type=int, default=30)
    ap.add_argument("--float32", action="store_true")
    ap.add_argument("--capacity", type=int, default=12)
    args = ap.parse_args()
    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    dtype = jnp.float32 if args.float32 else jnp.float64
    rng = np.random.default_rng(0)
    print(
        f"{'scene':10s} {'dim':>3s} {'P':>7s} {'grid':>14s} {'C':>3s} {'K':>4s} {'build ms':>9s}"
        f" {'update ms':>9s}"
    )
    for dim, n in [(3, args.n), (2, args.n * 4)]:
        for kind in ("lattice", "random"):
            pos, rad, box, r = scene(kind, n, dim, rng)
            pos = jnp.asarray(pos, dtype)
            rad = jnp.asarray(rad, dtype)
            fns = neighbor_list(box, (True,) * dim, args.capacity, 0.1 * r, r)
            ms, nl = time_build(fns, pos, rad, args.repeat)
            ms_up = best_ms(fns.update, (pos, rad, nl), args.repeat)  # no rebuild: the check
            k = 3 ** (dim - 1) * nl.cell_capacity
            grid = "x".join(map(str, nl.grid))
            print(
                f"{kind:10s} {dim:3d} {len(pos):7d} {grid:>14s} {nl.cell_capacity:3d} {k:4d} "
                f"{ms:9.2f} {ms_up:9.3f}   max_count={int(nl.max_count)}"
            )


if __name__ == "__main__":
    main()
