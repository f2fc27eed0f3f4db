"""The lattice creep scene against its closed form, and gradients through the rollout."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dem_jax import scenes
from dem_jax.driver import run_config
from dem_jax.rollout import make_rollout

CONFIG = "configs/lattice_creep.toml"


@pytest.mark.parametrize("dim", [3, 2])
@pytest.mark.parametrize("scheme", ["trapezoid", "exponential"])
def test_lattice_matches_closed_form(dim, scheme, tmp_path):
    """Within 1% of the closed form once the load ramp (0.02 s) and its ringing have passed.

    Measured: max relative error 5e-4 after t = 0.06 s (3D, trapezoid); the particles' inertia is
    the only departure from the quasi-static closed form.
    """
    counts = "[3, 3, 8]" if dim == 3 else "[3, 8]"
    cfg = scenes.load_config(
        CONFIG,
        [
            f"scene.dim={dim}",
            f"lattice.counts={counts}",
            f"contact.scheme={scheme}",
            "time.duration=0.2",
        ],
    )
    res = run_config(cfg, out=str(tmp_path / "lattice.h5"))
    c = res["groups"]["creep"]
    t, d, a = c["time"], c["compliance"], c["analytic_compliance"]
    late = t > 0.06
    assert late.sum() > 10
    err = np.max(np.abs(d[late] / a[late] - 1.0))
    assert err < 0.01, err
    # the curve creeps: compliance grows by more than 10% over the late window
    assert d[-1] > 1.1 * d[late][0]
    # the measured platen stress equals the applied one after the transient (force balance)
    np.testing.assert_allclose(c["measured_stress"][late], c["stress"][late], rtol=0.01)


def test_gradient_of_creep_curve_loss_matches_finite_differences():
    cfg = scenes.load_config(
        CONFIG,
        [
            "lattice.counts=[3, 3, 3]",
            "time.duration=0.04",
            "time.record_every=50",
            "load.ramp=0.01",
        ],
    )
    setup = scenes.build(cfg)
    height0 = float(setup.system.walls.origin[1, -1])
    sigma = cfg["load"]["stress"]

    def measure(mat, s):
        return {"h": s.walls.origin[1, -1] - s.walls.origin[0, -1]}

    roll = make_rollout(setup.sim, measure, setup.record_every, setup.steps // setup.record_every)
    # the same leaf types (NumPy float64, not weak-typed scalars) in every call, and the finite
    # differences through the forward rollout itself: one forward and one gradient compile
    leaves, treedef = jax.tree_util.tree_flatten(setup.material)
    leaves = [np.asarray(lf, float) for lf in leaves]
    mat = treedef.unflatten(leaves)
    rollj = jax.jit(roll)
    target = 1.1 * np.asarray(rollj(mat, setup.system)[1]["h"])

    def loss_of(h):
        d = (height0 - h) / height0 / sigma
        dt_ = (height0 - target) / height0 / sigma
        return jnp.mean((d / dt_ - 1.0) ** 2)

    def lossj(m):
        return float(loss_of(rollj(m, setup.system)[1]["h"]))

    g = jax.jit(jax.grad(lambda m: loss_of(roll(m, setup.system)[1]["h"])))(mat)
    gleaves = jax.tree_util.tree_leaves(g)
    checked = 0
    for li, (leaf, gl) in enumerate(zip(leaves, gleaves, strict=True)):
        for k in range(leaf.size):
            h = 1e-4 * leaf.flat[k]
            plus, minus = leaf.copy(), leaf.copy()
            plus.flat[k] += h
            minus.flat[k] -= h
            lp = [lf if i != li else plus for i, lf in enumerate(leaves)]
            lm = [lf if i != li else minus for i, lf in enumerate(leaves)]
            fd = (lossj(treedef.unflatten(lp)) - lossj(treedef.unflatten(lm))) / (2 * h)
            ad = np.asarray(gl).flat[k]
            assert np.isfinite(ad)
            # central differences with h = 1e-4 x: truncation ~1e-8 relative; 1e-5 allows round-off
            assert abs(ad - fd) <= 1e-5 * abs(fd) + 1e-12 * np.abs(np.asarray(gl)).max(), (
                li,
                k,
                ad,
                fd,
            )
            checked += 1
    assert checked == 12  # normal and wall-normal: k_M, c_M, 2 k_K, 2 c_K each
