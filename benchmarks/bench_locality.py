"""What particle order costs: the benchmark lattice in its lattice order against the same
particles in a random order.

The lattice of ``dem-jax bench lattice`` is built in lattice order (x-major), so a particle's
six partners are at index offsets +-1, +-n and +-n^2: neighbour gathers read memory close to
the particle's own. A random packing (:mod:`dem_jax.packing`, random sequential addition) has no
such order. This script permutes the particles of the lattice with a seeded random permutation
(the same scene, the same physics: the mean normal force after the run agrees to round-off)
and times both orders with one compiled rollout, interleaved, the best of ``--repeats``.
``ordered / shuffled`` is the speed-up a reorder along a space-filling curve could bring to a
randomly ordered scene of that size.

Usage:
    python benchmarks/bench_locality.py --sizes 10 16 30 46 --steps 200 30 --repeats 3

Prints one JSON line per size; ``--md FILE`` also appends a table to FILE.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def measure(n: int, steps: int, repeats: int, dtype: str) -> dict:
    import jax
    import numpy as np

    from dem_jax import scenes
    from dem_jax.bench import bench_config
    from dem_jax.rollout import make_rollout

    dt = np.float64 if dtype == "float64" else np.float32
    setup = scenes.build(bench_config(n=n, steps=steps), dtype=dt)
    s0 = setup.system
    perm = np.random.default_rng(1).permutation(setup.sim.scene.n)
    shuffled = setup.sim.init(np.asarray(s0.pos)[perm], np.asarray(s0.vel)[perm], setup.material)
    fn = jax.jit(make_rollout(setup.sim, setup.measure, steps, 1))
    compiled = fn.lower(setup.material, s0).compile()
    best, force = {}, {}
    for _ in range(repeats):  # interleaved: the machine's load drifts
        for name, system in (("ordered", s0), ("shuffled", shuffled)):
            t0 = time.perf_counter()
            _, rec = jax.block_until_ready(compiled(setup.material, system))
            best[name] = min(best.get(name, float("inf")), time.perf_counter() - t0)
            force[name] = float(rec["mean_normal_force"][-1])
    p = setup.sim.scene.n
    return {
        "n": n,
        "particles": p,
        "steps": steps,
        "dtype": dtype,
        "ordered_s": best["ordered"],
        "shuffled_s": best["shuffled"],
        "ordered_particle_steps_per_s": p * steps / best["ordered"],
        "shuffled_particle_steps_per_s": p * steps / best["shuffled"],
        "shuffled_over_ordered": best["shuffled"] / best["ordered"],
        "force_rel_diff": abs(force["shuffled"] - force["ordered"]) / abs(force["ordered"]),
    }


def main(argv=None):
    from machine import size_sweep

    a, rows, provenance = size_sweep(
        __doc__.split("\n\n")[0], "bench_locality.py", measure, argv, steps=200, repeats=3
    )
    if provenance is None:
        return
    lines = [
        "",
        provenance,
        "",
        "| particles | steps | dtype | ordered p-steps/s | shuffled p-steps/s "
        "| shuffled / ordered time | force rel. diff |",
        "|---:|---:|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['particles']} | {r['steps']} | {r['dtype']} | "
            f"{r['ordered_particle_steps_per_s']:.3g} | {r['shuffled_particle_steps_per_s']:.3g} "
            f"| {r['shuffled_over_ordered']:.2f} | {r['force_rel_diff']:.1e} |"
        )
    with open(a.md, "a") as fh:
        fh.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
