"""The 1-D k-vector against a brute-force scan."""

import numpy as np
import pytest

from startrack.identify.kvector import KVector, build_kvector


def brute(y, lo, hi):
    return np.flatnonzero((y >= lo) & (y <= hi))


def check_queries(y, queries):
    kv = build_kvector(y)
    for lo, hi in queries:
        got = kv.query(lo, hi)
        want = brute(y, lo, hi)
        assert np.array_equal(np.sort(got), want), (lo, hi)
        # ascending value order
        assert np.all(np.diff(y[got]) >= 0)
        assert kv.count(lo, hi) == want.size
    lo = np.array([q[0] for q in queries], float)
    hi = np.array([q[1] for q in queries], float)
    starts, ends = kv.bounds_many(lo, hi)
    for t in range(lo.size):
        assert np.array_equal(np.sort(kv.order[starts[t] : ends[t]]), brute(y, lo[t], hi[t]))


def random_queries(rng, y, n):
    span = (y.max() - y.min()) if y.size else 1.0
    centre = rng.uniform(y.min() - 0.1 * span, y.max() + 0.1 * span, n) if y.size else rng.uniform(-1, 1, n)
    width = rng.exponential(span / 50 + 1e-300, n)
    qs = list(zip(centre - width, centre + width))
    # bounds exactly on data values (closed interval)
    if y.size:
        a = rng.choice(y, n)
        b = rng.choice(y, n)
        qs += list(zip(np.minimum(a, b), np.maximum(a, b)))
        qs += [(v, v) for v in rng.choice(y, 20)]
    return qs


@pytest.mark.parametrize("dist", ["uniform", "normal", "exponential", "clustered", "integers"])
def test_random_data_matches_brute_force(dist):
    rng = np.random.default_rng(42)
    n = 3000
    y = {
        "uniform": lambda: rng.uniform(0, 0.5, n),
        "normal": lambda: rng.normal(3.0, 2.0, n),
        "exponential": lambda: rng.exponential(1.0, n) ** 3,
        "clustered": lambda: np.concatenate([rng.normal(0, 1e-6, n // 2), rng.normal(1e3, 1.0, n - n // 2)]),
        "integers": lambda: rng.integers(0, 20, n).astype(float),
    }[dist]()
    check_queries(y, random_queries(rng, y, 300))


def test_edge_cases_empty_beyond_inverted():
    rng = np.random.default_rng(1)
    y = rng.uniform(10, 20, 500)
    kv = build_kvector(y)
    assert kv.query(0, 5).size == 0  # below the data
    assert kv.query(25, 30).size == 0  # above the data
    assert kv.query(15, 14).size == 0  # inverted range
    assert kv.query(np.nan, 15).size == 0  # NaN bound
    assert kv.query(-np.inf, np.inf).size == 500  # everything
    assert kv.query(-1e308, 1e308).size == 500
    assert np.array_equal(np.sort(kv.query(y.min(), y.min())), [np.argmin(y)])
    assert np.array_equal(np.sort(kv.query(y.max(), y.max())), [np.argmax(y)])
    gap_lo = np.sort(y)[100]
    gap_hi = np.sort(y)[101]
    assert kv.query(np.nextafter(gap_lo, np.inf), np.nextafter(gap_hi, -np.inf)).size == 0
    check_queries(y, [(0, 5), (25, 30), (15, 14), (-np.inf, 12), (18, np.inf)])


def test_duplicates_and_all_equal():
    y = np.array([3.0, 1.0, 3.0, 3.0, 2.0, 1.0, 3.0])
    kv = build_kvector(y)
    assert np.array_equal(np.sort(kv.query(3.0, 3.0)), [0, 2, 3, 6])
    assert np.array_equal(np.sort(kv.query(1.0, 2.0)), [1, 4, 5])
    assert kv.query(1.5, 1.9).size == 0
    for c in (0.0, 7.25, -1e-300, 1e300):
        z = np.full(50, c)
        kv = build_kvector(z)
        assert kv.query(c, c).size == 50
        assert kv.query(np.nextafter(c, np.inf), np.inf).size == 0
        assert kv.query(-np.inf, np.nextafter(c, -np.inf)).size == 0


def test_tiny_and_single_arrays():
    kv = build_kvector([])
    assert len(kv) == 0 and kv.query(-1, 1).size == 0 and kv.bounds_many([0.0], [1.0])[0].tolist() == [0]
    kv = build_kvector([0.5])
    assert kv.query(0, 1).tolist() == [0]
    assert kv.query(0.5, 0.5).tolist() == [0]
    assert kv.query(0.6, 1).size == 0
    check_queries(np.array([2.0, -2.0]), [(-3, 3), (-2, -2), (2, 2), (-1.9, 1.9)])


def test_large_offset_rounding():
    """Values far from zero with a tiny spread: the line's rounding is large; the answer stays exact."""
    rng = np.random.default_rng(3)
    y = 1e9 + rng.uniform(0, 1e-5, 1000)
    check_queries(y, random_queries(rng, y, 200))


def test_line_and_k_vector_definition():
    rng = np.random.default_rng(5)
    y = rng.uniform(-1, 1, 777)
    kv = build_kvector(y)
    s = np.sort(y)
    assert np.array_equal(kv.sorted_values, s)
    assert np.array_equal(y[kv.order], s)
    z = kv.m * np.arange(y.size) + kv.q
    assert z[0] < s[0] and z[-1] >= s[-1]
    assert np.array_equal(kv.K, [np.count_nonzero(s <= zj) for zj in z])
    assert kv.K[0] == 0 and kv.K[-1] == y.size


def test_arrays_round_trip_and_validation():
    rng = np.random.default_rng(7)
    y = rng.uniform(0, 1, 100)
    kv = build_kvector(y)
    kv2 = KVector.from_arrays(kv.to_arrays())
    assert np.array_equal(kv2.query(0.2, 0.4), kv.query(0.2, 0.4))
    bad = kv.to_arrays()
    bad["kv_sorted_values"] = bad["kv_sorted_values"][::-1].copy()
    with pytest.raises(ValueError, match="not a valid k-vector"):
        KVector.from_arrays(bad)
    bad = kv.to_arrays()
    bad["kv_K"] = bad["kv_K"][:-1]
    with pytest.raises(ValueError, match="shapes"):
        KVector.from_arrays(bad)


def test_bad_input():
    with pytest.raises(ValueError, match="1-D"):
        build_kvector(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="finite"):
        build_kvector([1.0, np.nan])
    with pytest.raises(ValueError, match="finite"):
        build_kvector([1.0, np.inf])
    with pytest.raises(ValueError, match="same number"):
        build_kvector([1.0, 2.0]).bounds_many([0.0, 1.0], [1.0])
