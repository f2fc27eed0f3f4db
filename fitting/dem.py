"""Fitting contact parameters through the DEM: the simulated bulk creep curve matches the data.

Pipeline (:func:`fit_dem`):

1. Bulk fit of the data (:func:`fitting.bulk.fit_bulk`): J0, J_i, tau_i, eta_N.
2. First guess of the contact law from the lattice closed form
   (:mod:`dem_jax.scenes.lattice`): a column of n contacts of compliance J_c(t) over height
   2 R n with a column area (2R)^2 has D(t) = 2 R J_c(t) for large n, so
   J_c = D / alpha with alpha = 2 R_mean (m). Time constants carry over unchanged.
3. Calibration: for a linear viscoelastic network whose contacts all share one law shape
   (shear law = ``shear_ratio`` x normal law), quasi-static and at small strain, the bulk
   compliance is exactly proportional to the contact compliance, D_sim(t) = alpha_eff J_c(t)
   (correspondence principle); alpha_eff (m) is the packing's geometry factor. The
   least-squares ratio of D_sim to the data rescales every k and c of the guess by one factor.
   With ``time.integrator = "quasistatic"`` D_sim comes from one equilibrium solve
   (:func:`geometry_factor`: the loaded packing with elastic contacts, alpha_eff = k D) times
   the guess's closed-form response (:func:`correspondence_curve`); with the explicit
   integrator from one simulation of the scene (its inertia and drag included).
4. Refinement through the full ``lax.scan`` rollout, in log parameters. Default:
   Levenberg–Marquardt on the residual vector with its Jacobian by forward mode
   (``jax.jacfwd``: one JVP per free parameter, memory independent of the rollout length).
   Options: optax L-BFGS or Adam on the loss by reverse mode, with ``jax.checkpoint`` on every
   record block (memory ~ one system per record + one block), gradients clipped to a global
   norm. Either way a non-finite loss or gradient refuses the step and is logged. What the
   refinement corrects: inertia, geometric nonlinearity, contacts that open or slip.
   Why LM by default: the problem is a small least-squares fit (2 + 2N parameters); on the
   lattice test problem (start 30% off) optax L-BFGS took 40 iterations / 83 s and still had
   one time constant 20% off, LM converges in a handful of iterations.

The loss is the mean squared relative residual D_sim(t_k + t_r/2) / D_data(t_k) - 1 over the
data points with t_k >= 2 t_r (t_r: the scene's load ramp; the smoothstep ramp delays the
response by t_r/2 to first order, and the packing settles within about one more t_r). Data
before 2 t_r are not fitted: choose the ramp (and the mass scaling that sets it) from the
earliest time that matters. For step data this first-order shift is how the scene's ramp is
accounted for; exactly, by superposition, the ramped response is the convolution of J with the
ramp (:func:`dem_jax.creep.history_response`), which differs from J(t - t_r/2) by O(t_r^2 J'').
Measured over t >= 2 t_r (max relative): 4.2e-4 for the PEG 1500 law with the 10 s ramp of
configs/fit_dem_peg1500_explicit.toml, 4.8e-4 for configs/creep_test.toml's law with its 0.05 s
ramp, 1.8e-3 for configs/lattice_creep.toml (0.02 s ramp against its 0.01 s Kelvin unit).

Data with a stress history (a ``stress_Pa`` column that changes: creep then recovery, stepped
loads): the scene runs the data's own history (``load.history``, :func:`history_load`) in place
of its ``load.stress``/``load.ramp``, the loss compares the simulated strain with the data's at
the data times (no shift) from twice the end of the first loading ramp on (:func:`first_hold`,
the analogue of 2 t_r: the inertial ringing of the first loading), weighted relative to
max(|strain|, 1 % of its peak), and the bulk pre-fit superposes the same history.

Several packings (``fit_dem(seeds=...)``, ``fit.seeds``): one law fitted to K packings at once
(:class:`JointProblem`, the loss the mean of the packings' losses), each packing's own fit from
it (their spread: ``DemFit.normal_spread``), the data's and the sample's errors combined in
``DemFit.normal_total_se``; :func:`fit_sizes` repeats that at several particle counts (the
size study). docs/fitting.md says how to read them and how to choose the sample.

Reduced parameter set (documented choice): the free parameters are the normal law's
k_maxwell, c_maxwell, k_kelvin[i], c_kelvin[i] (any subset, ``free``); the shear law is tied
to it, k and c of every unit times ``shear_ratio``; wall contacts use the particle laws.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from dem_jax import cache, creep, scenes
from dem_jax import load_history as ld
from dem_jax.config import ConfigError, apply_overrides, without_none
from dem_jax.rollout import make_rollout
from dem_jax.scenes.common import bodies, check_dim, material_from_cfg, scene_from_cfg
from dem_jax.scenes.setup import Setup
from dem_jax.simulate import check_dt, stable_dt
from fitting.uncertainty import gauss_newton

NAMES = ("k_maxwell", "c_maxwell", "k_kelvin", "c_kelvin")


def contact_from_bulk(bulk, alpha: float) -> creep.CreepParams:
    """Contact law whose compliance is D_bulk(t) / alpha (alpha in m): k = alpha / J, c = k tau."""
    kk = [alpha / j for j in bulk.J]
    return creep.CreepParams(
        k_maxwell=alpha / bulk.J0,
        c_maxwell=alpha * bulk.eta_N,
        k_kelvin=kk,
        c_kelvin=[k * t for k, t in zip(kk, bulk.tau, strict=True)],
    )


def _theta(p: creep.CreepParams) -> np.ndarray:
    """Log parameters, flat: [log k_M, log c_M, log k_K (N), log c_K (N)]."""
    return np.log(
        np.concatenate([[p.k_maxwell], [p.c_maxwell], np.ravel(p.k_kelvin), np.ravel(p.c_kelvin)])
    )


def _split(x, n: int) -> creep.CreepParams:
    """A flat vector in theta order as a law's fields (values, or their standard errors)."""
    return creep.CreepParams(x[0], x[1], x[2 : 2 + n], x[2 + n : 2 + 2 * n])


def _params(theta, n: int) -> creep.CreepParams:
    return _split(jnp.exp(theta), n)


def law_dict(p: creep.CreepParams) -> dict:
    return {
        "k_maxwell": float(p.k_maxwell),
        "c_maxwell": float(p.c_maxwell),
        "k_kelvin": [float(x) for x in np.ravel(p.k_kelvin)],
        "c_kelvin": [float(x) for x in np.ravel(p.c_kelvin)],
    }


def scene_overrides(p: creep.CreepParams, shear_ratio: float | None, duration: float) -> list:
    """``--set`` items that put a contact law (and its tied shear law) into a scene config."""
    out = [f"time.duration={duration!r}"]
    for table, scale in (("normal", 1.0), ("shear", shear_ratio)):
        if scale is None:
            continue
        d = law_dict(p)
        for k in NAMES:
            v = d[k]
            v = [x * scale for x in v] if isinstance(v, list) else v * scale
            out.append(f"contact.{table}.{k}={v!r}")
    return out


def check_free(free) -> list:
    """``fit.free`` as a list of parameter names; ConfigError naming the valid ones."""
    if not isinstance(free, list | tuple) or not free:
        raise ConfigError(f"fit.free must be a non-empty list of names from {list(NAMES)}")
    bad = [f for f in free if f not in NAMES]
    if bad:
        raise ConfigError(f"fit.free: unknown parameter {bad[0]!r}; choose from {list(NAMES)}")
    return list(free)


def _softest_law(d_data, alpha: float, n_kelvin: int, t_max: float) -> creep.CreepParams:
    """The softest contact law the data allow: all of D_max / alpha in the Maxwell spring, the
    dashpots and Kelvin springs so stiff that they add nothing within t_max. Any law whose
    contact compliance stays below D_max / alpha up to one step (the lattice-scaled guess of
    :func:`contact_from_bulk`) has a step stiffness at least alpha / D_max (psi_0 >= 1/J(dt))."""
    k = alpha / float(np.max(d_data))
    stiff = 1e6 * k
    return creep.CreepParams(k, stiff * t_max, [stiff] * n_kelvin, [stiff * t_max] * n_kelvin)


