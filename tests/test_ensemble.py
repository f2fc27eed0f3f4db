"""Ensembles (dem_jax.ensemble): sweeps, the vmapped batch against its members one by one,
overflow under vmap, sharding over 4 host devices, the HDF5 layout."""

import json
import os
import subprocess
import sys
import textwrap

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dem_jax import creep, ensemble, scenes
from dem_jax.config import ConfigError, apply_overrides, load_toml
from dem_jax.driver import run_config
from dem_jax.rollout import CapacityError, make_rollout, run
from dem_jax.simulate import Material, Scene, make_simulation

CONFIG = "configs/lattice_creep.toml"
# lattice_bench (27 spheres, random initial velocities from scene.seed, shear + friction)
BENCH_SMALL = ["lattice.n=3", "time.steps=300", "time.record_every=50"]
SMALL = ["lattice.counts=[3, 3, 3]", "time.duration=0.01", "time.record_every=50"]
SWEEP = ["contact.normal.k_maxwell=1e3,2e3", "contact.normal.c_kelvin=[20.0,500.0],[40.0,300.0]"]


def _raw(extra=()):
    return apply_overrides(load_toml(CONFIG), SMALL + list(extra))


@pytest.fixture(scope="module")
def member_2e3():
    """The small lattice run by itself with contact.normal.k_maxwell = 2e3 (run_config)."""
    return run_config(
        scenes.resolve_config(apply_overrides(_raw(), ["contact.normal.k_maxwell=2e3"]))
    )


def test_sweep_parsing_product_and_errors():
    sw = ensemble.parse_sweep(SWEEP)
    assert sw == [
        ("contact.normal.k_maxwell", [1e3, 2e3]),
        ("contact.normal.c_kelvin", [[20.0, 500.0], [40.0, 300.0]]),
    ]
    pts = ensemble.sweep_points(sw)
    assert pts[1] == (1e3, [40.0, 300.0]) and pts[2] == (2e3, [20.0, 500.0]) and len(pts) == 4
    cfgs = ensemble.member_configs(_raw(), sw)
    assert [c["contact"]["normal"]["k_maxwell"] for c in cfgs] == [1e3, 1e3, 2e3, 2e3]
    assert cfgs[3]["contact"]["normal"]["c_kelvin"] == [40.0, 300.0]
    for bad in ("time.dt=1e-5,2e-5", "neighbors.capacity=6,8", "contact.scheme=linear,trapezoid"):
        with pytest.raises(ConfigError, match=bad.split("=")[0]):
            ensemble.parse_sweep([bad])
    assert ensemble.parse_sweep(["packing.seed=0,1"]) == [("packing.seed", [0, 1])]
    with pytest.raises(ConfigError, match="twice"):
        ensemble.parse_sweep(["contact.friction=0.1", "contact.friction=0.2"])
    # a different number of Kelvin units cannot share one compiled program
    setup = scenes.build(cfgs[0])
    two = ensemble.member_configs(
        _raw(), ensemble.parse_sweep(["contact.normal.k_kelvin=[2e3,5e3],[2e3]"])
    )
    for c in two:
        c["contact"]["normal"]["c_kelvin"] = c["contact"]["normal"]["c_kelvin"][
            : len(c["contact"]["normal"]["k_kelvin"])
        ]
    with pytest.raises(ConfigError, match="member 1 has a different contact law structure"):
        ensemble.member_materials(two, setup.sim)
    # each member is checked against the scene's stable step, by index
    stiff = ensemble.member_configs(
        _raw(), ensemble.parse_sweep(["contact.normal.k_maxwell=1e3,1e7"])
    )
    with pytest.raises(ConfigError, match="member 1: time.dt"):
        ensemble.member_materials(stiff, setup.sim)


