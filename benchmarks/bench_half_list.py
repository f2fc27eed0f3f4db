"""Half neighbour lists against full lists: the benchmark lattice with ``neighbors.pairs``
``"full"`` and ``"half"``, one compiled rollout each, timed interleaved.

A full list evaluates every pair from both sides (each particle sums its own slots, no
scatter); a half list (``dem_jax.neighbors``, ``NeighborList.rev``) evaluates each pair once,
on ``ceil(capacity / 2)`` slots, and gathers the reaction (force, and the torque of the
partner's lever arm) from the owner's slot. Both runs start from the same state and must end
with the same mean normal force (to round-off). Also reported: XLA's loop body of each
(kernels, MB written and read per step; benchmarks/bench_engine.py's HLO analysis).

Usage:
    python benchmarks/bench_half_list.py --sizes 10 16 30 46 --steps 500 500 100 50 --repeats 5

Prints one JSON line per size and dtype; ``--md FILE`` also appends a table to FILE.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def measure(n: int, steps: int, repeats: int, dtype: str) -> dict:
    import jax
    import numpy as np
    from bench_engine import analyse_hlo

    from dem_jax import scenes
    from dem_jax.bench import bench_config
    from dem_jax.rollout import make_rollout

    dt = np.float64 if dtype == "float64" else np.float32
    runs = {}
    for pairs in ("full", "half"):
        cfg = bench_config(n=n, steps=steps, overrides=[f"neighbors.pairs={pairs}"])
        setup = scenes.build(cfg, dtype=dt)
        fn = jax.jit(make_rollout(setup.sim, setup.measure, steps, 1))
        compiled = fn.lower(setup.material, setup.system).compile()
        hlo = analyse_hlo(
            compiled.as_text(), steps, setup.sim.scene.n, setup.system.nbrs.idx.shape[1]
        )
        runs[pairs] = dict(fn=compiled, setup=setup, hlo=hlo["body"], best=float("inf"))
    for _ in range(repeats):  # interleaved: the machine's load drifts
        for r in runs.values():
            t0 = time.perf_counter()
            _, rec = jax.block_until_ready(r["fn"](r["setup"].material, r["setup"].system))
            r["best"] = min(r["best"], time.perf_counter() - t0)
            r["force"] = float(rec["mean_normal_force"][-1])
            r["contacts"] = int(rec["contacts"][-1])
    p = runs["full"]["setup"].sim.scene.n
    out = {"n": n, "particles": p, "steps": steps, "dtype": dtype}
    for name, r in runs.items():
        body = r["hlo"]
        out[f"{name}_slots"] = int(r["setup"].system.nbrs.idx.shape[1])
        out[f"{name}_s"] = r["best"]
        out[f"{name}_particle_steps_per_s"] = p * steps / r["best"]
        out[f"{name}_kernels"] = int(sum(body["top"].values()))
        out[f"{name}_mb_per_step"] = (body["out_bytes"] + body["fusion_in_bytes"]) / 1e6
        out[f"{name}_contacts"] = r["contacts"]
    out["full_over_half"] = runs["full"]["best"] / runs["half"]["best"]
    f0 = runs["full"]["force"]
    out["force_rel_diff"] = abs(runs["half"]["force"] - f0) / abs(f0)
    return out


def main(argv=None):
    from machine import size_sweep

    a, rows, provenance = size_sweep(
        __doc__.split("\n\n")[0], "bench_half_list.py", measure, argv, steps=500, repeats=5
    )
    if provenance is None:
        return
    lines = [
        "",
        provenance + f" Best of {a.repeats} interleaved calls of each compiled rollout.",
        "",
        "| particles | steps | dtype | slots full / half | full p-steps/s | half p-steps/s "
        "| full / half time | kernels full / half | MB per step full / half | force rel. diff |",
        "|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['particles']} | {r['steps']} | {r['dtype']} | {r['full_slots']} / "
            f"{r['half_slots']} | {r['full_particle_steps_per_s']:.3g} | "
            f"{r['half_particle_steps_per_s']:.3g} | {r['full_over_half']:.2f} | "
            f"{r['full_kernels']} / {r['half_kernels']} | {r['full_mb_per_step']:.1f} / "
            f"{r['half_mb_per_step']:.1f} | {r['force_rel_diff']:.1e} |"
        )
    with open(a.md, "a") as fh:
        fh.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