def _scene_cfg(raw: dict, law: creep.CreepParams, shear_ratio, duration: float) -> dict:
    """The resolved scene config with ``law`` as contact law (shear tied when the scene has a
    ``[contact.shear]`` table), validated by the scene's own schema."""
    has_shear = "shear" in raw.get("contact", {})
    over = scene_overrides(law, shear_ratio if has_shear else None, duration)
    return scenes.resolve_config(apply_overrides(raw, over))


def preflight(scene_raw, t_data, d_data, n_kelvin, shear_ratio, free, overrides) -> dict:
    """What :func:`fit_dem` will build, checked before any fitting work (no bulk fit, no packing):
    ``fit.free``, the scene config with ``overrides`` applied (the scene's schema), and the
    stable explicit step for the softest law the data allow (:func:`_softest_law`) at the mean
    radius and the configured neighbour slots, an upper bound of the stable step the scene will
    have with its first guess. Raises ConfigError naming the key; returns the resolved config.
    """
    check_free(free)
    raw = apply_overrides(scene_raw, overrides)
    t_data = np.asarray(t_data, float)
    n = n_kelvin if isinstance(n_kelvin, int) else 1
    radius = float(raw.get("particles", {}).get("radius", 1e-3))
    law = _softest_law(d_data, 2.0 * radius, n, float(t_data.max()))
    cfg = _scene_cfg(raw, law, shear_ratio, float(t_data.max()))
    dim = check_dim(cfg)
    material = material_from_cfg(cfg, walls=False)
    b = bodies(np.asarray([cfg["particles"]["radius"]]), cfg)
    scene = scene_from_cfg(cfg, dim, (1.0,) * dim, (False,) * dim, b, (), material)
    try:
        check_dt(scene, material, cfg["time"]["allow_unstable_dt"])
    except ValueError as e:
        raise ConfigError(
            f"the DEM fit's scene: {e} (checked before fitting, for the softest contact law "
            "the curve allows: the first guess is at least as stiff)"
        ) from None
    return cfg


@dataclasses.dataclass
class Problem:
    """A DEM creep fit: the scene, the data and the differentiable loss."""

    setup: Setup
    t_data: np.ndarray
    d_data: np.ndarray
    mask: np.ndarray
    n_kelvin: int
    shear_ratio: float | None
    free: np.ndarray  # bool mask over theta
    theta_fixed: np.ndarray
    simulate: Callable  # theta -> D_sim at the (shifted) data times (history: the strain)
    # (theta, d_data) -> weighted residual vector: the data an argument, so that one compiled
    # program serves every curve on the same scene and data times (:meth:`with_data`)
    residuals_of: Callable | None = None
    jitted: dict = dataclasses.field(default_factory=dict)  # compiled functions, kept per problem
    stress: np.ndarray | None = None  # the data's stress history (Pa): d_data is then a strain

    def residuals(self, theta):
        """Weighted residual vector at the data (sum of squares = :meth:`loss`)."""
        return self.residuals_of(theta, jnp.asarray(self.d_data))

    def loss(self, theta):
        """Scalar: mean squared relative residual over the points the fit uses."""
        r = self.residuals(theta)
        return jnp.sum(r * r)

    def with_data(self, d_data) -> Problem:
        """The same problem with another curve at the same times (a noise realisation, a
        repeat test): shares the compiled Levenberg–Marquardt programs. Under a stress
        history the residual weights stay those of the original data."""
        d_data = np.asarray(d_data, float)
        if d_data.shape != self.d_data.shape:
            raise ValueError(f"with_data: shape {d_data.shape}, expected {self.d_data.shape}")
        return dataclasses.replace(self, d_data=d_data)

    def relative(self, d_sim) -> np.ndarray:
        """Relative residual of a simulated curve at the data times: d_sim / d - 1, or, under a
        stress history, (d_sim - d) * :func:`fitting.bulk.residual_weights`."""
        if self.stress is None:
            return np.asarray(d_sim) / self.d_data - 1.0
        from fitting.bulk import residual_weights

        w = residual_weights(self.d_data, self.stress, "relative")
        return (np.asarray(d_sim) - self.d_data) * w

    def material(self, theta):
        p = _params(theta, self.n_kelvin)
        mat = self.setup.material
        shear = None
        if self.shear_ratio is not None and mat.shear is not None:
            shear = jax.tree_util.tree_map(lambda x: x * self.shear_ratio, p)
        wall_n = p if mat.wall_normal is not None else None
        wall_s = shear if mat.wall_shear is not None else None
        return mat._replace(normal=p, shear=shear, wall_normal=wall_n, wall_shear=wall_s)

    @property
    def dt(self) -> float:
        return float(self.setup.sim.scene.dt)

    def step_limit(self, theta) -> float:
        """Stable explicit step (s) of the scene with the law of ``theta``
        (:func:`dem_jax.simulate.stable_dt`, the bound every scene build enforces); +inf when
        the scene config sets ``time.allow_unstable_dt`` or steps quasi-statically (no inertia:
        dt is set by accuracy, docs/quasistatic.md)."""
        if self.setup.cfg["time"]["allow_unstable_dt"]:
            return math.inf
        if self.setup.sim.scene.integrator == "quasistatic":
            return math.inf
        return stable_dt(self.setup.sim.scene, self.material(jnp.asarray(theta)))

    def stable(self, theta) -> bool:
        return self.dt <= self.step_limit(theta)

    def check_step(self, theta, what: str) -> None:
        """ConfigError naming ``what`` (an iterate) when the scene's dt exceeds its stable step
        with the law of ``theta`` (the message of :func:`dem_jax.simulate.check_dt`)."""
        limit = self.step_limit(theta)
        if self.dt > limit:
            raise ConfigError(
                f"{what}: time.dt = {self.dt:.4g} s is above the stable explicit step "
                f"{limit:.4g} s of the scene with that contact law (k_maxwell = "
                f"{float(np.exp(theta[0])):.4g} N/m); lower time.dt in fit.scene_set, raise the "
                "density / mass scaling, or set time.allow_unstable_dt = true for a study"
            )


def first_hold(t_data, stress) -> float:
    """End of the first loading ramp of a sampled history, s: the first time after the stress
    left zero at which it stops changing (the data's t_r; 0 for a step at the first point)."""
    s = np.asarray(stress, float)
    moving = np.flatnonzero(np.diff(s) != 0)
    if moving.size == 0 or s[0] != 0 and moving[0] > 0:
        return float(t_data[0])
    k = moving[0]
    while k + 1 < s.size - 1 and s[k + 2] != s[k + 1]:
        k += 1
    return float(t_data[k + 1])


def history_load(raw: dict, t_data, stress) -> dict:
    """``raw`` with its ``[load]`` stress replaced by the data's history (piecewise linear
    through the data's (time, stress), points inside a straight stretch dropped); the scene's
    other load keys (mode, platen mass) stay."""
    pts = ld.simplify(
        ld.from_knots([[float(t), float(s)] for t, s in zip(t_data, stress, strict=True)])
    )
    load = {
        k: v
        for k, v in raw.get("load", {}).items()
        if k not in ("stress", "ramp", "unload_at", "smooth")
    }
    load["history"] = [list(p) for p in zip(pts.times, pts.stresses, strict=True)]
    return {**raw, "load": load}


