"""How cheap could reverse mode be with a hand-written adjoint of the contact pass? A prototype.

Not the engine: a small explicit step of its own (velocity Verlet, periodic box, a fixed half
neighbour list taken from the engine's build) on the benchmark lattice reduced to the normal
law (trapezoid creep, no shear, no rotation, no friction), in two versions that compute the
same numbers:

* ``autodiff``: the contact pass in the engine's formulation (the geometry stored once with
  ``fusion.materialize``; the slot sums by ``jnp.sum``, not the engine's hand-written
  ``neighbors.own_sum``), differentiated by JAX;
* ``adjoint``: the same pass under ``jax.custom_vjp``, whose backward rule recomputes each
  contact's forward values from the pass's inputs and forms the adjoint in the same
  elementwise pass (its only residuals are the inputs). The transposes of the partner gathers
  are gathers through the half list's reverse slots (``neighbors.partner_sum``), not
  scatters.

Both are timed as the engine's gradient bench times the engine (the scalar: the mean normal
force over the contacts after ``--steps`` steps; ``jax.value_and_grad`` w.r.t. the logs of the
normal law's six leaves; the rollout in blocks of ~sqrt(steps) steps, each block and each step
checkpointed, as ``rollout.make_rollout(checkpoint=True)``), against the plain forward
rollout; plus "stored" (every step's state kept, each step rematerialised). All programs
compiled first, then ``--rounds`` interleaved calls each, best of each. The two gradients are
compared (relative difference printed).

A ``custom_vjp`` has no forward mode: the engine could not take this as it stands (the
quasi-static solver linearises the pair law and the DEM fit's Jacobian is ``jax.jacfwd``).
The question here is only what a hand adjoint buys.

    python benchmarks/adjoint_prototype.py --n 10 --steps 200 --rounds 7
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from machine import cpu_model, loadavg


def build(n: int, steps: int):
    """The engine's benchmark lattice, normal law only, half list: a ``scenes.build`` setup."""
    from dem_jax import scenes
    from dem_jax.config import shipped

    raw = shipped("lattice_bench")
    raw["lattice"]["n"], raw["time"]["steps"], raw["time"]["record_every"] = n, steps, steps
    del raw["contact"]["shear"]
    raw["contact"]["rotation"], raw["contact"]["friction"] = False, 0.0
    raw["neighbors"] = dict(raw["neighbors"], pairs="half")
    return scenes.build(scenes.resolve_config(raw), dtype=np.float64)


