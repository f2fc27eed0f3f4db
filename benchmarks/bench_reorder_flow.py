"""Renumbering in a flowing scene: the pin machine with ``neighbors.reorder`` off and on.

The pins mix the particles, so the numbering the filling starts in (cell order,
:func:`dem_jax.space.spatial_order`) decays during a run. This script runs the scene's own
rollout (its measures, one record every ``time.record_every`` steps) for ``--duration`` s with
``neighbors.reorder = false`` and ``true``, both compiled first, the runs interleaved, and
reports per run the best time per step and the order of the storage at the end: the median
index distance ``|i - j|`` of the listed pairs (for ``true``, of the storage the last block
started from, i.e. after a renumbering), and the mean drive torque over the second half of
the run with the standard deviation of its records.

Each setting runs from the filling as numbered and from ``--shuffles`` random renumberings of
it: the same physics. A flowing packing is chaotic: runs that sum each particle's slots in
different orders start to differ in the last bit, and the difference grows to whole radii over
a revolution (printed: the largest final position difference from the first run, in radii).
So the physics of the two settings is compared statistically, by the torque, against the
spread that renumbering the start alone gives.

Usage:
    python benchmarks/bench_reorder_flow.py --duration 1.0 --repeats 1 --shuffles 2
    python benchmarks/bench_reorder_flow.py --config pin_machine --set particles.radius=1e-3

Prints one JSON line per setting; ``--md FILE`` also appends a table to FILE.
"""

from __future__ import annotations

import argparse
import datetime
import json
import shlex
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import loadavg, machine_info  # noqa: E402


def spread(system) -> float:
    """Median ``|i - j|`` over the listed pairs of ``system``'s neighbour list."""
    import numpy as np

    idx = np.asarray(system.nbrs.idx)
    i = np.broadcast_to(np.arange(len(idx))[:, None], idx.shape)
    return float(np.median(np.abs(idx - i)[idx < len(idx)]))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="pin_machine", help="shipped config name")
    ap.add_argument("--duration", type=float, default=1.0, help="s of simulated time")
    ap.add_argument("--repeats", type=int, default=1, help="timed runs of each (best kept)")
    ap.add_argument("--shuffles", type=int, default=2, help="random renumberings of the start")
    ap.add_argument("--set", nargs="*", default=[], help="more overrides KEY.PATH=VALUE")
    ap.add_argument("--md", type=Path, default=None, help="append a markdown table here")
    a = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from dem_jax import reorder, scenes
    from dem_jax.config import apply_overrides, shipped
    from dem_jax.rollout import make_rollout

    def permutation(setup, seed):
        n = setup.sim.scene.n
        return np.arange(n) if seed is None else np.random.default_rng(seed).permutation(n)

    def shuffled(setup, seed):
        s0 = setup.system
        if seed is None:
            return s0
        perm = permutation(setup, seed)
        bodies = type(s0.particles)(*(np.asarray(x)[perm] for x in s0.particles))
        pos, vel = np.asarray(s0.pos)[perm], np.asarray(s0.vel)[perm]
        s = setup.sim.init(pos, vel, setup.material, particles=bodies)
        return s._replace(walls=s0.walls)

    start, load0 = datetime.datetime.now(datetime.UTC), loadavg()
    runs = []  # (setting, start seed, setup, compiled, system)
    for on in (False, True):
        raw = shipped(a.config)
        over = [f"time.duration={a.duration}", f"neighbors.reorder={str(on).lower()}"] + a.set
        setup = scenes.build(scenes.resolve_config(apply_overrides(raw, over)))
        n_rec = setup.steps // setup.record_every
        fn = jax.jit(make_rollout(setup.sim, setup.measure, setup.record_every, n_rec))
        prog = fn.lower(setup.material, setup.system).compile()
        for seed in [None] + list(range(1, a.shuffles + 1)):
            runs.append((on, seed, setup, prog, shuffled(setup, seed)))
    best, out = {}, {}
    for _ in range(a.repeats):
        for k, (_, _, setup, prog, system) in enumerate(runs):
            t0 = time.perf_counter()
            final, rec = jax.block_until_ready(prog(setup.material, system))
            best[k] = min(best.get(k, float("inf")), time.perf_counter() - t0)
            t = np.asarray(rec["time"])
            out[k] = (final, np.asarray(rec["torque"])[t >= 0.5 * t[-1]])

    def filled_ids(k):  # final positions in the ids of the filling
        back = np.empty_like(np.asarray(out[k][0].pos))
        back[permutation(runs[k][2], runs[k][1])] = np.asarray(out[k][0].pos)
        return back

    first = filled_ids(0)
    r_mean = float(np.mean(runs[0][2].sim.scene.radius))
    rows = []
    for k, (on, seed, setup, _, system) in enumerate(runs):
        final, tq = out[k]
        stored = reorder.in_cell_order(setup.sim.scene, final) if on else final
        rows.append(
            {
                "config": a.config,
                "reorder": on,
                "start": "as filled" if seed is None else f"shuffled (seed {seed})",
                "particles": setup.sim.scene.n,
                "steps": setup.steps,
                "ms_per_step": 1e3 * best[k] / setup.steps,
                "spread_start": spread(system),
                "spread_end": spread(stored),
                "builds": int(final.nbrs.n_builds),
                "torque_mean": float(np.mean(tq)),
                "torque_std": float(np.std(tq)),
                "pos_diff_radii": float(np.max(np.abs(filled_ids(k) - first))) / r_mean,
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    if a.md is None:
        return
    info = machine_info()
    lines = [
        "",
        f"Generated by `python benchmarks/bench_reorder_flow.py {shlex.join(sys.argv[1:])}` on "
        f"{start.isoformat(timespec='seconds')}; load average at start {load0}, at end "
        f"{loadavg()}; nproc = {info['nproc']}, CPU: {info['cpu']}, jax {info['jax']} "
        f"({info['backend']}).",
        "",
        "| config | particles | steps | reorder | start | ms/step | median pair index distance, "
        "start -> end | rebuilds | drive torque, 2nd half (N m) | final positions differ by |",
        "|---|---:|---:|---|---|---:|---|---:|---|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['config']} | {r['particles']} | {r['steps']} | {str(r['reorder']).lower()} | "
            f"{r['start']} | {r['ms_per_step']:.3f} | {r['spread_start']:.0f} -> "
            f"{r['spread_end']:.0f} | {r['builds']} | {r['torque_mean']:.4g} +- "
            f"{r['torque_std']:.2g} | {r['pos_diff_radii']:.1e} R |"
        )
    mean = {on: np.mean([r["torque_mean"] for r in rows if r["reorder"] == on]) for on in (0, 1)}
    lines += ["", f"Mean torque over the starts: false {mean[0]:.4g}, true {mean[1]:.4g} N m."]
    with open(a.md, "a") as fh:
        fh.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