def make_problem(
    scene_cfg_raw: dict,
    t_data,
    d_data,
    guess: creep.CreepParams,
    shear_ratio: float | None = 0.5,
    free=NAMES,
    checkpoint: bool = True,
    overrides: list | None = None,
    stress=None,
) -> Problem:
    """Build the scene with ``guess`` as contact law and the loss over the data.

    ``stress`` (Pa, at the data times): the data are a strain under that history; the scene
    then runs it (:func:`history_load`) and the loss compares strains at the data times (no
    ramp shift), every point used, weighted as :func:`fitting.bulk.residual_weights`.

    The scene's stable-step check (:func:`dem_jax.simulate.check_dt`) is the problem's
    (:meth:`Problem.check_step`, a ConfigError naming the iterate) unless the scene config sets
    ``time.allow_unstable_dt``."""
    t_data, d_data = np.asarray(t_data, float), np.asarray(d_data, float)
    free = check_free(free)
    raw = apply_overrides(scene_cfg_raw, overrides)
    if stress is not None:
        stress = np.asarray(stress, float)
        raw = history_load(raw, t_data, stress)
    ramp = 0.0 if stress is not None else float(raw.get("load", {}).get("ramp", 0.0))
    duration = float(t_data.max() + 0.5 * ramp)
    cfg = _scene_cfg(raw, guess, shear_ratio, duration)
    unchecked = dict(cfg, time=dict(cfg["time"], allow_unstable_dt=True))
    setup = scenes.build(unchecked)._replace(cfg=cfg)
    if setup.compliance is None:
        raise ConfigError(f"scene kind {cfg['scene']['kind']!r} records no creep compliance")
    has_shear = "shear" in raw.get("contact", {})
    n = guess.n_kelvin
    names = np.array(["k_maxwell", "c_maxwell"] + ["k_kelvin"] * n + ["c_kelvin"] * n)
    free_mask = np.isin(names, list(free))
    theta0 = _theta(guess)
    # past the ramp and its settling; a history: past twice the end of its first ramp
    mask = t_data >= (2.0 * ramp if stress is None else 2.0 * first_hold(t_data, stress))
    n_rec = setup.steps // setup.record_every
    roll = make_rollout(setup.sim, setup.measure, setup.record_every, n_rec, checkpoint)
    t_query = jnp.asarray(t_data + 0.5 * ramp)
    # under a history: strain = compliance (strain / reference stress) x reference stress
    scale = 1.0 if stress is None else float(np.max(np.abs(stress)))
    problem = Problem(
        setup,
        t_data,
        d_data,
        mask,
        n,
        shear_ratio if has_shear else None,
        free_mask,
        theta0,
        None,
        stress=stress,
    )

    def simulate(theta):
        _, rec = roll(problem.material(theta), setup.system)
        t_rec = jnp.concatenate([jnp.zeros((1,), rec["time"].dtype), rec["time"]])
        d_rec = jnp.concatenate([jnp.zeros((1,), rec["time"].dtype), setup.compliance(rec)])
        d = jnp.interp(t_query, t_rec, d_rec)
        return d if stress is None else d * scale

    problem.simulate, problem.residuals_of = simulate, _residuals(simulate, d_data, mask, stress)
    problem.check_step(theta0, "the starting contact law")
    return problem


def _residuals(simulate: Callable, d_data, mask, stress) -> Callable:
    """(theta, d) -> the weighted residual vector of ``simulate`` against the curve ``d``:
    relative, sqrt(1 / used points) on the used points (``mask``) and 0 elsewhere; under a
    stress history absolute, times :func:`fitting.bulk.residual_weights` of ``d_data``."""
    sw = jnp.sqrt(jnp.asarray(mask / max(mask.sum(), 1)))
    if stress is not None:
        from fitting.bulk import residual_weights

        sw = sw * jnp.asarray(residual_weights(d_data, stress, "relative"))

    def residuals_of(theta, d):
        if stress is not None:
            return sw * (simulate(theta) - d)
        return sw * (simulate(theta) / d - 1.0)

    return residuals_of


@dataclasses.dataclass
class JointProblem(Problem):
    """Several packings (one :class:`Problem` each, ``members``, same data times and law) with
    one contact law: the residual vectors stacked, each divided by sqrt(K) so that the loss is
    the mean over the K packings of each packing's loss. ``d_data``, ``mask`` (and ``stress``)
    are the members' stacked (K n,); ``simulate`` gives the K curves stacked. The stable step
    is the smallest of the members' (each has its own masses)."""

    members: list = dataclasses.field(default_factory=list)
    seeds: list = dataclasses.field(default_factory=list)

    def step_limit(self, theta) -> float:
        return min(m.step_limit(theta) for m in self.members)

    def curves(self, d_stacked) -> np.ndarray:
        """A stacked (K n,) vector as (K, n): one row per packing."""
        return np.asarray(d_stacked).reshape(len(self.members), -1)

    def lm_functions(self, free_idx) -> tuple[Callable, Callable]:
        """(z, theta, d) -> the stacked residuals and their Jacobian over ``z = theta[free_idx]``
        (NumPy), from each packing's own compiled programs (:func:`_residual_jacobian` of the
        member): the joint Levenberg–Marquardt, its uncertainty and each packing's own fit
        (:func:`fit_dem`) share one residual and one Jacobian program per packing instead of
        compiling the K rollouts again as one program."""
        fns = [_residual_jacobian(m, free_idx) for m in self.members]
        n, w = self.members[0].d_data.size, 1.0 / math.sqrt(len(self.members))

        def stacked(which):
            def f(z, b, d):
                d = jnp.asarray(d)
                parts = [fn[which](z, b, d[i * n : (i + 1) * n]) for i, fn in enumerate(fns)]
                return w * np.concatenate([np.asarray(x) for x in parts])

            return f

        return stacked(0), stacked(1)


def make_joint_problem(problems: list, seeds: list) -> JointProblem:
    """The :class:`JointProblem` of per-packing ``problems`` (from :func:`make_problem` with
    the packings' seeds ``seeds``). Each packing runs its own compiled rollout: a polydisperse
    creep test sizes its periodic cell and plate gap from its packing, which are static in the
    scene (docs/ensembles.md), so its packings cannot share one vmapped program yet. The
    Levenberg–Marquardt path (:meth:`JointProblem.lm_functions`, :func:`simulated`) calls the
    packings' own compiled programs one after the other; :attr:`Problem.loss` (the optax
    optimizers) traces them into one."""
    k = len(problems)
    p0 = problems[0]
    n = p0.d_data.size
    w = 1.0 / math.sqrt(k)

    def residuals_of(theta, d):
        return w * jnp.concatenate(
            [m.residuals_of(theta, d[i * n : (i + 1) * n]) for i, m in enumerate(problems)]
        )

    def simulate(theta):
        return jnp.concatenate([m.simulate(theta) for m in problems])

    fields = {f.name: getattr(p0, f.name) for f in dataclasses.fields(Problem)}
    fields.update(
        d_data=np.concatenate([m.d_data for m in problems]),
        mask=np.concatenate([m.mask for m in problems]),
        simulate=simulate,
        residuals_of=residuals_of,
        jitted={},
        stress=None if p0.stress is None else np.concatenate([m.stress for m in problems]),
    )
    return JointProblem(**fields, members=list(problems), seeds=list(seeds))


def simulated(problem: Problem, theta) -> np.ndarray:
    """:attr:`Problem.simulate` of ``theta`` as NumPy, compiled once per problem (kept in
    ``problem.jitted``, shared by its :meth:`Problem.with_data` copies); a :class:`JointProblem`:
    each packing's own program, the curves stacked (K n,)."""
    if isinstance(problem, JointProblem):
        return np.concatenate([simulated(m, theta) for m in problem.members])
    if "simulate" not in problem.jitted:
        problem.jitted["simulate"] = jax.jit(problem.simulate)
    return np.asarray(problem.jitted["simulate"](jnp.asarray(theta)))


def seed_spread(thetas) -> np.ndarray:
    """Relative standard deviation over packings of each parameter: thetas (K, p) log
    parameters of the per-packing fits; std (ddof = 1) of exp(theta) over K divided by its
    mean, (p,) (0 for a parameter held fixed)."""
    x = np.exp(np.asarray(thetas, float))
    return np.std(x, axis=0, ddof=1) / np.mean(x, axis=0)


def check_seeds(seeds) -> list:
    """``fit.seeds`` as a list of distinct non-negative integers, at least two."""
    ok = isinstance(seeds, list | tuple) and all(
        isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds
    )
    if not ok or len(seeds) < 2 or len(set(seeds)) != len(seeds):
        raise ConfigError(
            f"fit.seeds must be a list of at least two distinct integers >= 0, got {seeds!r} "
            "(or set fit.n_seeds = K for seeds 0 .. K-1)"
        )
    return list(seeds)


def check_sizes(sizes) -> list:
    """``fit.sizes`` as an ascending list of distinct particle counts (integers >= 2), at
    least two."""
    ok = isinstance(sizes, list | tuple) and all(
        isinstance(n, int) and not isinstance(n, bool) and n >= 2 for n in sizes
    )
    if not ok or len(sizes) < 2 or len(set(sizes)) != len(sizes):
        raise ConfigError(
            f"fit.sizes must be a list of at least two distinct particle counts (integers "
            f">= 2, values of packing.n_particles), got {sizes!r}"
        )
    return sorted(sizes)