def make_pass(setup):
    """(reference pass, hand-adjoint pass): ``(pos_t, delta, f, u_k, coeffs) -> (force_t,
    delta', f', u_k')`` with pos_t (3, P), history (S, P) and (N, S, P), force_t (3, P)."""
    from dem_jax.fusion import materialize
    from dem_jax.geometry import slot_partners
    from dem_jax.neighbors import partner_sum
    from dem_jax.space import min_image

    scene, nbrs = setup.sim.scene, setup.system.nbrs
    p_count = scene.n
    j, valid = slot_partners(nbrs.idx, p_count)
    radius = setup.system.particles.radius
    r_sum = radius[None, :] + radius[j]
    box = np.asarray(scene.box, float)
    inv_box = 1.0 / box

    def to_particles(xs):
        """Per-slot vectors held for j (dim components (S, P)): +x on j, -x on i, (3, P)."""
        return jnp.stack([partner_sum(x[None], nbrs)[0] - jnp.sum(x, axis=0) for x in xs])

    def geometry(pos_t):
        d = [min_image(pos_t[c][j] - pos_t[c][None, :], box[c], inv_box[c]) for c in range(3)]
        dist2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        ok = valid & (dist2 > 0)
        inv = jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, dist2, 1.0)), 0.0)
        n = [dc * inv for dc in d]
        overlap = jnp.where(ok, r_sum - dist2 * inv, 0.0)
        n, inv, overlap = list(materialize(*n)), *materialize(inv, overlap)
        return n, inv, ok, overlap, ok & (overlap > 0)

    def law(c, delta, f, u_k, overlap, active):
        u_k = jnp.unstack(u_k)
        units = range(len(u_k))
        g, a, h = (jnp.unstack(x) for x in (c.g, c.a, c.h))
        f0, d0 = jnp.where(active, f, 0.0), jnp.where(active, delta, 0.0)
        u0 = [jnp.where(active, u, 0.0) for u in u_k]
        du = jnp.where(active, overlap - d0, 0.0)
        rhs = du - c.d * f0
        for i in units:
            rhs = rhs - g[i] * u0[i]
        f_new = c.inv_c * rhs
        u_new = [a[i] * u0[i] + h[i] * (f_new + f0) for i in units]
        return f0, d0, u0, du, rhs, f_new, u_new

    def forward(pos_t, delta, f, u_k, c):
        n, _, _, overlap, active = geometry(pos_t)
        _, _, _, _, _, f_new, u_new = law(c, delta, f, u_k, overlap, active)
        big_f = jnp.where(active & (f_new > 0), f_new, 0.0)
        fn = [big_f * nc for nc in n]  # on j; -fn on i
        force = to_particles(fn)
        keep = [jnp.where(active, x, 0.0) for x in (overlap, f_new, *u_new)]
        return force, keep[0], keep[1], jnp.stack(keep[2:])

    @jax.custom_vjp
    def adjoint_pass(pos_t, delta, f, u_k, c):
        return forward(pos_t, delta, f, u_k, c)

    def fwd(pos_t, delta, f, u_k, c):
        return forward(pos_t, delta, f, u_k, c), (pos_t, delta, f, u_k, c)

    def bwd(res, cts):
        pos_t, delta, f, u_k, c = res
        ct_force, ct_delta1, ct_f1, ct_u1 = cts
        n, inv, ok, overlap, active = geometry(pos_t)
        f0, d0, u0, du, rhs, f_new, u_new = law(c, delta, f, u_k, overlap, active)
        units = range(len(u0))
        g, a, h = (jnp.unstack(x) for x in (c.g, c.a, c.h))
        # force on i: -F n (own rows), on j: +F n (partner): d(loss)/d(F n) = ct[j] - ct[i]
        ct_fn = list(materialize(*[ct_force[k][j] - ct_force[k][None, :] for k in range(3)]))
        f_new = materialize(f_new)
        ct_big = ct_fn[0] * n[0] + ct_fn[1] * n[1] + ct_fn[2] * n[2]
        big_f = jnp.where(active & (f_new > 0), f_new, 0.0)
        ct_n = [big_f * x for x in ct_fn]
        ct_un = [jnp.where(active, x, 0.0) for x in jnp.unstack(ct_u1)]
        ct_fnew = jnp.where(active, ct_f1, 0.0) + jnp.where(active & (f_new > 0), ct_big, 0.0)
        sum_h = ct_un[0] * h[0]
        for i in units[1:]:
            sum_h = sum_h + ct_un[i] * h[i]
        ct_fnew = materialize(ct_fnew + sum_h)
        ct_rhs = c.inv_c * ct_fnew
        ct_f0 = sum_h - c.d * ct_rhs
        ct_u0 = [a[i] * ct_un[i] - g[i] * ct_rhs for i in units]
        ct_du = jnp.where(active, ct_rhs, 0.0)
        ct_overlap = ct_du + jnp.where(active, ct_delta1, 0.0)
        ct_d0 = -ct_du
        f_sum = f_new + f0
        ct_c = type(c)(
            inv_c=jnp.sum(ct_fnew * rhs),
            d=-jnp.sum(ct_rhs * f0),
            g=jnp.stack([-jnp.sum(ct_rhs * u0[i]) for i in units]),
            a=jnp.stack([jnp.sum(ct_un[i] * u0[i]) for i in units]),
            h=jnp.stack([jnp.sum(ct_un[i] * f_sum) for i in units]),
        )
        # overlap = r_sum - |d|, n = d / |d|: d(loss)/d d = -ct_ov n + (ct_n - (ct_n . n) n) / |d|
        ct_ov = jnp.where(ok, ct_overlap, 0.0)
        along = ct_n[0] * n[0] + ct_n[1] * n[1] + ct_n[2] * n[2]
        ct_d = materialize(*[-ct_ov * n[k] + inv * (ct_n[k] - along * n[k]) for k in range(3)])
        # d = pos[j] - pos[i]: the partner's share through the reverse slots (a gather)
        ct_pos = to_particles(ct_d)
        return (
            ct_pos,
            jnp.where(active, ct_d0, 0.0),
            jnp.where(active, ct_f0, 0.0),
            jnp.stack([jnp.where(active, x, 0.0) for x in ct_u0]),
            ct_c,
        )

    adjoint_pass.defvjp(fwd, bwd)
    return forward, adjoint_pass


