"""Interleaved A/B of the explicit step time of shipped scenes between two source trees.

For each round and each tree a fresh process (persistent cache off) builds the scene, compiles
one jitted rollout of ``--steps`` steps and times it ``--repeats`` times (compile excluded); the
best time per step is printed with a digest of the final positions (equal when the two trees
compute the same numbers). The creep test's packing is made once and shared through a pickle,
so both trees run the same sample and no round pays for the packing.

    git archive 0edcc23 | tar -x -C /tmp/base
    python benchmarks/ab_step.py /tmp/base . --rounds 3

Scenes: ``configs/creep_test.toml`` (as shipped: 400 spheres) and ``configs/lattice_creep.toml``
(as shipped), float64.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

SCENES = {"creep_test": "configs/creep_test.toml", "lattice": "configs/lattice_creep.toml"}

WORKER = r"""
import hashlib, json, pickle, sys, time
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
from dem_jax import scenes
from dem_jax.rollout import make_rollout
name, path, steps, repeats, pk_path = sys.argv[1:6]
steps, repeats = int(steps), int(repeats)
cfg = scenes.load_config(path, [])
if name == "creep_test":
    from dem_jax.scenes import creep_test
    with open(pk_path, "rb") as fh:
        st = creep_test.build(cfg, packing=pickle.load(fh))
else:
    st = scenes.build(cfg)
roll = jax.jit(make_rollout(st.sim, lambda m, s: s.time, steps, 1))
sys_, _ = roll(st.material, st.system)
jax.block_until_ready(sys_.pos)
best = float("inf")
for _ in range(repeats):
    t0 = time.perf_counter()
    out, _ = roll(st.material, st.system)
    jax.block_until_ready(out.pos)
    best = min(best, time.perf_counter() - t0)
digest = hashlib.sha256(np.asarray(out.pos).tobytes()).hexdigest()[:12]
print(json.dumps({"n": st.sim.scene.n, "s_per_step": best / steps, "pos": digest}))
"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--scenes", nargs="+", default=list(SCENES))
    args = ap.parse_args(argv)
    trees = [os.path.realpath(args.a), os.path.realpath(args.b)]
    env = dict(os.environ, DEM_JAX_CACHE_DIR="off")
    pk_path = os.path.join(tempfile.gettempdir(), "ab_step_packing.pkl")
    if "creep_test" in args.scenes and not os.path.exists(pk_path):
        code = (
            "import pickle, sys; from dem_jax import scenes; from dem_jax.scenes import "
            "creep_test; cfg = scenes.load_config(sys.argv[1], []); "
            "pickle.dump(creep_test.packing_from_cfg(cfg), open(sys.argv[2], 'wb'))"
        )
        subprocess.run(
            [sys.executable, "-c", code, os.path.join(trees[0], SCENES["creep_test"]), pk_path],
            check=True,
            env=dict(env, PYTHONPATH=trees[0]),
            cwd=trees[0],
        )
    print("load:", os.getloadavg())
    rows = []
    for r in range(args.rounds):
        for name in args.scenes:
            for t in trees:
                out = subprocess.run(
                    [sys.executable, "-c", WORKER, name, SCENES[name], str(args.steps),
                     str(args.repeats), pk_path],
                    check=True, capture_output=True, text=True, cwd=t,
                    env=dict(env, PYTHONPATH=t),
                )  # fmt: skip
                d = json.loads(out.stdout.strip().splitlines()[-1])
                rows.append({"round": r, "scene": name, "tree": t, **d})
                print(json.dumps(rows[-1]), flush=True)
    print("load:", os.getloadavg())
    for name in args.scenes:
        best = {t: min(x["s_per_step"] for x in rows if x["scene"] == name and x["tree"] == t)
                for t in trees}  # fmt: skip
        print(
            f"{name}: best s/step A {best[trees[0]]:.4g}, B {best[trees[1]]:.4g}, "
            f"B/A {best[trees[1]] / best[trees[0]]:.3f}"
        )


if __name__ == "__main__":
    main()