def fit_sizes(
    scene_raw: dict,
    t_data,
    d_data,
    sizes,
    size_key: str = "packing.n_particles",
    overrides: list | None = None,
    **fit_kw,
) -> list:
    """The size study: :func:`fit_dem` (the joint fit over ``seeds`` when given in
    ``fit_kw``) with ``size_key`` set to each of ``sizes`` (after ``overrides``, so it wins),
    smallest first; returns the :class:`DemFit` per size in that order (the last, largest, is
    the best-converged). :func:`size_convergence` tabulates them, :func:`size_change` gives
    the relative change between the two largest."""
    sizes = check_sizes(sizes)
    base = list(overrides or [])
    return [
        fit_dem(scene_raw, t_data, d_data, overrides=base + [f"{size_key}={n}"], **fit_kw)
        for n in sizes
    ]


def size_convergence(fits) -> list[dict]:
    """One row per size of :func:`fit_sizes`: n_particles (the scene's count), the fitted
    normal law, its packing spread (None for one packing) and the relative rms residual."""
    return [
        {
            "n_particles": int(f.problem.setup.sim.scene.n),
            "normal": law_dict(f.normal),
            "normal_spread": None if f.normal_spread is None else law_dict(f.normal_spread),
            "rms_relative": f.rms_relative,
        }
        for f in fits
    ]


def size_change(fits) -> dict:
    """Relative change |x_big - x_next| / x_big of each free parameter between the two largest
    sizes of :func:`fit_sizes`, by name (``DemFit.param_names``); +inf for every parameter when
    the two have different law shapes (``n_kelvin = "auto"`` chose differently)."""
    a, b = fits[-2], fits[-1]
    if a.problem.n_kelvin != b.problem.n_kelvin:
        return {name: math.inf for name in b.param_names}
    xa, xb = np.exp(np.asarray(a.refine.theta)), np.exp(np.asarray(b.refine.theta))
    rel = np.abs(xb - xa) / xb
    return {
        name: float(v) for name, v in zip(b.param_names, rel[b.problem.free], strict=True)
    }  # fmt: skip


def _query_times(problem: Problem) -> np.ndarray:
    """The times (s) at which the fit reads the simulated curve: the data times, shifted by
    half the scene's load ramp for step data (module docstring)."""
    shift = 0.0 if problem.stress is not None else float(problem.setup.cfg["load"].get("ramp", 0.0))
    return problem.t_data + 0.5 * shift


def fitted_scene_config(problem: Problem, theta) -> dict:
    """The problem's resolved scene config with the law of ``theta`` (its shear law tied, wall
    contacts on the particle laws, as :meth:`Problem.material`) and the scene settings the fit
    ran (dt, mass scaling, duration, ...): ``dem-jax run`` of it simulates the fitted law."""
    cfg = without_none(problem.setup.cfg)
    wall = cfg["contact"].get("wall")
    if wall is not None:  # the fit runs the walls on the particle laws
        cfg["contact"]["wall"] = {k: v for k, v in wall.items() if k not in ("normal", "shear")}
    law = problem.material(jnp.asarray(theta)).normal
    ratio = problem.shear_ratio
    return _scene_cfg(cfg, law, ratio, cfg["time"]["duration"])


def calibrate(problem: Problem, theta, factor: float | None = None) -> tuple[np.ndarray, float]:
    """Rescale every k and c by the least-squares ratio of simulated to data compliance.

    The simulated curve: with ``time.integrator = "quasistatic"`` (or a given ``factor``) the
    correspondence principle's :func:`correspondence_curve` from one equilibrium solve
    (:func:`geometry_factor`; ``factor``: that solve's result, when already known), else one
    run of the whole scene (explicit: inertia and drag are in it)."""
    if factor is None and problem.setup.sim.scene.integrator == "quasistatic":
        factor = geometry_factor(problem, theta)
    if factor is None:
        d_sim = simulated(problem, theta)
    else:
        d_sim = correspondence_curve(problem, theta, factor)
    m = problem.mask
    if problem.stress is None:
        rho = float(np.sum(d_sim[m] / problem.d_data[m]) / m.sum())  # mean ratio (relative)
    else:  # least-squares ratio of the weighted strains (recovery points near zero included)
        from fitting.bulk import residual_weights

        w2 = residual_weights(problem.d_data, problem.stress, "relative")[m] ** 2
        rho = float(np.sum(w2 * d_sim[m] * problem.d_data[m]) / np.sum(w2 * problem.d_data[m] ** 2))
    # D_sim = alpha_eff J_c: multiplying k and c by rho divides J_c (hence D_sim) by rho
    return np.asarray(theta) + math.log(rho), rho


# one equilibrium solve of the loaded packing with elastic contacts (:func:`geometry_factor`):
# every element but the Maxwell spring STIFF times stiffer (its compliance 1/STIFF of the
# spring's: the factor is exact to ~ (1 + n_kelvin) / STIFF), loaded at once for one step.
# With particle spin the step keeps the real (unscaled) inertia as backward Euler, m / dt^2
# = INERTIA x the contact stiffness: a rolling particle has no static equilibrium (a static
# solve of the 120-sphere PEG scene stalled at 2e-3 of the load), while the inertia then
# changes the network's response by ~INERTIA
STIFF = 1e12
INERTIA = 1e-5
FACTOR_NEWTON = 100
# the load of the factor solve in 1 step, else (a stalled Newton) along a smoothstep of 4, then
# 16 steps: measured, a 1000-sphere PEG packing (seed 0) stalls at 3.5e-4 of the load in 1 or 2
# steps, whatever the Newton count, and converges in 4; where 1 step converges, 4 give the
# factor within 1.5e-4 (500 spheres, seed 0: the path of the contacts' active set)
FACTOR_STEPS = (1, 4, 16)


def elastic_law(k: float, n_kelvin: int, dt: float) -> creep.CreepParams:
    """The law of shape (1 Maxwell + ``n_kelvin`` units) whose compliance over a step ``dt`` is
    1/k to ~(1 + n_kelvin)/STIFF relative: the dashpots and Kelvin springs :data:`STIFF` x
    stiffer (Kelvin time constants 10 dt: no scheme rings)."""
    big = STIFF * k
    return creep.CreepParams(k, big * dt, [big] * n_kelvin, [big * 10.0 * dt] * n_kelvin)


def unit_response(problem: Problem, law: creep.CreepParams) -> np.ndarray:
    """What :attr:`Problem.simulate` gives for a bulk compliance equal to the contact law's
    (geometry factor 1, m): the law's response (:func:`dem_jax.creep.history_response`) to the
    scene's own load history (its smoothstep ramp, or the data's history) per reference stress,
    at the times the fit reads the simulation (the data times + ramp / 2 for step data); under a
    stress history times the reference stress (a strain)."""
    scene = problem.setup.sim.scene
    h = scene.load_history  # normalized (a factor of the reference load), or the ramp shorthand
    if h is not None:
        times, factors, smooth = h.times, h.stresses, h.smooth
    elif scene.load_ramp > 0:
        times, factors, smooth = (0.0, scene.load_ramp), (0.0, 1.0), True
    else:
        times, factors, smooth = (0.0,), (1.0,), False
    u = creep.history_response(law, times, factors, _query_times(problem), smooth)
    scale = 1.0 if problem.stress is None else float(np.max(np.abs(problem.stress)))
    return u * scale  # a JAX array: traceable in the law (correspondence_problem)


def correspondence_curve(problem: Problem, theta, factor: float) -> np.ndarray:
    """:attr:`Problem.simulate` of ``theta`` by the correspondence principle: ``factor`` (the
    packing's :func:`geometry_factor`, m) times the contact law's :func:`unit_response`. Exact
    for a quasi-static, small-strain linear network whose contacts share one law shape, as the
    fit's do (shear law tied, walls on the particle laws); no simulation."""
    if isinstance(problem, JointProblem):  # factor: one per packing
        return np.concatenate(
            [
                correspondence_curve(m, theta, f)
                for m, f in zip(problem.members, factor, strict=True)
            ]
        )
    law = _params(jnp.asarray(theta), problem.n_kelvin)
    return factor * np.asarray(unit_response(problem, law))


