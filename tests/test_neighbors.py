"""Neighbour lists (dem_jax.neighbors) and periodic geometry (dem_jax.space).

The cell search is checked against the all-pairs reference slot by slot and against an
independent numpy brute force (min image written out again here), on polydisperse random
configurations in 2D and 3D with particles close to the periodic faces (pairs that wrap), free
axes with particles slightly outside the box, and boxes with few cells per axis.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dem_jax.neighbors import match_slots, neighbor_list
from dem_jax.space import displacement_fn, wrap_fn

PAD = 0.05  # skin, m
R_MAX = 0.3  # m


def brute_force(pos, rad, box, periodic, pad):
    """(P, P) bool: |d| < r_i + r_j + pad, min image on periodic axes (numpy, float64)."""
    pos = np.asarray(pos, np.float64)
    d = pos[None, :, :] - pos[:, None, :]
    for a, p in enumerate(periodic):
        if p:
            d[..., a] -= box[a] * np.round(d[..., a] / box[a])
    cut = rad[:, None] + rad[None, :] + pad
    hit = np.sum(d * d, axis=-1) < cut * cut
    np.fill_diagonal(hit, False)
    return hit


def pairs_of(idx):
    idx = np.asarray(idx)
    n = idx.shape[0]
    return {(i, int(j)) for i in range(n) for j in idx[i] if j != n}


def scene(seed, box, periodic, n, near_faces=0.25, outside=0.1):
    """Random polydisperse particles; a fraction sits within 0.3 m of a face of a periodic axis;
    on free axes some lie up to `outside` m outside [0, L)."""
    rng = np.random.default_rng(seed)
    box = np.asarray(box, float)
    dim = box.size
    pos = rng.uniform(0, 1, (n, dim)) * box
    rad = rng.uniform(0.1, R_MAX, n)
    k = int(near_faces * n)
    for i in range(k):
        a = rng.integers(dim)
        if periodic[a]:
            pos[i, a] = rng.choice([rng.uniform(0, 0.3), box[a] - rng.uniform(0, 0.3)])
    for a, p in enumerate(periodic):
        if not p:
            sel = rng.random(n) < 0.1
            pos[sel, a] = np.where(
                rng.random(sel.sum()) < 0.5,
                -rng.uniform(0, outside, sel.sum()),
                box[a] + rng.uniform(0, outside, sel.sum()),
            )
    return pos[rng.permutation(n)], rad


CASES = [
    # (box, periodic, n, seeds)
    pytest.param((6.0, 5.0, 7.0), (True, True, True), 500, (0, 1, 2), id="3d-periodic"),
    pytest.param((6.0, 7.0, 5.0), (False, True, False), 500, (3,), id="3d-mixed-last-free"),
    # first axis 1.4 m: 2 cells of the 0.65 m range; last axis 2.0 m: 3 cells of range / 2,
    # fewer than a 5-cell strip (the strip is the whole row)
    pytest.param((1.4, 4.0, 2.0), (True, False, True), 120, (4,), id="3d-mixed-few-cells"),
    pytest.param((9.0, 8.0), (True, True), 400, (5, 6), id="2d-periodic"),
    pytest.param((1.5, 8.0), (True, False), 150, (7,), id="2d-2cells-free-last"),
    pytest.param((20.0,), (True,), 60, (8,), id="1d-periodic"),
]


@pytest.mark.parametrize("box,periodic,n,seeds", CASES)
def test_cell_equals_all_pairs_and_brute_force(box, periodic, n, seeds):
    box = np.asarray(box)
    capacity = 40
    cell = neighbor_list(box, periodic, capacity, PAD, R_MAX, method="cell")
    ref = neighbor_list(box, periodic, capacity, PAD, R_MAX, method="all_pairs")
    build_cell, build_ref = cell.build, ref.build  # jitted already
    nl_c = nl_r = None
    wrapped_pairs = 0
    for seed in seeds:
        pos, rad = scene(seed, box, periodic, n)
        if nl_c is None:  # one allocation per case; later seeds reuse the compiled build
            nl_c = cell.allocate(pos, rad, cell_capacity=3 * n // 4)
            nl_r = ref.allocate(pos, rad)
        nl_c = build_cell(jnp.asarray(pos), jnp.asarray(rad), nl_c)
        nl_r = build_ref(jnp.asarray(pos), jnp.asarray(rad), nl_r)
        assert not bool(nl_c.overflow) and not bool(nl_r.overflow)
        idx_c, idx_r = np.asarray(nl_c.idx), np.asarray(nl_r.idx)
        assert idx_c.dtype == np.int32 and idx_c.shape == (n, capacity)
        np.testing.assert_array_equal(idx_c, idx_r)  # slot by slot
        assert int(nl_c.max_count) == int(nl_r.max_count)

        hit = brute_force(pos, rad, box, periodic, PAD)
        listed = pairs_of(idx_c)
        expected = {(int(i), int(j)) for i, j in zip(*np.nonzero(hit), strict=True)}
        assert listed == expected  # every listed pair is within the cutoff, and vice versa
        assert int(nl_c.max_count) == hit.sum(axis=1).max()
        assert all((j, i) in listed for i, j in listed)  # full list
        # rows ascending, sentinel last
        assert np.all(np.diff(idx_c, axis=1) >= 0)
        assert np.all((idx_c[:, 1:] > idx_c[:, :-1]) | (idx_c[:, 1:] == n))
        for a, p in enumerate(periodic):
            if p:
                i, j = np.array(sorted(listed)).T
                wrapped_pairs += np.sum(np.abs(pos[j, a] - pos[i, a]) > box[a] / 2)
    if any(periodic):
        assert wrapped_pairs > 0  # the configurations did exercise pairs across the boundary


@pytest.mark.parametrize("x64", [True, False])
def test_sort_fallbacks_for_large_systems(monkeypatch, x64):
    # pretend n_cells * P does not fit an int32 key: int64 key (x64) or a two-operand sort
    import dem_jax.neighbors as nb

    monkeypatch.setattr(nb, "_PACKED_KEY_LIMIT", 1 if x64 else 0)
    box, periodic = np.array([6.0, 5.0, 7.0]), (True, True, True)
    pos, rad = scene(10, box, periodic, 300)
    nl = nb.neighbor_list(box, periodic, 32, PAD, R_MAX).allocate(pos, rad)
    hit = brute_force(pos, rad, box, periodic, PAD)
    assert pairs_of(nl.idx) == {(int(i), int(j)) for i, j in zip(*np.nonzero(hit), strict=True)}


def test_float32_positions():
    box = np.array([6.0, 5.0, 7.0])
    periodic = (True, False, True)
    pos, rad = scene(11, box, periodic, 400)
    pos32, rad32 = jnp.asarray(pos, jnp.float32), jnp.asarray(rad, jnp.float32)
    cell = neighbor_list(box, periodic, 32, PAD, R_MAX)
    nl32 = cell.allocate(pos32, rad32)
    ref32 = neighbor_list(box, periodic, 32, PAD, R_MAX, method="all_pairs").allocate(pos32, rad32)
    assert nl32.ref_pos.dtype == jnp.float32
    np.testing.assert_array_equal(nl32.idx, ref32.idx)
    # float32 rounding (~1e-6 m here) may only decide pairs this close to the cutoff
    hit = brute_force(pos, rad, box, periodic, PAD)
    d_cut = np.sqrt(np.maximum(0, _dist2(pos, box, periodic))) - (rad[:, None] + rad[None, :] + PAD)
    near = np.abs(d_cut) < 1e-5
    exact = {(int(i), int(j)) for i, j in zip(*np.nonzero(hit), strict=True)}
    assert all(near[i, j] for i, j in pairs_of(nl32.idx) ^ exact)
    up = cell.update(pos32 + 1e-4, rad32, nl32)
    assert up.ref_pos.dtype == jnp.float32 and int(up.n_builds) == 1


def _dist2(pos, box, periodic):
    d = pos[None, :, :] - pos[:, None, :]
    for a, p in enumerate(periodic):
        if p:
            d[..., a] -= box[a] * np.round(d[..., a] / box[a])
    return np.sum(d * d, axis=-1)


def test_capacity_overflow():
    box = np.array([6.0, 6.0, 6.0])
    periodic = (True,) * 3
    pos, rad = scene(12, box, periodic, 400)
    need = brute_force(pos, rad, box, periodic, PAD).sum(axis=1).max()
    for method in ("cell", "all_pairs"):
        # a roomy cell_capacity, so that only the partner capacity can overflow here
        fns = neighbor_list(
            box, periodic, int(need) - 1, PAD, R_MAX, method=method, cell_capacity=200
        )
        with pytest.raises(ValueError, match="capacity"):
            fns.allocate(pos, rad)
        # in jit: allocate roomy, then a compressed configuration overflows; the flag is sticky
        nl = fns.allocate(pos, rad, capacity=int(need))
        assert not bool(nl.overflow) and int(nl.max_count) == need
        build = fns.build
        dense = build(jnp.asarray(0.5 * pos), jnp.asarray(rad), nl)
        assert bool(dense.overflow) and int(dense.max_count) > need
        assert int(dense.max_count) == brute_force(0.5 * pos, rad, box, periodic, PAD).sum(1).max()
        again = build(jnp.asarray(pos), jnp.asarray(rad), dense)
        assert bool(again.overflow) and int(again.max_count) == need
        np.testing.assert_array_equal(again.idx, nl.idx)  # the list itself is rebuilt


def test_cell_capacity_overflow():
    box = np.array([6.0, 6.0, 6.0])
    periodic = (True,) * 3
    pos, rad = scene(13, box, periodic, 300)
    fns = neighbor_list(box, periodic, 64, PAD, R_MAX)
    nl = fns.allocate(pos, rad)
    with pytest.raises(ValueError, match="cell_capacity"):
        fns.allocate(pos, rad, cell_capacity=int(nl.max_cell_count) - 1)
    # pile a third of the particles into one small region: a strip overfills
    crowd = pos.copy()
    crowd[:100] = 3.0 + np.random.default_rng(0).uniform(-0.3, 0.3, (100, 3))
    out = fns.build(jnp.asarray(crowd), jnp.asarray(rad * 0.2), nl)
    assert bool(out.overflow)
    assert int(out.max_cell_count) > nl.cell_capacity
    assert int(out.max_count) <= 64  # the partner capacity alone would not have overflowed
    # a radius beyond r_max makes the cells too small: flagged too
    big = fns.build(jnp.asarray(pos), jnp.asarray(rad).at[0].set(1.5 * R_MAX), nl)
    assert bool(big.overflow)


def test_update_rebuilds_only_beyond_half_skin():
    box = np.array([6.0, 5.0, 7.0])
    periodic = (True, True, False)
    pos, rad = scene(14, box, periodic, 400)
    fns = neighbor_list(box, periodic, 40, PAD, R_MAX)
    nl = fns.allocate(pos, rad)
    assert int(nl.n_builds) == 1
    update = fns.update
    rng = np.random.default_rng(1)
    small = pos + rng.uniform(-1, 1, pos.shape) * (0.45 * PAD / np.sqrt(3))
    nl2 = update(jnp.asarray(small), jnp.asarray(rad), nl)
    assert int(nl2.n_builds) == 1
    np.testing.assert_array_equal(nl2.ref_pos, nl.ref_pos)
    np.testing.assert_array_equal(nl2.idx, nl.idx)
    # crossing a periodic face is no motion (minimum image), even by a whole box length
    shifted = small.copy()
    shifted[:, 0] += box[0]
    shifted[:, 1] -= box[1]
    assert int(update(jnp.asarray(shifted), jnp.asarray(rad), nl).n_builds) == 1
    # one particle beyond half the skin: rebuild, equal to a fresh build
    moved = small.copy()
    moved[7, 2] += 0.55 * PAD
    nl3 = update(jnp.asarray(moved), jnp.asarray(rad), nl2)
    assert int(nl3.n_builds) == 2
    fresh = fns.build(jnp.asarray(moved), jnp.asarray(rad), nl)
    np.testing.assert_array_equal(nl3.idx, fresh.idx)
    np.testing.assert_allclose(nl3.ref_pos, moved)
    # the list stays exact for contacts as long as nobody moved more than half the skin
    hit = brute_force(small, rad, box, periodic, 0.0)
    contacts = {(int(i), int(j)) for i, j in zip(*np.nonzero(hit), strict=True)}
    assert contacts <= pairs_of(nl2.idx)


def test_update_inside_scan():
    box = np.array([6.0, 6.0])
    periodic = (True, True)
    pos, rad = scene(15, box, periodic, 300)
    fns = neighbor_list(box, periodic, 24, PAD, R_MAX)
    nl = fns.allocate(pos, rad)
    vel = jnp.asarray(np.random.default_rng(2).normal(0, 1, pos.shape)) * 0.004  # m/step

    def step(carry, _):
        x, nl = carry
        x = x + vel
        nl = fns.update(x, jnp.asarray(rad), nl)
        return (x, nl), nl.n_builds

    (x, nl_end), builds = jax.jit(lambda x, nl: jax.lax.scan(step, (x, nl), None, length=40))(
        jnp.asarray(pos), nl
    )
    builds = np.asarray(builds)
    assert 1 < builds[-1] < 40  # rebuilt sometimes, not every step
    assert np.all(np.diff(builds) >= 0)
    hit = brute_force(np.asarray(x), rad, box, periodic, 0.0)
    contacts = {(int(i), int(j)) for i, j in zip(*np.nonzero(hit), strict=True)}
    assert contacts <= pairs_of(nl_end.idx)


def test_match_slots_on_permuted_and_changed_rows():
    p = 5  # sentinel
    old = jnp.array([[1, 2, 3, p], [0, 4, p, p], [0, p, p, p], [0, 4, p, p], [1, 3, p, p]])
    new = jnp.array([[3, 1, 4, p], [p, 4, 2, p], [p, p, p, p], [4, 0, p, p], [3, 2, 1, p]])
    src, found = match_slots(old, new, p)
    assert src.dtype == jnp.int32 and found.dtype == jnp.bool_
    want_found = np.array(
        [[1, 1, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0], [1, 1, 0, 0], [1, 0, 1, 0]], dtype=bool
    )
    np.testing.assert_array_equal(found, want_found)
    old_state = old * 10 + jnp.arange(4)  # partner * 10 + old slot
    carried = jnp.where(found, jnp.take_along_axis(old_state, src, axis=1), -1)
    want = [[32, 10, -1, -1], [-1, 41, -1, -1], [-1] * 4, [41, 0, -1, -1], [31, -1, 10, -1]]
    np.testing.assert_array_equal(carried, want)
    # a different new width works too
    src2, found2 = match_slots(old, new[:, :2], p)
    np.testing.assert_array_equal(found2, want_found[:, :2])


def test_match_slots_carries_history_over_a_rebuild():
    box = np.array([5.0, 5.0, 5.0])
    periodic = (True,) * 3
    pos, rad = scene(16, box, periodic, 300)
    fns = neighbor_list(box, periodic, 40, PAD, R_MAX)
    nl = fns.allocate(pos, rad)
    n = pos.shape[0]
    ids = np.arange(n)[:, None]
    key = lambda idx: np.where(idx == n, -1.0, ids * 1000.0 + idx)  # noqa: E731
    old_state = jnp.asarray(key(np.asarray(nl.idx)))[..., None] * jnp.ones(3)  # (P, S, 3)
    moved = pos + np.random.default_rng(3).normal(0, 0.05, pos.shape)
    nl2 = fns.build(jnp.asarray(moved), jnp.asarray(rad), nl)
    src, found = jax.jit(match_slots, static_argnums=2)(nl.idx, nl2.idx, n)
    new_state = jnp.where(
        found[..., None], jnp.take_along_axis(old_state, src[..., None], axis=1), 0.0
    )
    old_pairs, new_idx = pairs_of(nl.idx), np.asarray(nl2.idx)
    expect_found = np.array(
        [[j != n and (i, int(j)) in old_pairs for j in new_idx[i]] for i in range(n)]
    )
    np.testing.assert_array_equal(found, expect_found)
    want = np.where(expect_found, key(new_idx), 0.0)
    np.testing.assert_array_equal(new_state[..., 1], want)
    assert expect_found.any() and (~expect_found & (new_idx != n)).any()


def test_build_and_update_jit_and_compile_once():
    box = np.array([6.0, 6.0, 6.0])
    periodic = (True, True, True)
    pos, rad = scene(17, box, periodic, 300)
    fns = neighbor_list(box, periodic, 32, PAD, R_MAX)
    nl = fns.allocate(pos, rad)
    build, update = fns.build, fns.update  # jit-wrapped by the factory
    eager = jax.jit(lambda x, r, nl: fns.build(x, r, nl))(jnp.asarray(pos), jnp.asarray(rad), nl)
    for k in range(3):
        x = jnp.asarray(pos + 0.005 * k)  # |shift| <= 0.017 m < PAD / 2
        nl_b = build(x, jnp.asarray(rad), nl)
        nl_u = update(x, jnp.asarray(rad), nl)
    np.testing.assert_array_equal(build(jnp.asarray(pos), jnp.asarray(rad), nl).idx, eager.idx)
    # allocate's own build and all calls here share one compilation each
    assert build._cache_size() == 1 and update._cache_size() == 1
    assert int(nl_b.n_builds) == 2 and int(nl_u.n_builds) == 1


def test_space_functions():
    box = np.array([2.0, 3.0, 4.0])
    disp = displacement_fn(box, (True, False, True))
    xi = jnp.array([[0.1, 0.1, 0.1]])
    xj = jnp.array([[1.9, 2.9, 3.95], [0.2, -0.5, 2.2]])
    d = disp(xi, xj)  # broadcasts (1, 3) against (2, 3)
    np.testing.assert_allclose(d, [[-0.2, 2.8, -0.15], [0.1, -0.6, 2.1 - 4.0]], atol=1e-12)
    d32 = disp(xi.astype(jnp.float32), xj.astype(jnp.float32))
    assert d32.dtype == jnp.float32
    np.testing.assert_allclose(d32, d, atol=1e-6)
    wrap = wrap_fn(box, (True, False, True))
    x = jnp.array([[-1e-20, -0.5, 4.0], [5.0, 7.0, -7.9], [1.0, 1.0, 1.0]])
    w = np.asarray(wrap(x))
    assert np.all((w[:, [0, 2]] >= 0) & (w[:, [0, 2]] < box[[0, 2]]))
    np.testing.assert_allclose(w[:, 1], [-0.5, 7.0, 1.0])
    np.testing.assert_allclose(w[1:], [[1.0, 7.0, 0.1], [1.0, 1.0, 1.0]], atol=1e-12)
    # gradient of |d| flows through the displacement (the image shift is piecewise constant)
    g = jax.grad(lambda a: jnp.sum(disp(a, xj[0]) ** 2))(xi[0])
    np.testing.assert_allclose(g, -2 * np.asarray(d[0]), atol=1e-12)


def test_bad_input_is_rejected():
    box = np.array([6.0, 6.0])
    with pytest.raises(ValueError, match="periodic axis 0"):
        neighbor_list(np.array([1.0, 6.0]), (True, True), 8, PAD, R_MAX)
    neighbor_list(np.array([1.0, 6.0]), (False, True), 8, PAD, R_MAX)  # free axis: fine
    with pytest.raises(ValueError, match="method"):
        neighbor_list(box, (True, True), 8, PAD, R_MAX, method="verlet")
    with pytest.raises(ValueError, match="periodic has"):
        neighbor_list(box, (True,), 8, PAD, R_MAX)
    with pytest.raises(ValueError, match="capacity"):
        neighbor_list(box, (True, True), 0, PAD, R_MAX)
    fns = neighbor_list(box, (True, True), 8, PAD, R_MAX)
    with pytest.raises(ValueError, match="shape"):
        fns.allocate(np.zeros((10, 3)), np.full(10, 0.1))
    with pytest.raises(ValueError, match="r_max"):
        fns.allocate(np.ones((10, 2)), np.full(10, 2 * R_MAX))
    # a NaN position (a blown-up run) must not make the search index out of its tables
    pos = np.random.default_rng(0).uniform(0, 6, (50, 2))
    nl = fns.allocate(pos, np.full(50, 0.1))
    pos[3] = np.nan
    out = fns.build(jnp.asarray(pos), jnp.full(50, 0.1), nl)
    assert np.all((np.asarray(out.idx) >= 0) & (np.asarray(out.idx) <= 50))


# ----------------------------------------------------------------------------- the stages


@pytest.mark.parametrize("box,periodic,n,seeds", CASES[:4])
def test_strips_cover_every_neighbour_and_hits_are_the_pairs(box, periodic, n, seeds):
    """Stages 1-4 alone (no slot selection): every brute-force pair (i, j) lies in one of i's
    strips, and the candidate hits are exactly the brute-force pairs, each once (no candidate
    seen twice, so the strips of one particle do not overlap)."""
    from dem_jax import neighbors as nb

    box = np.asarray(box)
    pos, rad = scene(seeds[0], box, periodic, n)
    nl = neighbor_list(box, periodic, 40, PAD, R_MAX).allocate(pos, rad)
    grid, width = nl.grid, nl.cell_capacity
    mode = nb._strip_mode(grid[-1], periodic[-1])
    pos_j, rad_j = jnp.asarray(pos), jnp.asarray(rad)
    co = nb.cell_order(pos_j, grid, box, periodic)
    source, table = nb.strip_table(pos_j, rad_j, co, mode, width)
    lo, n_in, own = nb.strip_ranges(co, grid, periodic, mode)
    assert int(jnp.max(n_in)) <= width
    hit = np.asarray(
        nb.candidate_hits(pos_j, rad_j, table, lo, n_in, own, width, box, periodic, PAD)
    )
    src = np.asarray(source)
    lo, n_in = np.asarray(lo), np.asarray(n_in)
    found = {}
    for i, m, w in zip(*np.nonzero(hit), strict=True):
        j = int(src[lo[i, m] + w])
        found[(int(i), j)] = found.get((int(i), j), 0) + 1
    expected = brute_force(pos, rad, box, periodic, PAD)
    assert set(found) == {(int(i), int(j)) for i, j in zip(*np.nonzero(expected), strict=True)}
    assert max(found.values()) == 1
    in_strip = set()
    for i in range(n):
        for m in range(lo.shape[1]):
            in_strip.update((i, int(src[k])) for k in range(lo[i, m], lo[i, m] + n_in[i, m]))
    assert {p for p in found} <= in_strip


def test_select_slots_takes_the_hits_in_strip_order_and_counts_them():
    """Stage 5 on a synthetic hit array: slot s holds the s-th hit's particle, rows sorted by
    id, the sentinel P in empty slots, and the count includes hits beyond the capacity;
    widths over 32 (two words per strip) included."""
    from dem_jax import neighbors as nb

    rng = np.random.default_rng(0)
    for width in (7, 40):
        n_part, n_strip, slots = 9, 3, 6
        hit = rng.random((n_part, n_strip, width)) < 0.08
        n_src = n_strip * width + 5
        source = rng.permutation(n_src).astype(np.int32) % n_part
        lo = rng.integers(0, 5, (n_part, n_strip)).astype(np.int32)
        for m in range(n_strip):
            lo[:, m] += m * width  # strips do not overlap
        idx, count = nb.select_slots(jnp.asarray(hit), jnp.asarray(lo), jnp.asarray(source), slots)
        for i in range(n_part):
            hits = [
                int(source[lo[i, m] + w])
                for m in range(n_strip)
                for w in range(width)
                if hit[i, m, w]
            ]
            assert int(count[i]) == len(hits)
            kept = sorted(hits[:slots]) + [n_part] * (slots - min(slots, len(hits)))
            assert list(np.asarray(idx[i])) == kept


def test_materialize_keeps_values_and_gradients_and_stores_the_array():
    from dem_jax.fusion import materialize

    x = jnp.linspace(-1.0, 2.0, 7)
    y, z = materialize(jnp.sin(x), jnp.float64(3.0))
    assert np.array_equal(np.asarray(y), np.asarray(jnp.sin(x))) and float(z) == 3.0
    g = jax.grad(lambda v: jnp.sum(materialize(v * v)))(x)
    assert np.array_equal(np.asarray(g), np.asarray(2 * x))
    hlo = jax.jit(lambda v: materialize(jnp.exp(v)) * 2).lower(x).compile().as_text()
    assert "scatter" in hlo  # the store XLA cannot fuse away is what the helper is for
