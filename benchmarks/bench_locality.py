"""What particle order costs: the benchmark lattice in its lattice order against the same
particles in a random order.

The lattice of ``dem-jax bench lattice`` is built in lattice order (x-major), so a particle's
six partners are at index offsets +-1, +-n and +-n^2: neighbour gathers read memory close to
the particle's own. A random packing (:mod:`dem_jax.packing`, random sequential addition) has no
such order. This script permutes the particles of the lattice with a seeded random permutation
(the same scene, the same physics: the mean normal force after the run agrees to round-off)
and times both orders with one compiled rollout, interleaved, the best of ``--repeats``.
``shuffled / ordered`` is what a random numbering costs at that size. ``renumbered`` runs the
shuffled particles with ``neighbors.reorder`` (``Scene.reorder``, :mod:`dem_jax.reorder`): the
rollout puts them in cell order at the start of its block and hands the final state back in
user order, both included in its time; ``renumbered / ordered`` is what is left of the cost.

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
    import jax.numpy as jnp
    import numpy as np

    from dem_jax import scenes
    from dem_jax.bench import bench_config
    from dem_jax.rollout import make_rollout
    from dem_jax.simulate import make_simulation

    dt = np.float64 if dtype == "float64" else np.float32
    setup = scenes.build(bench_config(n=n, steps=steps), dtype=dt)
    s0 = setup.system
    perm = np.random.default_rng(1).permutation(setup.sim.scene.n)
    shuffled = setup.sim.init(np.asarray(s0.pos)[perm], np.asarray(s0.vel)[perm], setup.material)
    fn = jax.jit(make_rollout(setup.sim, setup.measure, steps, 1))
    compiled = fn.lower(setup.material, s0).compile()
    sim_r = make_simulation(setup.sim.scene.replace(reorder=True))
    renumbered = shuffled._replace(order=jnp.arange(setup.sim.scene.n, dtype=jnp.int32))
    fn_r = jax.jit(make_rollout(sim_r, setup.measure, steps, 1))
    compiled_r = fn_r.lower(setup.material, renumbered).compile()
    runs = (("ordered", compiled, s0), ("shuffled", compiled, shuffled))
    runs += (("renumbered", compiled_r, renumbered),)
    best, force = {}, {}
    for _ in range(repeats):  # interleaved: the machine's load drifts
        for name, prog, system in runs:
            t0 = time.perf_counter()
            _, rec = jax.block_until_ready(prog(setup.material, system))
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
        "renumbered_s": best["renumbered"],
        "shuffled_over_ordered": best["shuffled"] / best["ordered"],
        "renumbered_over_ordered": best["renumbered"] / best["ordered"],
        "force_rel_diff": max(
            abs(force[k] - force["ordered"]) / abs(force["ordered"])
            for k in ("shuffled", "renumbered")
        ),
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
        "| shuffled / ordered time | renumbered / ordered time | force rel. diff |",
        "|---:|---:|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['particles']} | {r['steps']} | {r['dtype']} | "
            f"{r['ordered_particle_steps_per_s']:.3g} | {r['shuffled_particle_steps_per_s']:.3g} "
            f"| {r['shuffled_over_ordered']:.2f} | {r['renumbered_over_ordered']:.2f} "
            f"| {r['force_rel_diff']:.1e} |"
        )
    with open(a.md, "a") as fh:
        fh.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