def correspondence_problem(problem: Problem, factor) -> Problem:
    """``problem`` with its simulation replaced by :func:`correspondence_curve`: the curve of
    ``theta`` is ``factor`` (the packing's :func:`geometry_factor`; a list, one per packing, for
    a :class:`JointProblem`) times the law's closed-form response, differentiable in ``theta``
    and compiled in a fraction of a second. The Levenberg–Marquardt fit, its standard errors and
    each packing's own fit then run on it (``fit.method = "correspondence"``); the scene, data,
    mask and law shape are ``problem``'s. Exact where :func:`correspondence_curve` is."""
    if isinstance(problem, JointProblem):
        members = [
            correspondence_problem(m, f) for m, f in zip(problem.members, factor, strict=True)
        ]
        return make_joint_problem(members, problem.seeds)

    def simulate(theta):
        return factor * unit_response(problem, _params(theta, problem.n_kelvin))

    res = _residuals(simulate, problem.d_data, problem.mask, problem.stress)
    return dataclasses.replace(problem, simulate=simulate, residuals_of=res, jitted={})


METHODS = ("simulation", "correspondence")


def check_method(method: str, cfg: dict, shear_ratio: float | None) -> None:
    """``fit.method`` against the resolved scene config ``cfg`` (before any packing is made):
    ``"correspondence"`` needs the quasi-static integrator (no inertia, so the principle is
    exact) and one law shape for every contact (the shear law tied by ``fit.shear_ratio``, or
    no shear law)."""
    if method not in METHODS:
        raise ConfigError(f"fit.method must be one of {METHODS}, got {method!r}")
    if method == "simulation":
        return
    integrator = cfg["time"]["integrator"]
    if integrator != "quasistatic":
        raise ConfigError(
            "fit.method = 'correspondence' needs time.integrator = 'quasistatic' (add it to "
            f"fit.scene_set): the scene steps {integrator!r}, whose inertia the "
            "correspondence principle leaves out; or use fit.method = 'simulation'"
        )
    if cfg["contact"].get("shear") is not None and shear_ratio is None:
        raise ConfigError(
            "fit.method = 'correspondence' needs one law shape for every contact: the scene has "
            "a shear law and fit.shear_ratio = 0 leaves it free; set fit.shear_ratio > 0 or use "
            "fit.method = 'simulation'"
        )


def correspondence_error(problem: Problem, theta, factor, d_sim) -> float:
    """Largest relative difference, over the points the fit uses, between a simulated curve
    ``d_sim`` of ``theta`` and its :func:`correspondence_curve`: how far the scene is from the
    principle (inertia, time grid, geometric nonlinearity, contacts that open or slip)."""
    corr = correspondence_curve(problem, theta, factor)
    m = problem.mask & (corr != 0)
    return float(np.max(np.abs(np.asarray(d_sim)[m] / corr[m] - 1.0)))


def run_factor(problem: Problem, theta, d_sim):
    """The geometry factor a run measures: the mean ratio of its curve ``d_sim`` (what
    :attr:`Problem.simulate` gave for ``theta``) to the law's :func:`unit_response` over the
    points the fit uses; equals :func:`geometry_factor` where the correspondence principle
    holds (quasi-static, linear), otherwise it carries the run's inertia, drag, nonlinearity.
    A :class:`JointProblem`: a list, one per packing."""
    if isinstance(problem, JointProblem):
        curves = problem.curves(d_sim)
        return [run_factor(m, theta, c) for m, c in zip(problem.members, curves, strict=True)]
    unit = np.asarray(unit_response(problem, _params(jnp.asarray(theta), problem.n_kelvin)))
    m = problem.mask & (unit != 0)
    return float(np.mean(np.asarray(d_sim)[m] / unit[m]))


def geometry_factor(problem: Problem, theta=None):
    """The packing's geometry factor alpha_eff (m): its bulk compliance (strain per reference
    stress) with contacts of unit compliance, D = alpha_eff J_c (the correspondence principle:
    module docstring), from one quasi-static equilibrium solve.

    The scene of ``problem`` (its packing, walls, tied shear law; any integrator) stepped once,
    quasi-statically, under its full reference load with the elastic contact law of
    :func:`elastic_law` (spring k = the Maxwell spring of ``theta``, default the problem's law):
    alpha_eff = k D. Mass scaling and an explicit scene's drag do not enter. With particle spin
    the step carries the real particle inertia at a step where m / dt^2 is :data:`INERTIA` x
    the softest contact spring (module constants); without spin, no inertia and a step of the
    scene's duration. Where the one step's Newton stalls, the load is applied along a
    smoothstep of :data:`FACTOR_STEPS` steps. Raises
    :class:`dem_jax.quasistatic.ConvergenceError` when the last of them does not converge."""
    if isinstance(problem, JointProblem):  # one solve per packing
        return [geometry_factor(m, theta) for m in problem.members]
    from dem_jax import quasistatic

    theta = np.asarray(problem.theta_fixed if theta is None else theta, float)
    setup = problem.setup
    sc = setup.sim.scene
    k = float(np.exp(theta[0]))
    scaling = float(setup.cfg["time"].get("mass_scaling", 1.0))
    mass, inertia = np.asarray(sc.mass) / scaling, np.asarray(sc.inertia) / scaling
    if sc.rotation:
        k_soft = k * min(1.0, problem.shear_ratio or 1.0)
        dt = math.sqrt(float(np.max(mass)) / (INERTIA * k_soft))
    else:
        dt = float(setup.cfg["time"]["duration"])
    material = problem.material(jnp.asarray(_theta(elastic_law(k, problem.n_kelvin, dt))))
    for steps in FACTOR_STEPS:  # the whole load at once; loaded in steps where that stalls
        key = ("geometry_factor", dt, steps)  # compiled once per problem (the law is an argument)
        if key not in problem.jitted:
            problem.jitted[key] = _factor_solve(problem, mass, inertia, dt, steps)
        final, rec = problem.jitted[key](material)
        try:
            quasistatic.check(final)
            break
        except quasistatic.ConvergenceError:
            if steps == FACTOR_STEPS[-1]:
                raise
    return float(np.asarray(setup.compliance(rec))[0]) * k


def _factor_solve(problem: Problem, mass, inertia, dt: float, steps: int = 1) -> Callable:
    """Compiled material -> (system, record) of :func:`geometry_factor`'s quasi-static solve:
    one step under the whole load, or ``steps`` steps loading it along a smoothstep."""
    from dem_jax import quasistatic
    from dem_jax.simulate import make_simulation, particles_of

    setup = problem.setup
    sc = setup.sim.scene
    scene = sc.replace(
        integrator="quasistatic",
        qs_inertia=sc.rotation,
        mass=mass,
        inertia=inertia,
        damping=0.0,
        dt=dt,
        dt_growth=1.0,
        dt_max=math.inf,
        # the whole reference load at the end of the first step, or a smoothstep over steps
        load_ramp=0.0 if steps == 1 else steps * dt,
        load_history=None,
        # from rest to the whole load in one step, the active set (contacts closing, shear
        # fading) takes more Newton systems than a warm-started creep step: measured 20 too
        # few for a 250-sphere PEG packing (seed 1: 9.7e-6 of the load left), 100 enough
        max_newton=max(sc.max_newton, FACTOR_NEWTON),
    )
    quasistatic.check_scene(scene)
    system = setup.system
    if system.solver is None:  # an explicit scene's state: add the solver's
        solver = quasistatic.init_solver(scene, system.pos, system.pos.dtype)
        system = system._replace(solver=solver)
    # the step reads masses from the state (simulate.Particles): the unscaled ones of the scene
    system = system._replace(particles=particles_of(scene, system.pos.dtype))
    roll = jax.jit(make_rollout(make_simulation(scene), setup.measure, steps, 1))
    return lambda material: roll(material, system)


HELD = "held by the stable step"


def _held_event(it: int, dt: float, limit: float, what: str) -> dict:
    """The event of an iterate refused for the stable explicit step (``HELD`` in its text)."""
    return {
        "iter": it,
        "event": f"{HELD}: the law needs dt <= {limit:.4g} s, the scene runs dt = {dt:.4g} s; "
        f"{what}",
    }


@dataclasses.dataclass
class RefineResult:
    theta: np.ndarray
    loss_history: list
    grad_norm_history: list
    events: list
    seconds: float


