"""Where the reverse mode of ``dem-jax bench lattice --grad`` spends its time: variants of the
scene and of the rollout, each timed against its own forward run, all in one interleaved run.

For each variant: the forward rollout and ``jax.value_and_grad`` of the mean normal force after
``--steps`` steps (as :func:`dem_jax.bench.run_grad_bench`), compiled first, then ``--repeats``
rounds over all variants (forward, grad), best of each; plus the compiled gradient program's
counts (fusions, scatters, gathers, while loops) and XLA's bytes accessed. Ratios only are
comparable on a loaded machine.

Usage:
    python benchmarks/grad_variants.py --n 10 --steps 200
"""

from __future__ import annotations

import argparse
import re
import time

import jax
import jax.numpy as jnp
import numpy as np

from dem_jax import contacts as _contacts

_TO_PLANE = _contacts._to_plane


def counts(compiled) -> dict:
    txt = compiled.as_text()
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, list) else ca
    ops = {k: len(re.findall(rf" {k}\(", txt)) for k in ("scatter", "gather", "while")}
    return dict(ops, fusions=txt.count(" fusion("), bytes=ca.get("bytes accessed", 0.0))


def _patch(variant: str):  # noqa: C901
    """A code probe (not the engine): the stored intermediates
    (:func:`dem_jax.fusion.materialize`) with an identity derivative (no scatter transposes)."""
    from dem_jax import contacts, fusion, geometry

    store = fusion.materialize
    if "identity store" in variant:

        @jax.custom_jvp
        def store(*xs):
            return fusion.materialize(*xs)

        store.defjvp(lambda p, t: (store(*p), t if len(t) > 1 else t[0]))
    contacts.materialize = geometry._store = store
    plane = _TO_PLANE
    if "plane unscaled" in variant:  # projection without the length rescale (a probe)

        def plane(x, n):
            return plane_project(x, n)

    if "plane frozen" in variant:  # history not turned at all (a probe)

        def plane(x, n):
            return x

    contacts._to_plane = plane


def plane_project(x, n):
    comps = (
        [x[c] for c in range(n.shape[0])]
        if x.ndim == n.ndim
        else [x[:, c] for c in range(n.shape[0])]
    )
    along = sum(xc * nc for xc, nc in zip(comps, n, strict=True))
    return jnp.stack(
        [xc - along * nc for xc, nc in zip(comps, n, strict=True)],
        axis=0 if x.ndim == n.ndim else 1,
    )


def _step_remat(sim, measure, steps):
    """Each step checkpointed, no blocks: the scan stores every step's system (memory: one
    system per step) and the backward recomputes one step at a time."""
    from dem_jax.simulate import prepare

    def rollout(material, system):
        prep = prepare(sim.scene, material)
        inner = jax.checkpoint(lambda s, _: (sim.step(prep, s), None))
        s, _ = jax.lax.scan(inner, system, None, length=steps)
        return s, jax.tree.map(lambda x: x[None], measure(material, s))

    return rollout


def _remat_steps(sim, measure, record_every, n_records, prevent_cse=True):
    """:func:`dem_jax.rollout.make_rollout` with checkpoint, and each step of a block
    checkpointed as well (nested remat: a block's backward recomputes one step at a time)."""
    from dem_jax.simulate import prepare

    def rollout(material, system):
        prep = prepare(sim.scene, material)
        inner = jax.checkpoint(lambda s, _: (sim.step(prep, s), None), prevent_cse=prevent_cse)

        def block(s, _):
            s, _ = jax.lax.scan(inner, s, None, length=record_every)
            return s, measure(material, s)

        return jax.lax.scan(jax.checkpoint(block), system, None, length=n_records)

    return rollout


def build(variant: str, n: int, steps: int):
    from dem_jax import scenes
    from dem_jax.config import shipped
    from dem_jax.rollout import make_rollout

    raw = shipped("lattice_bench")
    raw["lattice"]["n"] = n
    raw["time"]["steps"] = raw["time"]["record_every"] = steps
    if variant in ("no shear", "no shear/rotation"):
        del raw["contact"]["shear"]
        raw["contact"].pop("friction")
    if variant in ("no rotation", "no shear/rotation"):
        raw["contact"]["rotation"] = False
    if variant == "no friction":
        raw["contact"].pop("friction")
    if variant == "rebuild every step":
        raw["neighbors"]["skin"] = 0.0
    _patch(variant)
    setup = scenes.build(scenes.resolve_config(raw), dtype=np.float64)
    block = max(d for d in range(1, int(steps**0.5) + 1) if steps % d == 0)
    mat = setup.material

    def scalar(rollout):
        def f(theta):
            _, rec = rollout(mat._replace(normal=jax.tree.map(jnp.exp, theta)), setup.system)
            return rec["mean_normal_force"][-1]

        return f

    theta = jax.tree.map(lambda x: jnp.log(jnp.asarray(x, np.float64)), mat.normal)
    ckpt = variant != "no checkpoint"
    roll = make_rollout(setup.sim, setup.measure, block, steps // block, checkpoint=ckpt)
    if variant.startswith("remat each step"):  # remat each step of a block inside the block's
        cse = "prevent_cse=False" not in variant
        roll = _remat_steps(setup.sim, setup.measure, block, steps // block, cse)
    if "step checkpoint only" in variant:
        roll = _step_remat(setup.sim, setup.measure, steps)
    fwd = jax.jit(scalar(make_rollout(setup.sim, setup.measure, steps, 1)))
    grad = jax.jit(jax.value_and_grad(scalar(roll)))
    return theta, fwd.lower(theta).compile(), grad.lower(theta).compile()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=10)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--variants",
        default="base,no checkpoint,rebuild every step,no friction,no rotation,no shear,"
        "no shear/rotation",
    )
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    names = args.variants.split(",")
    progs = {v: build(v, args.n, args.steps) for v in names}
    best = {v: [np.inf, np.inf] for v in names}
    for _ in range(args.repeats):
        for v, (theta, fwd, grad) in progs.items():
            for k, f in enumerate((fwd, grad)):
                t0 = time.perf_counter()
                jax.block_until_ready(f(theta))
                best[v][k] = min(best[v][k], time.perf_counter() - t0)
    print(f"{args.n**3} spheres, {args.steps} steps, float64, jax {jax.__version__}")
    print(
        "| variant | forward ms/step | grad ms/step | grad / forward | grad fusions | "
        "scatters | gathers | while | grad bytes accessed |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for v, (_, _, grad) in progs.items():
        tf, tg = best[v]
        c = counts(grad)
        print(
            f"| {v} | {1e3 * tf / args.steps:.3f} | {1e3 * tg / args.steps:.3f} | {tg / tf:.1f} "
            f"| {c['fusions']} | {c['scatter']} | {c['gather']} | {c['while']} | {c['bytes']:.3g} |"
        )


if __name__ == "__main__":
    main()
