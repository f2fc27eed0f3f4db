"""``dem-jax bench lattice``: throughput of the benchmark lattice scene, one JSON line."""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from dem_jax import cache, scenes
from dem_jax.capacity import GROWTH, Overflow
from dem_jax.rollout import grow, make_rollout


def bench_config(n=20, steps=1000, scheme="trapezoid", overrides=None) -> dict:
    """The resolved benchmark scene of issue 3: the shipped ``configs/lattice_bench.toml`` with
    ``n`` x ``n`` x ``n`` spheres, ``steps`` steps (one record) and ``scheme``, then
    ``overrides`` (``--set`` items)."""
    from dem_jax.config import apply_overrides, shipped

    raw = shipped("lattice_bench")
    raw["lattice"]["n"] = n
    raw["time"]["steps"] = steps
    raw["time"]["record_every"] = steps
    raw["contact"]["scheme"] = scheme
    return scenes.resolve_config(apply_overrides(raw, overrides))


def run_bench(cfg: dict, dtype: str = "float64") -> dict:
    """Compile once, run once; time both. Returns the JSON record of issue 3. A neighbour
    overflow grows the buffers by the drivers' policy (:mod:`dem_jax.capacity`, honouring
    ``neighbors.on_overflow``) and compiles and times the run again from the start: the record
    is that of the run that fitted."""
    cache.enable()  # before the first compile: a later process loads it
    dt = np.float64 if dtype == "float64" else np.float32
    setup = scenes.build(cfg, dtype=dt)
    steps = setup.steps
    sim, system0 = setup.sim, setup.system

    def measure(mat, s):  # the scene's records (mean normal force, contacts) + overflow
        return dict(setup.measure(mat, s), overflow=s.nbrs.overflow)

    grown = 0
    while True:
        fn = jax.jit(make_rollout(sim, measure, steps, 1))
        t0 = time.perf_counter()
        compiled = fn.lower(setup.material, system0).compile()
        t_compile = time.perf_counter() - t0
        t0 = time.perf_counter()
        system, rec = compiled(setup.material, system0)
        jax.block_until_ready(system.pos)
        seconds = time.perf_counter() - t0
        if not bool(rec["overflow"][-1]):
            break
        over = Overflow.of(system.nbrs, sim.scene.capacity)
        sizes = GROWTH.next(over, grown, cfg["neighbors"]["on_overflow"], "in the benchmark")
        sim, system0 = grow(sim, system0, *sizes)
        grown += 1
    p = sim.scene.n
    pairs = float(rec["contacts"][-1]) / 2.0
    return {
        "particles": p,
        "steps": steps,
        "dtype": dtype,
        "scheme": cfg["contact"]["scheme"],
        "contacts_mean": float(rec["contacts"][-1]) / p,
        "capacity": sim.scene.capacity,  # neighbour slots of the timed run
        "seconds": seconds,
        "compile_seconds": t_compile,
        "particle_steps_per_s": p * steps / seconds,
        "contact_updates_per_s": pairs * steps / seconds,
        "mean_normal_force_final": float(rec["mean_normal_force"][-1]),
        "backend": jax.default_backend(),
    }


def _best_of(fn, *args, repeats: int) -> float:
    """Smallest wall time of ``repeats`` calls of a compiled ``fn`` (results blocked on)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def run_grad_bench(
    cfg: dict, dtype: str = "float64", block: int | None = None, repeats: int = 3
) -> dict:
    """Reverse mode against the forward run, on the scene of ``cfg``.

    Scalar: the mean normal force (N) after ``time.steps`` steps; parameters: the logs of the
    normal law's leaves (k_maxwell, c_maxwell, k_kelvin, c_kelvin). Forward: the plain rollout
    (what ``run_bench`` times); gradient: ``jax.value_and_grad`` of the checkpointed rollout
    (blocks of ``block`` steps, default ~sqrt(steps), rematerialised in the backward pass, as
    the DEM fit runs it). Both compiled first, then ``repeats`` calls each, interleaved; the
    best time of each. ``grad_fd_rel_err``: the k_maxwell component against a central
    difference in log k_maxwell (step 1e-5 in float64, 1e-2 in float32).
    """
    cache.enable()
    dt = np.float64 if dtype == "float64" else np.float32
    setup = scenes.build(cfg, dtype=dt)
    steps = setup.steps
    block = block or max(d for d in range(1, int(steps**0.5) + 1) if steps % d == 0)
    mat = setup.material

    def scalar(rollout):
        def f(theta):
            normal = jax.tree.map(jnp.exp, theta)
            _, rec = rollout(mat._replace(normal=normal), setup.system)
            return rec["mean_normal_force"][-1]

        return f

    theta = jax.tree.map(lambda x: jnp.log(jnp.asarray(x, dt)), mat.normal)
    forward = jax.jit(scalar(make_rollout(setup.sim, setup.measure, steps, 1)))
    ckpt = make_rollout(setup.sim, setup.measure, block, steps // block, checkpoint=True)
    grad = jax.jit(jax.value_and_grad(scalar(ckpt)))
    t0 = time.perf_counter()
    forward = forward.lower(theta).compile()
    grad = grad.lower(theta).compile()
    t_compile = time.perf_counter() - t0
    t_fwd, t_grad = float("inf"), float("inf")
    for _ in range(repeats):  # interleaved: the machine's load changes between calls
        t_fwd = min(t_fwd, _best_of(forward, theta, repeats=1))
        t_grad = min(t_grad, _best_of(grad, theta, repeats=1))
    value, g = grad(theta)
    h = 1e-5 if dtype == "float64" else 1e-2

    def shifted(d):
        return dataclasses.replace(theta, k_maxwell=theta.k_maxwell + d)

    fd = (float(forward(shifted(h))) - float(forward(shifted(-h)))) / (2 * h)
    ad = float(g.k_maxwell)
    return {
        "particles": setup.sim.scene.n,
        "steps": steps,
        "checkpoint_block": block,
        "dtype": dtype,
        "scheme": cfg["contact"]["scheme"],
        "value": float(value),
        "forward_seconds": t_fwd,
        "grad_seconds": t_grad,
        "grad_over_forward": t_grad / t_fwd,
        "compile_seconds": t_compile,
        "dvalue_dlog_k_maxwell": ad,
        "grad_fd_rel_err": abs(ad - fd) / max(abs(fd), 1e-300),
        "backend": jax.default_backend(),
    }