def refine(
    problem: Problem,
    theta0,
    max_iter: int = 20,
    optimizer: str = "lm",
    learning_rate: float = 0.05,
    clip: float = 1.0,
    gtol: float = 1e-8,
    progress: Callable | None = None,
    bound: float = 10.0,
) -> RefineResult:
    """Minimise the loss over the free log parameters.

    ``"lm"`` (default): Levenberg–Marquardt, see :func:`levenberg_marquardt`.
    ``"lbfgs"``: optax.lbfgs with its zoom line search (value and gradient reused);
    ``"adam"``: optax.adam after clipping the gradient to global norm ``clip``. A step whose
    gradient or loss is not finite is refused (the parameters stay), recorded in ``events``,
    and the learning rate / line search restarts; three in a row stop the refinement. An
    iterate whose law needs a smaller step than the scene's dt stops the refinement at the best
    accepted iterate (lbfgs, adam; logged) or is never accepted (lm).
    """
    if optimizer == "lm":
        return levenberg_marquardt(
            problem, theta0, max_iter, gtol=gtol, progress=progress, bound=bound
        )
    free = jnp.asarray(problem.free)
    fixed = jnp.asarray(theta0)

    def full(z):
        return jnp.where(free, z, fixed)

    def value(z):
        return problem.loss(full(z))

    vg = jax.jit(jax.value_and_grad(value))
    if optimizer == "lbfgs":
        opt = optax.lbfgs()
    elif optimizer == "adam":
        opt = optax.chain(optax.clip_by_global_norm(clip), optax.adam(learning_rate))
    else:
        raise ConfigError(f"fit.optimizer must be 'lbfgs' or 'adam', got {optimizer!r}")
    z = jnp.asarray(theta0)
    state = opt.init(z)

    @jax.jit
    def update(z, state, val, g):
        g = jnp.where(free, g, 0.0)
        if optimizer == "lbfgs":
            upd, state = opt.update(g, state, z, value=val, grad=g, value_fn=lambda x: value(x))
        else:
            upd, state = opt.update(g, state, z)
        return optax.apply_updates(z, upd), state

    losses, gnorms, events = [], [], []
    t0 = time.perf_counter()
    bad = 0
    best_z, best = z, np.inf
    for it in range(max_iter):
        if not problem.stable(full(z)):  # the update left the stable step: keep the best
            limit = problem.step_limit(full(z))
            events.append(_held_event(it, problem.dt, limit, "stopped at the best accepted one"))
            z = best_z
            break
        val, g = vg(z)
        val_f, gn = float(val), float(jnp.linalg.norm(jnp.where(free, g, 0.0)))
        if not (np.isfinite(val_f) and np.isfinite(gn)):
            events.append({"iter": it, "event": "non-finite loss or gradient; step refused"})
            bad += 1
            z, state = best_z, opt.init(best_z)
            if bad >= 3:
                break
            continue
        bad = 0
        losses.append(val_f)
        gnorms.append(gn)
        if val_f < best:
            best, best_z = val_f, z
        if progress:
            progress(
                {"iter": it, "loss": val_f, "grad_norm": gn, "elapsed": time.perf_counter() - t0}
            )
        if gn < gtol:
            break
        z, state = update(z, state, val, g)
    val = vg(z)[0] if problem.stable(full(z)) else np.inf
    if np.isfinite(float(val)) and float(val) < best:
        best, best_z = float(val), z
        losses.append(best)
    return RefineResult(np.asarray(full(best_z)), losses, gnorms, events, time.perf_counter() - t0)


def _residual_jacobian(problem: Problem, free_idx) -> tuple[Callable, Callable]:
    """Compiled (z, theta, d_data) -> residuals and their forward-mode Jacobian over the free
    log parameters z = theta[free_idx]; built once per problem (and its :meth:`Problem.with_data`
    copies) and set of free parameters, so multi-start and :func:`uncertainty` reuse them."""
    if isinstance(problem, JointProblem):  # the packings' own programs, stacked
        return problem.lm_functions(free_idx)
    key = ("lm", tuple(int(i) for i in free_idx))
    if key not in problem.jitted:

        def res_b(z, b, d):
            return problem.residuals_of(b.at[free_idx].set(z), d)

        problem.jitted[key] = (jax.jit(res_b), jax.jit(jax.jacfwd(res_b)))
    return problem.jitted[key]


def uncertainty(problem: Problem, theta) -> tuple[np.ndarray, np.ndarray, float]:
    """Gauss–Newton uncertainty of the fitted law (:func:`fitting.uncertainty.gauss_newton`).

    Returns (se_theta (p,): standard errors of the log parameters, 0 for the fixed ones;
    correlation (f, f) of the f free parameters in theta order; condition number of Jr^T Jr).
    The residual variance comes from the fit itself (the points the loss uses), so the errors
    are those of this packing's fit to these data: the sample (packing) error is not in them.
    """
    free_idx = np.nonzero(problem.free)[0]
    res_b, jac_b = _residual_jacobian(problem, free_idx)
    theta = jnp.asarray(theta)
    z = theta[free_idx]
    d = jnp.asarray(problem.d_data)
    sd, corr, cond = gauss_newton(jac_b(z, theta, d), res_b(z, theta, d), int(problem.mask.sum()))
    se = np.zeros(theta.shape[0])
    se[free_idx] = sd
    return se, corr, cond


def levenberg_marquardt(
    problem: Problem,
    theta0,
    max_iter: int = 20,
    gtol: float = 1e-10,
    ftol: float = 1e-12,
    progress: Callable | None = None,
    max_step: float = 0.5,
    bound: float = 10.0,
) -> RefineResult:
    """Levenberg–Marquardt on the weighted relative residuals, Jacobian by ``jax.jacfwd``.

    Step: (J^T J + lam diag(J^T J)) delta = -J^T r over the free log parameters, each component
    limited to ``max_step`` (a factor e^0.5 = 1.65 per iteration) and the parameters kept within
    a factor ``bound`` of the start (a unit cannot run off to zero compliance). A trial step
    whose law needs a smaller step than the scene's dt (:meth:`Problem.step_limit`) is refused
    before it is simulated (lam * 4, a shorter step; logged once per iteration as
    ``"held by the stable step"``), so every accepted iterate runs at the scene's dt as
    ``dem-jax run`` would accept it. Accepted when the loss falls (lam / 3), else
    lam * 4 and retried. Stops when the gradient norm is below ``gtol``, the relative loss
    change below ``ftol``, or after ``max_iter`` Jacobians.
    """
    free_idx = np.nonzero(problem.free)[0]
    base = jnp.asarray(theta0)

    def full(z):
        return base.at[free_idx].set(z)

    res_b, jac_b = _residual_jacobian(problem, free_idx)

    d = jnp.asarray(problem.d_data)

    def res_fn(z):
        return res_b(z, base, d)

    def jac_fn(z):
        return jac_b(z, base, d)

    z = jnp.asarray(np.asarray(theta0)[free_idx])
    lo, hi = np.asarray(z) - math.log(bound), np.asarray(z) + math.log(bound)
    r = np.asarray(res_fn(z))
    cur = float(r @ r)
    lam, losses, gnorms, events = 1e-3, [cur], [], []
    t0 = time.perf_counter()
    for it in range(max_iter):
        jm = np.asarray(jac_fn(z))
        g = jm.T @ r
        gn = float(np.linalg.norm(g))
        gnorms.append(gn)
        if progress:
            progress(
                {
                    "iter": it,
                    "loss": cur,
                    "grad_norm": gn,
                    "lambda": lam,
                    "elapsed": time.perf_counter() - t0,
                }
            )
        if not np.all(np.isfinite(jm)):
            events.append({"iter": it, "event": "non-finite Jacobian; stopped"})
            break
        if gn < gtol:
            break
        a = jm.T @ jm
        held = False
        for _ in range(12):
            step = np.linalg.solve(a + lam * np.diag(np.diag(a) + 1e-30), -g)
            step = np.clip(step, -max_step, max_step)
            step = np.clip(np.asarray(z) + step, lo, hi) - np.asarray(z)
            limit = problem.step_limit(full(z + step))
            if problem.dt > limit:  # the engine would refuse this law at the scene's dt
                if not held:
                    events.append(_held_event(it, problem.dt, limit, "trial step refused"))
                held = True
                lam *= 4.0
                continue
            r_new = np.asarray(res_fn(z + step))
            new = float(r_new @ r_new)
            if np.isfinite(new) and new < cur:
                break
            if not np.isfinite(new):
                events.append({"iter": it, "event": "non-finite loss on trial step; refused"})
            lam *= 4.0
        else:
            events.append({"iter": it, "event": "no decreasing step found; stopped"})
            break
        z, r, lam = z + step, r_new, max(lam / 3.0, 1e-12)
        change = (cur - new) / max(cur, 1e-300)
        cur = new
        losses.append(cur)
        if change < ftol:
            break
    return RefineResult(np.asarray(full(z)), losses, gnorms, events, time.perf_counter() - t0)


