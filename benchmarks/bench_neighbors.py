"""Time one neighbour-list build (jit, steady state) for a few 2D/3D scenes.

Usage: python benchmarks/bench_neighbors.py [--n 20] [--repeat 30] [--float32]

Scenes (3D unless noted), all periodic, radius R = 0.5 mm-free units (m), skin 0.1 R:
  lattice:  simple cubic lattice n^3 (spacing 2R, jitter 0.01 R), ids shuffled
  random:   n^3 polydisperse spheres (R in [0.8, 1.0] * 0.5) at random, packing fraction ~0.3
Prints ms per build and the candidate count per particle (stencil cells x cell capacity).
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


def time_build(fns, pos, rad, repeat):
    nl = fns.allocate(pos, rad)
    build = jax.jit(fns.build)
    out = build(pos, rad, nl)
    jax.block_until_ready(out)
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(repeat):
            out = build(pos, rad, nl)
        jax.block_until_ready(out)
        best = min(best, (time.perf_counter() - t0) / repeat)
    return best * 1e3, nl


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
    print(f"{'scene':10s} {'dim':>3s} {'P':>7s} {'grid':>14s} {'C':>3s} {'K':>4s} {'ms':>8s}")
    for dim, n in [(3, args.n), (2, args.n * 4)]:
        for kind in ("lattice", "random"):
            pos, rad, box, r = scene(kind, n, dim, rng)
            pos = jnp.asarray(pos, dtype)
            rad = jnp.asarray(rad, dtype)
            fns = neighbor_list(box, (True,) * dim, args.capacity, 0.1 * r, r)
            ms, nl = time_build(fns, pos, rad, args.repeat)
            k = 3 ** (dim - 1) * nl.cell_capacity
            grid = "x".join(map(str, nl.grid))
            print(
                f"{kind:10s} {dim:3d} {len(pos):7d} {grid:>14s} {nl.cell_capacity:3d} {k:4d} "
                f"{ms:8.2f}   max_count={int(nl.max_count)}"
            )


if __name__ == "__main__":
    main()