@pytest.mark.slow
def test_batch_equals_members_run_one_by_one():
    """float64: the vmapped batch reproduces each member's own rollout to round-off."""
    cfgs = ensemble.member_configs(_raw(), ensemble.parse_sweep(SWEEP))
    setup = scenes.build(cfgs[0])
    mats = ensemble.member_materials(cfgs, setup.sim)
    systems, rec, _, info = ensemble.run_batch(
        setup.sim, mats, setup.system, setup.steps, setup.record_every, setup.measure,
        chunk_records=3,
    )  # fmt: skip
    assert info == {"overflows": [], "padded": 0}
    assert rec["height"].shape == (4, setup.steps // setup.record_every)
    for i in range(4):
        s_i, r_i, _ = run(
            setup.sim, ensemble.member(mats, i), setup.system, setup.steps, setup.record_every,
            setup.measure, chunk_records=3,
        )  # fmt: skip
        for k in rec:
            np.testing.assert_allclose(rec[k][i], r_i[k], rtol=1e-12, atol=1e-300, err_msg=k)
        np.testing.assert_allclose(systems.pos[i], s_i.pos, rtol=1e-13)
    # the members differ (the batch is not one member repeated)
    assert np.ptp(rec["height"][:, -1]) > 1e-3 * setup.cfg["particles"]["radius"]


def _converging(capacity):
    """4^3 spheres converging on the centre (as in test_engine): neighbour counts rise."""
    r = 1e-3
    spacing, n = 2.6 * r, 4
    g = (np.arange(n) + 0.5) * spacing
    pos = np.stack([x.ravel() for x in np.meshgrid(g, g, g, indexing="ij")], axis=-1)
    pos = pos + np.random.default_rng(0).uniform(-0.1 * r, 0.1 * r, pos.shape)
    vel = -60.0 * (pos - pos.mean(axis=0))
    rad = np.full(len(pos), r)
    m = 1000.0 * 4 / 3 * np.pi * rad**3
    scene = Scene(
        dim=3, box=(n * spacing,) * 3, periodic=(True,) * 3, radius=rad, mass=m,
        inertia=0.4 * m * rad**2, dt=5e-6, capacity=capacity, skin=0.4 * r, shear=False,
        rotation=False,
    )  # fmt: skip
    return pos, vel, scene


@pytest.mark.slow
def test_overflow_is_reported_by_member_and_grown():
    p = [creep.CreepParams(k, k, [2e3, 5e3], [20.0, 500.0]) for k in (1e3, 3e3)]
    mats = ensemble.stack([Material(normal=q) for q in p])
    pos, vel, scene = _converging(capacity=2)
    sim = make_simulation(scene)
    s0 = sim.init(pos, vel, ensemble.member(mats, 0))

    def measure(m, s):
        return {"f": jnp.sum(jnp.maximum(s.contacts.normal.f, 0))}

    with pytest.raises(CapacityError, match=r"member\(s\) \[0, 1\]"):
        ensemble.run_batch(sim, mats, s0, 600, 50, measure, on_overflow="error")
    with pytest.raises(CapacityError, match=r"raise neighbors.capacity to at least \d+ \(still"):
        ensemble.run_batch(sim, mats, s0, 600, 50, measure, max_grow=0)
    with pytest.warns(UserWarning, match=r"member\(s\) \[0, 1\] overflowed"):
        _, rec, sim2, info = ensemble.run_batch(sim, mats, s0, 600, 50, measure, chunk_records=2)
    assert sim2.scene.capacity > 2 and info["overflows"]
    assert info["overflows"][0]["members"] == [0, 1]
    assert info["overflows"][-1]["record"] > 0  # grown from a batched mid-run state
    assert np.all(rec["f"][:, -1] > 0)
    pos, vel, big = _converging(capacity=16)
    simb = make_simulation(big)
    for i in range(2):
        mi = ensemble.member(mats, i)
        _, ref, _ = run(simb, mi, simb.init(pos, vel, mi), 600, 50, measure)
        np.testing.assert_allclose(rec["f"][i], ref["f"], rtol=1e-12)


SHARDED = textwrap.dedent(
    """
    import json, jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    from dem_jax import ensemble, scenes
    from dem_jax.config import apply_overrides, load_toml
    from dem_jax.rollout import run
    assert jax.device_count() == 4, jax.devices()
    raw = apply_overrides(load_toml("{config}"), {small!r})
    sweeps = ensemble.parse_sweep({sweep!r})
    cfgs = ensemble.member_configs(raw, sweeps)
    setup = scenes.build(cfgs[0])
    mats = ensemble.member_materials(cfgs, setup.sim)
    b = len(cfgs)
    args = (setup.sim, mats, setup.system, setup.steps, setup.record_every, setup.measure)
    out = {{"b": b}}
    systems, rec, _, info = ensemble.run_batch(*args, chunk_records=3, shard_over=True)
    out["padded"] = info["padded"]
    out["devices"] = len(systems.pos.sharding.device_set)
    err = 0.0
    for i in range(b):
        _, r_i, _ = run(setup.sim, ensemble.member(mats, i), setup.system, setup.steps,
                        setup.record_every, setup.measure, chunk_records=3)
        for k in rec:
            a, r = np.asarray(rec[k][i]), np.asarray(r_i[k])
            err = max(err, float(np.max(np.abs(a - r) / np.maximum(np.abs(r), 1e-300))))
    out["max_rel_err"] = err
    try:
        ensemble.run_batch(*args, shard_over=True, pad=False)
        out["pad_error"] = None
    except ValueError as e:
        out["pad_error"] = str(e)
    # a seed ensemble (one initial system per member) from a CSV, sharded: 3 members padded to 4
    raw_b = apply_overrides(load_toml("configs/lattice_bench.toml"), {bench!r})
    with open("{csv}", "w") as fh:
        fh.write("scene.seed,contact.normal.k_maxwell\\n0,1e3\\n1,1e3\\n2,2e3\\n")
    res = ensemble.run_ensemble(raw_b, ensemble_csv="{csv}", shard_over=True)
    out["seed_batches"] = res["info"]["batches"]
    out["seed_devices"] = len(res["systems"].pos.sharding.device_set)
    keys, rows = ensemble.read_ensemble_csv("{csv}")
    cfgs_b = ensemble.configs_from_rows(raw_b, keys, rows)
    sim0 = scenes.build(cfgs_b[0]).sim
    err, spread = 0.0, []
    for i, c in enumerate(cfgs_b):
        st = scenes.build(c)
        _, r_i, _ = run(sim0, st.material, st.system, st.steps, st.record_every, st.measure)
        for k in r_i:
            a, r = np.asarray(res["records"][k][i]), np.asarray(r_i[k])
            err = max(err, float(np.max(np.abs(a - r) / np.maximum(np.abs(r), 1e-300))))
        spread.append(float(r_i["mean_normal_force"][-1]))
    out["seed_max_rel_err"] = err
    out["seed_spread"] = spread
    print("RESULT " + json.dumps(out))
    """
)


@pytest.mark.slow
def test_sharded_over_4_host_devices_equals_members(tmp_path, n_members=6):
    """4 forced host devices: the sharded batch (6 members: padded to 8) equals the members run
    one by one with rollout.run, to round-off; so does a sharded seed ensemble from a CSV (one
    initial system per member, 3 members padded to 4)."""
    values = ",".join(f"{1e3 * (1 + 0.25 * i):g}" for i in range(n_members))
    code = SHARDED.format(
        config=CONFIG,
        small=SMALL,
        sweep=[f"contact.normal.k_maxwell={values}"],
        bench=BENCH_SMALL,
        csv=str(tmp_path / "seeds.csv"),
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    env["JAX_PLATFORMS"] = "cpu"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.run(
        [sys.executable, "-c", code], env=env, cwd=root, capture_output=True, text=True,
        timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")][-1]
    out = json.loads(line[len("RESULT ") :])
    assert out["b"] == n_members and out["devices"] == 4
    assert out["padded"] == (-n_members) % 4
    assert out["max_rel_err"] < 1e-12, out
    if n_members % 4:
        assert "not a multiple of the 4 devices" in out["pad_error"]
    else:
        assert out["pad_error"] is None
    assert out["seed_batches"] == [[0, 1, 2]] and out["seed_devices"] == 4
    # round-off: the joint rebuild may order a member's neighbour slots differently from its
    # own run (float64 sums in another order); 1e-10 relative is far above that, far below
    # the members' differences (seeds 0 / 1: different initial velocities)
    assert out["seed_max_rel_err"] < 1e-10, out
    assert len(set(out["seed_spread"])) == 3


def test_run_ensemble_writes_one_hdf5_with_an_ensemble_axis(tmp_path, member_2e3):
    path = tmp_path / "ens.h5"
    res = ensemble.run_ensemble(_raw(), SWEEP[:1], out=str(path))
    n_rec = res["records"]["time"].shape[1]
    with h5py.File(path, "r") as fh:
        assert fh.attrs["ensemble_size"] == 2
        assert json.loads(fh.attrs["ensemble_keys"]) == ["contact.normal.k_maxwell"]
        np.testing.assert_array_equal(fh["sweep/contact.normal.k_maxwell"][()], [1e3, 2e3])
        assert fh["frames/positions"].shape == (2, n_rec, 27, 3)
        assert fh["creep/compliance"].shape == (2, n_rec)
        comp, analytic = fh["creep/compliance"][()], fh["creep/analytic_compliance"][()]
    # member 1 against its own single run: same curve and its own closed form
    one = member_2e3
    np.testing.assert_allclose(comp[1], one["groups"]["creep"]["compliance"], rtol=1e-10)
    np.testing.assert_allclose(
        analytic[1], one["groups"]["creep"]["analytic_compliance"], rtol=1e-12
    )
    assert not np.allclose(analytic[0], analytic[1])


def test_cli_hook_arguments_and_run(tmp_path, capsys):
    """The ``dem-jax run`` hook for ``--sweep`` / ``--ensemble``: the parsed arguments, a CSV run
    through ``dem_jax_cli.main``, errors as exit status 2 on stderr."""
    import argparse

    from dem_jax_cli import main
    from dem_jax_cli.commands import add_ensemble_arguments

    ap = argparse.ArgumentParser()
    ap.add_argument("config")
    ap.add_argument("--out")
    ap.add_argument("--set", action="append", default=[])
    add_ensemble_arguments(ap)
    sets = sum((["--set", s] for s in SMALL), [])
    args = ap.parse_args([CONFIG, "--sweep", "contact.normal.c_maxwell=1e3,2e3"] + sets)
    assert args.sweep == ["contact.normal.c_maxwell=1e3,2e3"] and not args.shard
    assert args.ensemble is None and not args.distributed
    out = tmp_path / "cli.h5"
    csv = _csv(tmp_path, "contact.normal.c_maxwell\n1e3\n2e3\n")
    # the CSV run through the real command line: `dem-jax run CONFIG --ensemble FILE.csv`
    assert main(["run", CONFIG, "--out", str(out), "--ensemble", csv] + sets) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["ensemble_size"] == 2 and len(summary["compliance_final_per_Pa"]) == 2
    assert summary["batches"] == 1 and summary["processes"] == 1
    with h5py.File(out, "r") as fh:
        assert fh["creep/compliance"].shape[0] == 2
    bad = _csv(tmp_path, "contact.normal.c_maxwel\n1e3\n", "bad.csv")
    for extra in (["--ensemble", bad], ["--ensemble", csv, "--sweep", "contact.friction=0.1"]):
        assert main(["run", CONFIG, "--out", str(out)] + extra + sets) == 2
    err = capsys.readouterr().err
    assert "unknown config key 'contact.normal.c_maxwel'" in err
    assert "either --sweep or --ensemble" in err


def test_batched_step_keeps_the_neighbour_rebuild_a_conditional():
    """Under vmap the members rebuild together (Scene.ensemble_axis): the compiled batch still
    branches (an HLO ``conditional``); with the per-member predicate (sync_rebuild=False) vmap
    turns the cond into a select and no conditional is left (the rebuild runs every step)."""
    cfgs = ensemble.member_configs(_raw(), ensemble.parse_sweep(SWEEP[:1]))
    setup = scenes.build(cfgs[0])
    mats = ensemble.member_materials(cfgs, setup.sim)
    systems = ensemble.broadcast(setup.system, 2)
    count = {}
    for sync in (True, False):
        fn = ensemble.ensemble_rollout(setup.sim, setup.measure, 5, 1, 0, sync_rebuild=sync)
        hlo = jax.jit(fn).lower(mats, systems).compile().as_text()
        count[sync] = hlo.count(" conditional(")
    assert count[True] >= 1 and count[False] == 0, count
    assert ensemble.batched(setup.sim).scene.ensemble_axis == ensemble.MEMBER_AXIS
    assert setup.sim.scene.ensemble_axis is None  # the caller's simulation is untouched


def _csv(tmp_path, text, name="ens.csv"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def test_ensemble_csv_parsing_and_errors(tmp_path):
    keys, rows = ensemble.read_ensemble_csv(
        _csv(tmp_path, '# members\ncontact.normal.k_maxwell, contact.normal.c_kelvin\n'
             '1e3, "[20.0, 500.0]"\n\n2e3, "[40.0, 300.0]"\n')
    )  # fmt: skip
    assert keys == ["contact.normal.k_maxwell", "contact.normal.c_kelvin"]
    assert rows == [[1e3, [20.0, 500.0]], [2e3, [40.0, 300.0]]]
    bad = {
        "a,a\n1,2\n": "given twice",
        "contact.normal.k_maxwell\n": "no member rows",
        "contact.normal.k_maxwell,packing.seed\n1e3\n": "row 2: 1 values for the 2 keys",
        "contact.normal.k_maxwell,scene.seed\n1e3,\n": "row 2: empty value for scene.seed",
        "x..y\n1\n": "not a dotted config key",
    }
    for i, (text, msg) in enumerate(bad.items()):
        with pytest.raises(ConfigError, match=msg):
            ensemble.read_ensemble_csv(_csv(tmp_path, text, f"bad{i}.csv"))
    with pytest.raises(ConfigError, match="cannot read"):
        ensemble.read_ensemble_csv(str(tmp_path / "missing.csv"))
    # unknown keys and bad values are named, with the member
    raw = _raw()
    with pytest.raises(ConfigError, match="member 0: unknown config key 'contact.normal.k_maxwel'"):
        ensemble.configs_from_rows(raw, ["contact.normal.k_maxwel"], [[1e3]] * 2, "x")
    with pytest.raises(ConfigError, match="member 0: time.dt must be > 0"):
        ensemble.configs_from_rows(raw, ["time.dt"], [[-1.0]], "x")
    with pytest.raises(ConfigError, match="either --sweep or --ensemble"):
        ensemble.run_ensemble(raw)


def test_csv_seed_ensemble_batches_and_members(tmp_path):
    """Members differing in scene.seed (initial velocities) share one batch, each with its own
    initial system; a member with another dt runs as a second batch. Each member equals its own
    run, and the members differ."""
    raw = apply_overrides(load_toml("configs/lattice_bench.toml"), BENCH_SMALL)
    path = _csv(
        tmp_path, "scene.seed,contact.normal.k_maxwell,time.dt\n0,1e3,1e-5\n1,2e3,1e-5\n"
        "1,1e3,8e-6\n",
    )  # fmt: skip
    out = tmp_path / "seeds.h5"
    with pytest.warns(UserWarning, match=r"run as 2 batches \(\[\[0, 1\], \[2\]\]\)"):
        res = ensemble.run_ensemble(raw, ensemble_csv=path, out=str(out))
    assert res["info"]["batches"] == [[0, 1], [2]]
    keys, rows = ensemble.read_ensemble_csv(path)
    cfgs = ensemble.configs_from_rows(raw, keys, rows)
    sim0 = scenes.build(cfgs[0]).sim
    for i in (0, 1):  # the first batch: one compiled program, a system per member
        st = scenes.build(cfgs[i])
        _, ref, _ = run(sim0, st.material, st.system, st.steps, st.record_every, st.measure)
        # round-off from the joint rebuild's slot order (see the sharded test)
        for k in ref:
            np.testing.assert_allclose(res["records"][k][i], ref[k], rtol=1e-10, err_msg=k)
    f = res["records"]["mean_normal_force"][:, -1]
    assert f[0] != f[1] and f[1] != f[2]
    np.testing.assert_allclose(res["records"]["time"][2, -1], 300 * 8e-6, rtol=1e-12)
    with h5py.File(out, "r") as fh:
        assert json.loads(fh.attrs["batches"]) == [[0, 1], [2]]
        np.testing.assert_array_equal(fh["sweep/scene.seed"][()], [0, 1, 1])
        np.testing.assert_array_equal(fh["sweep/time.dt"][()], [1e-5, 1e-5, 8e-6])
        assert fh["frames/mean_normal_force"].shape == (3, 6)


MULTI_PROCESS = textwrap.dedent(
    """
    import json, sys, jax
    jax.config.update("jax_enable_x64", True)
    pid = int(sys.argv[1])
    jax.distributed.initialize("127.0.0.1:" + sys.argv[2], num_processes=2, process_id=pid)
    from dem_jax import ensemble
    from dem_jax.config import apply_overrides, load_toml
    raw = apply_overrides(load_toml("{config}"), {small!r})
    res = ensemble.run_ensemble(raw, {sweep!r}, out=sys.argv[3], shard_over=True)
    info = dict(res["info"], processes=jax.process_count(), devices=jax.device_count())
    info["compliance"] = res["groups"]["creep"]["compliance"][:, -1].tolist()
    print("RESULT " + json.dumps(info))
    """
)


@pytest.mark.slow
def test_two_processes_jax_distributed_shard_and_write_once(tmp_path, member_2e3):
    """jax.distributed on the CPU: 2 processes x 2 host devices, the ensemble sharded over the
    4 global devices; every process gathers the same records, process 0 alone writes the HDF5,
    which equals member 1 run by itself."""
    import socket

    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        port = str(sk.getsockname()[1])
    sweep = ["contact.normal.k_maxwell=1e3,2e3,1.5e3"]
    code = MULTI_PROCESS.format(config=CONFIG, small=SMALL, sweep=sweep)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    env["JAX_PLATFORMS"] = "cpu"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = tmp_path / "mp.h5"
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code, str(i), port, str(out)],
            env=env,
            cwd=root,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        for i in range(2)
    ]
    results = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=600)
        assert p.returncode == 0, stderr[-3000:]
        line = [x for x in stdout.splitlines() if x.startswith("RESULT ")][-1]
        results.append(json.loads(line[len("RESULT ") :]))
    assert [r["processes"] for r in results] == [2, 2] and results[0]["devices"] == 4
    assert results[0]["padded"] == 1  # 3 members on 4 devices
    assert results[0]["compliance"] == results[1]["compliance"]  # the same gathered records
    # one HDF5 and (frames) one XDMF per member, from process 0; no leftovers
    xdmfs = [f"mp.member-{m}.xdmf" for m in range(3)]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mp.h5", *xdmfs]
    one = member_2e3
    with h5py.File(out, "r") as fh:
        np.testing.assert_allclose(
            fh["creep/compliance"][1], one["groups"]["creep"]["compliance"], rtol=1e-10
        )


def _disc_packing(seed, capacity, skin_factor):
    """16 polydisperse discs (radii 1 mm +- 15 %, drawn from ``seed``) on a 4 x 4 grid of a
    periodic square, touching and overlapping their neighbours, with random velocities:
    a scene whose radii, masses and inertia depend on the seed, box and law do not."""
    rng = np.random.default_rng(seed)
    r0, n = 1e-3, 4
    rad = r0 * (1.0 + 0.3 * (rng.random(n * n) - 0.5))
    spacing = 2.0 * r0
    g = (np.arange(n) + 0.5) * spacing
    pos = np.stack([x.ravel() for x in np.meshgrid(g, g, indexing="ij")], axis=-1)
    vel = rng.uniform(-0.02, 0.02, pos.shape)
    m = 1000.0 * np.pi * rad**2 * 1e-3
    scene = Scene(
        dim=2, box=(n * spacing,) * 2, periodic=(True, True), radius=rad, mass=m,
        inertia=0.5 * m * rad**2, dt=2e-6, capacity=capacity, skin=skin_factor * r0,
        friction=True,
    )  # fmt: skip
    return pos, vel, scene


DISC_LAW = creep.CreepParams(2e3, 5.0, [4e3], [2.0])
DISC_MAT = Material(DISC_LAW, jax.tree_util.tree_map(lambda x: 0.5 * x, DISC_LAW), mu=0.4)


def _disc_setups(seeds):
    from dem_jax.scenes.setup import Setup

    def measure(m, s):
        return {"ke": 0.5 * jnp.sum(s.particles.mass[:, None] * s.vel**2), "pos": s.pos}

    out = []
    for k, seed in enumerate(seeds):  # capacity and skin differ per member: merged
        pos, vel, scene = _disc_packing(seed, capacity=6 + 2 * (k % 2), skin_factor=0.2 + 0.1 * k)
        sim = make_simulation(scene)
        out.append(Setup(sim, DISC_MAT, sim.init(pos, vel, DISC_MAT), 600, 50, measure, None, {}))
    return out


def test_packings_of_different_radii_run_as_one_program_equal_to_one_by_one():
    """Per-particle radius, mass and inertia are state leaves: packings that differ in them
    (and in capacity and skin) make one batch (batch_plan), whose curves equal a member run
    by itself on its own scene (members 0 and 3: the smallest and largest capacity and skin);
    the program does not depend on the radii, and a 4-member batch lowers to a program of the
    same size as a 2-member one (nothing per member in it)."""
    from dem_jax import batch_plan

    setups = _disc_setups([0, 1, 2, 3])
    assert not batch_plan.same_scene(setups[0].sim.scene, setups[1].sim.scene)
    assert batch_plan.batchable(setups[0].sim.scene, setups[1].sim.scene)
    bt = batch_plan._merged(batch_plan.Batch([0, 1, 2, 3], setups))
    sim = bt.setups[0].sim
    assert all(batch_plan.same_scene(s.sim.scene, sim.scene) for s in bt.setups)
    assert sim.scene.capacity == 8 and sim.scene.skin == 0.2e-3
    st0 = setups[0]
    mats = ensemble.broadcast(DISC_MAT, 4)
    systems = ensemble.stack([s.system for s in bt.setups])
    _, rec, _, info = ensemble.run_batch(
        sim, mats, systems, st0.steps, st0.record_every, st0.measure, system_batched=True
    )
    assert info["overflows"] == []
    for i in (0, 3):  # the extremes (capacity 6 / 8, skin 0.2 / 0.5 mm): one compile each
        st = setups[i]
        _, ref, _ = run(st.sim, DISC_MAT, st.system, st.steps, st.record_every, st.measure)
        for k in ref:  # round-off only: slot order after the joint rebuilds
            np.testing.assert_allclose(rec[k][i], ref[k], rtol=1e-10, atol=1e-16, err_msg=k)
    assert np.ptp(rec["ke"][:, -1]) > 0.05 * np.mean(rec["ke"][:, -1])  # the members differ

    def text(b):
        fn = ensemble.ensemble_rollout(sim, st0.measure, 10, 1, system_axis=0)
        return jax.jit(fn).lower(ensemble.broadcast(DISC_MAT, b), stack(b)).as_text()

    def stack(b):
        return ensemble.stack([s.system for s in bt.setups[:b]])

    assert len(text(2)) == len(text(4))
    # one member's program is the same text whatever its radii (none is a constant in it)
    one = [
        jax.jit(make_rollout(s.sim, st0.measure, 10, 1)).lower(DISC_MAT, s.system).as_text()
        for s in bt.setups[:2]
    ]
    assert one[0] == one[1]