def sensitivity(problem: Problem, theta) -> dict:
    """d(loss)/d(parameter) of every particle (heterogeneous field at the fitted values).

    Returns arrays (P,) for k_maxwell, c_maxwell and (P, N) for the Kelvin units, in loss per
    unit of the parameter (1/(N/m), 1/(N s/m)), and the same times the parameter value
    (d loss / d log p, dimensionless), for the normal law.
    """
    setup = problem.setup
    scene = setup.sim.scene.replace(heterogeneous=True)
    from dem_jax.simulate import make_simulation

    sim = make_simulation(scene)
    n_rec = setup.steps // setup.record_every
    roll = make_rollout(sim, setup.measure, setup.record_every, n_rec, True)
    mat0 = problem.material(jnp.asarray(theta))
    wr = None
    if problem.stress is not None:
        from fitting.bulk import residual_weights

        wr = residual_weights(problem.d_data, problem.stress, "relative")
    p_count = scene.n
    field = jax.tree_util.tree_map(
        lambda a: jnp.broadcast_to(a, (p_count,) + jnp.shape(a)), mat0.normal
    )
    t_query = jnp.asarray(_query_times(problem))
    w = jnp.asarray(problem.mask / max(problem.mask.sum(), 1))
    scale = 1.0 if problem.stress is None else float(np.max(np.abs(problem.stress)))

    def loss(normal):
        shear = None
        if problem.shear_ratio is not None and mat0.shear is not None:
            shear = jax.tree_util.tree_map(lambda x: x * problem.shear_ratio, normal)
        mat = mat0._replace(normal=normal, shear=shear)
        _, rec = roll(mat, setup.system)
        z = jnp.zeros((1,), rec["time"].dtype)
        t_rec = jnp.concatenate([z, rec["time"]])
        d_rec = jnp.concatenate([z, setup.compliance(rec)])
        d_sim = jnp.interp(t_query, t_rec, d_rec)
        if problem.stress is None:
            r = d_sim / jnp.asarray(problem.d_data) - 1.0
        else:
            r = (d_sim * scale - jnp.asarray(problem.d_data)) * jnp.asarray(wr)
        return jnp.sum(w * r * r)

    g = jax.jit(jax.grad(loss))(field)
    out = {}
    for name in NAMES:
        gv, pv = np.asarray(getattr(g, name)), np.asarray(getattr(field, name))
        out[name] = gv
        out[f"{name}_log"] = gv * pv
    return out


def start_points(problem: Problem, theta, starts: int, spread: float = 0.3, seed: int = 0):
    """``starts`` log-parameter starts (starts, len(theta)): row 0 is ``theta``, the others move
    each free parameter by a factor exp(N(0, spread^2)) (numpy default_rng(seed)); fixed
    parameters stay. A stiffer start may exceed the explicit step's stability: :func:`multi_start`
    then skips it."""
    theta = np.asarray(theta, float)
    rng = np.random.default_rng(seed)
    out = [theta]
    for _ in range(starts - 1):
        out.append(theta + np.where(problem.free, rng.normal(0.0, spread, theta.shape), 0.0))
    return np.stack(out)


def multi_start(problem: Problem, thetas, max_iter: int = 8, optimizer: str = "lm", **kw):
    """Refine every start of ``thetas`` (starts, p) with :func:`refine` (one after the other,
    sharing the problem's compiled residual / Jacobian) and keep the best.

    Returns (best index, [RefineResult per start], [final loss per start]); a start whose final
    loss is not finite, or whose law needs a smaller step than the scene's dt (skipped, with an
    event), counts as +inf. Raises ValueError if no start ends finite.
    """
    results, losses = [], []
    for th in np.asarray(thetas):
        if not problem.stable(th):  # a jittered start stiffer than the scene's dt allows
            ev = _held_event(0, problem.dt, problem.step_limit(th), "start skipped")
            results.append(RefineResult(np.asarray(th), [], [], [ev], 0.0))
            losses.append(math.inf)
            continue
        r = refine(problem, th, max_iter, optimizer, **kw)
        final = float(r.loss_history[-1]) if r.loss_history else math.inf
        results.append(r)
        losses.append(final if math.isfinite(final) else math.inf)
    if not any(math.isfinite(v) for v in losses):
        raise ValueError("multi-start DEM fit: every start ended with a non-finite loss")
    return int(np.argmin(losses)), results, losses


@dataclasses.dataclass
class DemFit:
    """Result of :func:`fit_dem`."""

    problem: Problem
    bulk: object  # fitting.bulk.BulkFit of the data
    guess: creep.CreepParams  # lattice-scaled first guess
    calibration_factor: float
    refine: RefineResult
    d_fit: np.ndarray  # simulated compliance at the data times, 1/Pa
    seconds: float
    starts: list = dataclasses.field(default_factory=list)  # per start: theta0, theta, loss
    best_start: int = 0
    se_theta: np.ndarray | None = None  # (p,) standard errors of log parameters (0: fixed)
    correlation: np.ndarray | None = None  # (f, f) over the free parameters, theta order
    condition: float = math.nan  # of Jr^T Jr at the optimum
    # several packings (fit.seeds): each packing's own fit from the joint law (RefineResult)
    seed_fits: list = dataclasses.field(default_factory=list)
    # the packing's geometry factor alpha_eff (m, bulk / contact compliance): from the one-solve
    # calibration (geometry_factor_source "solve", quasi-static scenes) or, without it, the
    # fitted run's ratio ("run", :func:`run_factor`, which geometry_factor_run always holds)
    geometry_factor: float = math.nan
    geometry_factor_source: str = ""
    geometry_factor_run: float = math.nan
    seed_se: list = dataclasses.field(default_factory=list)  # per packing: its own fit's se_theta
    method: str = "simulation"  # what the law was fitted on (fit.method)
    # max relative difference of the fitted run(s) from the correspondence curve (None: no
    # factor solved, an explicit scene without fit.method = "correspondence")
    correspondence_error: float | None = None

    @property
    def param_names(self) -> list[str]:
        """Names of the free parameters, the rows of :attr:`correlation`."""
        n = self.problem.n_kelvin
        names = ["k_maxwell", "c_maxwell"]
        names += [f"k_kelvin[{i}]" for i in range(n)] + [f"c_kelvin[{i}]" for i in range(n)]
        return [nm for nm, f in zip(names, self.problem.free, strict=True) if f]

    @property
    def normal_se(self) -> creep.CreepParams:
        """Standard errors of the normal law's parameters (SI, same shape as :attr:`normal`;
        0 for a parameter held fixed): se(x) = x se(log x). A joint fit: the data's part, the
        root mean square over the packings of their own fits' standard errors
        (:attr:`normal_total_se` adds the packing spread)."""
        se = np.exp(np.asarray(self.refine.theta)) * np.asarray(self.se_theta)
        return _split(se, self.problem.n_kelvin)

    @property
    def normal(self) -> creep.CreepParams:
        return self.problem.material(self.refine.theta).normal

    @property
    def seeds(self) -> list:
        """The packings' seeds of a joint fit (empty for one packing)."""
        return list(getattr(self.problem, "seeds", []))

    @property
    def seed_normals(self) -> list:
        """Each packing's own fitted normal law (a joint fit; else empty)."""
        return [self.problem.material(r.theta).normal for r in self.seed_fits]

    @property
    def normal_spread(self) -> creep.CreepParams | None:
        """Relative standard deviation over the packings' own fits (:func:`seed_spread`), same
        shape as :attr:`normal`; None for one packing."""
        if not self.seed_fits:
            return None
        return _split(seed_spread([r.theta for r in self.seed_fits]), self.problem.n_kelvin)

    @property
    def normal_total_se(self) -> creep.CreepParams | None:
        """Standard error of the joint law as the law of the representative volume (the mean
        over packings of this size), SI, same shape as :attr:`normal`; None for one packing:
        sqrt(normal_se^2 + s^2 / K), s the standard deviation (ddof = 1) of the K packings' own
        fits, normal_se the data's part (the root mean square of the packings' own Gauss–Newton
        standard errors). The two add: the data are one curve shared by every packing, so
        their noise moves every packing's fit alike and is not in s; the packing-to-packing
        scatter is not in normal_se. One new packing of this size scatters by s itself, not
        s / sqrt(K); the size bias (the law of an infinite sample) is in neither: the size
        study (:func:`fit_sizes`, docs/fitting.md)."""
        if not self.seed_fits:
            return None
        x = np.exp(np.asarray([r.theta for r in self.seed_fits], float))
        s = np.std(x, axis=0, ddof=1)
        se = np.exp(np.asarray(self.refine.theta)) * np.asarray(self.se_theta)
        return _split(np.sqrt(se**2 + s**2 / len(self.seed_fits)), self.problem.n_kelvin)

    @property
    def shear(self) -> creep.CreepParams | None:
        return self.problem.material(self.refine.theta).shear if self.problem.shear_ratio else None

    @property
    def rms_residual(self) -> float:
        m = self.problem.mask
        return float(np.sqrt(np.mean((self.d_fit[m] - self.problem.d_data[m]) ** 2)))

    @property
    def rms_relative(self) -> float:
        m = self.problem.mask
        return float(np.sqrt(np.mean(self.problem.relative(self.d_fit)[m] ** 2)))


