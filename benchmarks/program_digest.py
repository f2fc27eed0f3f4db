"""Digests of the lowered program and of the results of a few float64 default scenes, to check
that two engine trees compile and compute the same thing bitwise.

For each scene: the SHA-256 of the lowered rollout (``jax.jit(...).lower(...).as_text()``,
StableHLO without source locations) and of the bytes of every leaf of the final system and
the records. Run it once per tree and diff the output, e.g. for the compensated-positions
change (off in float64, so the program must be the old one):

    git archive b0f2f67 | tar -x -C /tmp/base
    PYTHONPATH=/tmp/base python benchmarks/program_digest.py > /tmp/base.json
    PYTHONPATH=. python benchmarks/program_digest.py > /tmp/new.json
    diff /tmp/base.json /tmp/new.json && echo identical

``--creep-test`` adds a 60-disc 2D creep test (builds a packing: ~1 min more).
"""

from __future__ import annotations

import argparse
import hashlib
import json

import jax
import numpy as np


def cases(creep_test: bool) -> dict:
    from dem_jax import scenes
    from dem_jax.bench import bench_config

    column = [
        "scene.dim=2",
        "lattice.counts=[2, 8]",
        "lattice.gap=0.2",
        "neighbors.capacity=2",
        "time.record_every=500",
        "time.steps=2000",
    ]
    out = {
        "lattice_column_2d": lambda: scenes.load_config("configs/lattice_creep.toml", column),
        "lattice_creep_3d": lambda: scenes.load_config(
            "configs/lattice_creep.toml", ["time.steps=1000"]
        ),
        "lattice_bench_n6": lambda: bench_config(n=6, steps=200),
    }
    if creep_test:
        out["creep_test_2d_60"] = lambda: scenes.load_config(
            "configs/creep_test.toml",
            [
                "scene.dim=2",
                "packing.n_particles=60",
                "load.stress=25",
                "time.steps=500",
                "time.record_every=250",
            ],
        )
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--creep-test", action="store_true")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    from dem_jax import scenes
    from dem_jax.rollout import make_rollout

    out = {}
    for name, make in cases(args.creep_test).items():
        cfg = make()
        s = scenes.build(cfg)
        every = cfg["time"]["record_every"]
        fn = jax.jit(make_rollout(s.sim, s.measure, every, s.steps // every))
        text = fn.lower(s.material, s.system).as_text()
        leaves = jax.tree_util.tree_leaves(fn(s.material, s.system))
        h = hashlib.sha256()
        for x in leaves:
            h.update(np.asarray(x).tobytes())
        out[name] = {
            "program_sha256": hashlib.sha256(text.encode()).hexdigest(),
            "results_sha256": h.hexdigest(),
            "leaves": len(leaves),
        }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