def make_rollouts(setup, contact_pass, steps: int, block: int):
    """(plain, nested-checkpoint, stored) rollouts: ``theta -> mean normal force`` (N)."""
    from dem_jax.simulate import prepare

    scene, sys0, mat = setup.sim.scene, setup.system, setup.material
    box = jnp.asarray(scene.box, jnp.float64)
    dt, inv_m = scene.dt, 1.0 / sys0.particles.mass[None, :]

    def step(c, s):
        pos_t, vel_t, force_t, delta, f, u_k = s
        v_half = vel_t + 0.5 * dt * force_t * inv_m
        pos_t = jnp.mod(pos_t + dt * v_half, box[:, None])
        force_t, delta, f, u_k = contact_pass(pos_t, delta, f, u_k, c)
        return pos_t, v_half + 0.5 * dt * force_t * inv_m, force_t, delta, f, u_k

    cs = sys0.contacts
    s0 = (sys0.pos.T, sys0.vel.T, sys0.force.T, cs.delta, cs.normal.f, cs.normal.u_k)

    def coeffs(theta):
        return prepare(scene, mat._replace(normal=jax.tree.map(jnp.exp, theta))).normal

    def value(s):
        f = s[4]
        return jnp.sum(jnp.maximum(f, 0.0)) / jnp.maximum(jnp.sum(f > 0), 1)

    def plain(theta):
        c = coeffs(theta)
        return value(jax.lax.scan(lambda s, _: (step(c, s), None), s0, None, length=steps)[0])

    def nested(theta):
        c = coeffs(theta)
        one = jax.checkpoint(lambda s, _: (step(c, s), None))

        def blk(s, _):
            return jax.lax.scan(one, s, None, length=block)[0], None

        return value(jax.lax.scan(jax.checkpoint(blk), s0, None, length=steps // block)[0])

    def stored(theta):
        c = coeffs(theta)
        one = jax.checkpoint(lambda s, _: (step(c, s), None))
        return value(jax.lax.scan(one, s0, None, length=steps)[0])

    return plain, nested, stored


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=10, help="n^3 spheres")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    setup = build(args.n, args.steps)
    steps = args.steps
    block = max(d for d in range(1, int(steps**0.5) + 1) if steps % d == 0)
    theta = jax.tree.map(lambda x: jnp.log(jnp.asarray(x, jnp.float64)), setup.material.normal)
    reference, adjoint = make_pass(setup)
    fns = {}
    for tag, cp in (("autodiff", reference), ("adjoint", adjoint)):
        plain, nested, stored = make_rollouts(setup, cp, steps, block)
        if tag == "autodiff":
            fns["forward"] = jax.jit(plain)
        fns[f"{tag} nested"] = jax.jit(jax.value_and_grad(nested))
        fns[f"{tag} stored"] = jax.jit(jax.value_and_grad(stored))
    fns = {k: f.lower(theta).compile() for k, f in fns.items()}
    best = {k: float("inf") for k in fns}
    for _ in range(args.rounds):
        for k, f in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(theta))
            best[k] = min(best[k], time.perf_counter() - t0)
    print(f"# benchmarks/adjoint_prototype.py --n {args.n} --steps {steps} --rounds {args.rounds}")
    print(f"# {os.cpu_count()} cores, {cpu_model()}, load {loadavg()}, jax {jax.__version__}")
    print(f"# {setup.sim.scene.n} spheres, blocks of {block} steps, float64")
    print("| program | best s | / forward |")
    print("|---|---:|---:|")
    for k, t in best.items():
        print(f"| {k} | {t:.4f} | {t / best['forward']:.2f} |")
    ga, gb = fns["autodiff nested"](theta)[1], fns["adjoint nested"](theta)[1]
    diff = max(
        float(jnp.max(jnp.abs(x - y)) / jnp.max(jnp.abs(x)))
        for x, y in zip(jax.tree.leaves(ga), jax.tree.leaves(gb), strict=True)
    )
    value, slope = float(fns["forward"](theta)), float(ga.k_maxwell)
    print(f"value {value!r} N; d value / d log k_maxwell {slope!r}")
    print(f"autodiff against adjoint gradients: largest relative difference {diff:.1e}")


if __name__ == "__main__":
    main()
