"""XLA's cost analysis of one step of the benchmark lattice against its reverse-mode step.

Compiles ``sim.step`` and ``jax.grad`` of a scalar of the stepped state (with respect to the
material and the state) for the benchmark lattice at ``--n`` (n^3 spheres, full physics) and
prints XLA's own estimate of flops and bytes accessed and the op counts of each compiled
program. A step-level view of where the backward pass of ``dem-jax bench lattice --grad``
spends its traffic (no timing: the numbers are the compiler's, independent of the load).

Usage:
    python benchmarks/grad_step_cost.py --n 10
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=10)
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    from dem_jax import scenes
    from dem_jax.config import shipped
    from dem_jax.simulate import prepare

    raw = shipped("lattice_bench")
    raw["lattice"]["n"] = args.n
    raw["time"]["steps"] = raw["time"]["record_every"] = 10
    setup = scenes.build(scenes.resolve_config(raw), dtype=np.float64)
    sim = setup.sim

    def step(m, s):
        return sim.step(prepare(sim.scene, m), s)

    def scalar(m, s):
        s2 = step(m, s)
        return jnp.sum(s2.pos**2) + jnp.sum(s2.vel**2)

    programs = {
        "step": jax.jit(step),
        "grad of step": jax.jit(jax.grad(scalar, argnums=(0, 1), allow_int=True)),
    }
    print(f"benchmark lattice, {sim.scene.n} spheres, float64, jax {jax.__version__}")
    base = None
    for name, f in programs.items():
        c = f.lower(setup.material, setup.system).compile()
        ca = c.cost_analysis()
        ca = ca[0] if isinstance(ca, list) else ca
        txt = c.as_text()
        b = ca.get("bytes accessed", 0.0)
        base = base or b
        print(
            f"{name:14s} flops {ca.get('flops', 0):.3g}  bytes accessed {b:.3g} "
            f"({b / base:.2f}x the step)  fusions {txt.count('fusion(')}  "
            f"scatters {txt.count(' scatter(')}"
        )


if __name__ == "__main__":
    main()