def fit_dem(
    scene_raw: dict,
    t_data,
    d_data,
    n_kelvin="auto",
    shear_ratio: float | None = 0.5,
    free=NAMES,
    overrides: list | None = None,
    calibrate_first: bool = True,
    optimizer: str = "lm",
    max_iter: int = 8,
    checkpoint: bool = True,
    progress: Callable | None = None,
    starts: int = 1,
    start_spread: float = 0.3,
    seed: int = 0,
    stress=None,
    seeds=None,
    seed_key: str = "packing.seed",
    seed_iter: int = 3,
    method: str = "simulation",
    **refine_kw,
) -> DemFit:
    """The whole pipeline of the module docstring: bulk fit -> lattice-scaled guess ->
    calibration (one solve on a quasi-static scene, else one run) -> refinement through the
    rollout. :func:`preflight` checks the inputs first (before the bulk fit); the stable
    explicit step is checked again at the first guess, the calibrated guess and every iterate
    (:func:`levenberg_marquardt`, :func:`refine`).

    ``starts`` > 1: multi-start refinement (:func:`start_points`, :func:`multi_start`): the
    calibrated guess and ``starts - 1`` jittered copies (log spread ``start_spread``) are each
    refined; the lowest final loss wins, every start is reported in ``DemFit.starts``. Cost:
    ``starts`` refinements (the compiled Jacobian is shared).

    ``stress`` (Pa, at the data times): ``d_data`` is a strain under that stress history
    (creep-recovery, stepped loads); the bulk pre-fit superposes it and the scene runs it
    (:func:`make_problem`).

    ``seeds`` (a list of at least two): one packing per seed (``seed_key`` set to it in the
    scene), one law fitted to all jointly (:class:`JointProblem`: the loss is the mean over the
    packings; the calibration and the starts act on it), then each packing's own fit, ``seed_iter``
    refinement iterations from the joint law (``DemFit.seed_fits``), whose relative standard
    deviation is ``DemFit.normal_spread``; ``DemFit.se_theta`` is then the root mean square of
    the packings' own Gauss–Newton errors (the data's part) and ``DemFit.normal_total_se``
    adds the packings' spread (docs/fitting.md: why).

    ``method = "correspondence"`` (quasi-static scenes with one law shape,
    :func:`check_method`): the refinement, the standard errors and each packing's own fit run
    on :func:`correspondence_problem` (one equilibrium solve per packing, then closed forms);
    the scene is run once per packing, with the fitted law, for the reported curves and
    residual. ``DemFit.correspondence_error`` says how far those runs are from the closed form
    (it is reported for every fit whose factor was solved)."""
    cache.enable()  # before the first compile: a later process loads it
    from fitting.bulk import fit_bulk

    t0 = time.perf_counter()
    t_data, d_data = np.asarray(t_data, float), np.asarray(d_data, float)
    if not (isinstance(starts, int) and starts >= 1):
        raise ConfigError(f"fit.starts must be an integer >= 1, got {starts!r}")
    # the preflight's softest-law bound wants a compliance: under a history, strain / peak stress
    d_check = d_data if stress is None else d_data / np.max(np.abs(np.asarray(stress, float)))
    cfg = preflight(scene_raw, t_data, d_check, n_kelvin, shear_ratio, free, overrides)
    check_method(method, cfg, shear_ratio)
    if stress is not None:  # the data's own history: every point, no ramp shift
        bulk = fit_bulk((t_data, d_data, np.asarray(stress, float)), n_kelvin, starts=16)
    else:
        ramp = float(cfg.get("load", {}).get("ramp", 0.0))
        keep = t_data >= 2.0 * ramp  # the points the loss uses
        bulk = fit_bulk((t_data[keep], d_data[keep]), n_kelvin, starts=16)
    guess = contact_from_bulk(bulk, 2.0 * cfg["particles"]["radius"])
    if seeds is None:
        prob = make_problem(
            scene_raw, t_data, d_data, guess, shear_ratio, free, checkpoint, overrides, stress
        )
    else:
        seeds = check_seeds(seeds)
        members = [
            make_problem(
                scene_raw,
                t_data,
                d_data,
                guess,
                shear_ratio,
                free,
                checkpoint,
                list(overrides or []) + [f"{seed_key}={s}"],
                stress,
            )  # fmt: skip
            for s in seeds
        ]
        prob = make_joint_problem(members, seeds)
    theta, rho, factor = prob.theta_fixed, 1.0, None
    if method == "correspondence" or (
        calibrate_first and prob.setup.sim.scene.integrator == "quasistatic"
    ):  # one solve, not one run
        factor = geometry_factor(prob, theta)
    if calibrate_first:
        theta, rho = calibrate(prob, theta, factor)
        prob.theta_fixed = theta
        prob.check_step(theta, f"the calibrated first guess (contact law x {rho:.3g})")
    # what the law is fitted on: the scene's rollout, or its closed form from the factor
    work = prob if method == "simulation" else correspondence_problem(prob, factor)
    thetas = start_points(work, theta, starts, start_spread, seed)
    kw = dict(progress=progress, **refine_kw)
    best, results, losses = multi_start(work, thetas, max_iter, optimizer, **kw)
    res = results[best]
    report = [
        {
            "theta0": th.tolist(),
            "theta": r.theta.tolist(),
            "loss0": r.loss_history[0] if r.loss_history else None,
            "loss": v,
            "iterations": max(len(r.loss_history) - 1, 0),
        }
        for th, r, v in zip(thetas, results, losses, strict=True)
    ]
    d_fit = simulated(prob, res.theta)  # the scene's own run(s) of the fitted law
    se, corr, cond = uncertainty(work, res.theta)
    own, own_se = [], []
    for m in getattr(work, "members", []):  # each packing's own fit, from the joint law
        own.append(refine(m, res.theta, seed_iter, optimizer, **refine_kw))
        own_se.append(uncertainty(m, own[-1].theta)[0])
    if own:  # the data's part of the error: each packing's own fit to the data (DemFit.normal_se)
        se = np.sqrt(np.mean(np.square(own_se), axis=0))
    g_run = run_factor(prob, res.theta, d_fit)
    g, source = (factor, "solve") if factor is not None else (g_run, "run")
    c_err = None if factor is None else correspondence_error(prob, res.theta, factor, d_fit)
    seconds = time.perf_counter() - t0
    return DemFit(
        prob, bulk, guess, rho, res, d_fit, seconds, report, best, se, corr, cond, own,
        g, source, g_run, seed_se=own_se, method=method, correspondence_error=c_err,
    )  # fmt: skip
