"""dem_jax.capacity: the neighbour-buffer growth policy and its one exception."""

import pytest

from dem_jax.capacity import GROWTH, CapacityError, Growth, Overflow
from dem_jax.config import ConfigError


def test_growth_rule():
    """new = max(2 x old, observed + 2) for the slots always, for the strip slots when a
    strip overflowed; at allocation (exact counts) the old size is the floor."""
    rows = Overflow(count=9, capacity=8, cell_count=10, cell_capacity=12)
    assert not rows.cells
    assert GROWTH.sizes(rows) == (16, None)
    assert GROWTH.sizes(rows._replace(count=30)) == (32, None)
    assert GROWTH.sizes(rows, exact=True) == (11, None)
    strip = rows._replace(cell_count=40)  # count is then only a lower bound: slots grow too
    assert strip.cells
    assert GROWTH.sizes(strip) == (16, 42)
    assert GROWTH.sizes(strip, exact=True) == (11, 42)
    assert Growth(factor=1.0, margin=4).sizes(rows) == (13, None)


def test_give_up_names_the_key_and_is_a_config_error():
    over = Overflow(count=9, capacity=8, cell_count=3, cell_capacity=12)
    assert GROWTH.next(over, GROWTH.retries - 1) == (16, None)
    with pytest.raises(CapacityError, match=r"raise neighbors.capacity to at least 9 \(still") as e:
        GROWTH.next(over, GROWTH.retries)
    assert e.value.overflow == over
    assert isinstance(e.value, ConfigError) and isinstance(e.value, RuntimeError)
    with pytest.raises(CapacityError, match=r"member\(s\) \[3\]: .*on_overflow = 'grow'"):
        GROWTH.next(over, 0, on_overflow="error", where="in ensemble member(s) [3]")
    cells = over._replace(cell_count=20)
    with pytest.raises(CapacityError, match=r"raise neighbors.cell_capacity to at least 20"):
        GROWTH.next(cells, 0, on_overflow="error")


@pytest.mark.slow
def test_bench_overflow_grows_and_times_the_run_of_the_larger_capacity():
    """A lattice squeezed to 0.76 of its contact spacing and shaken: diagonal neighbours come
    within range during the run (6 at t = 0, ~14 later). The bench grows its buffers, and the
    run it times gives what a run started at the grown capacity gives."""
    from dem_jax.bench import bench_config, run_bench

    sets = ["lattice.spacing=0.76", "lattice.velocity=1.0"]
    rec = run_bench(bench_config(n=4, steps=100, overrides=sets))
    assert rec["capacity"] > 8
    with pytest.raises(CapacityError, match="neighbors.capacity"):
        run_bench(bench_config(4, 100, overrides=sets + ["neighbors.on_overflow='error'"]))
    cap = [f"neighbors.capacity={rec['capacity']}"]
    ref = run_bench(bench_config(n=4, steps=100, overrides=sets + cap))
    assert ref["capacity"] == rec["capacity"]
    assert rec["mean_normal_force_final"] == pytest.approx(
        ref["mean_normal_force_final"], rel=1e-12
    )
    assert rec["contacts_mean"] == ref["contacts_mean"]
