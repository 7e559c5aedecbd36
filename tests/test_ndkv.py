"""n-dimensional k-vector: orthogonal range searches against brute force."""

import numpy as np
import pytest

from startrack.identify.ndkv import NDKVector


def _brute(data, lo, hi):
    return np.flatnonzero(np.all((data >= lo) & (data <= hi), axis=1))


@pytest.mark.parametrize("dist", ["uniform", "clustered", "ties", "correlated"])
def test_random_3d_boxes_match_brute_force(dist):
    rng = np.random.default_rng(10)
    m = 40000  # three blocks of the blocked copies (BLOCK = 16384)
    if dist == "uniform":
        data = rng.uniform(-1, 1, (m, 3))
    elif dist == "correlated":  # as sorted dihedral angles: boxes whose hits fill much of their window
        x = rng.uniform(-1, 1, m)
        data = np.column_stack([x, x + rng.normal(0, 0.003, m), x + rng.normal(0, 0.003, m)])
    elif dist == "clustered":
        data = np.concatenate([rng.normal(0, 0.01, (m // 2, 3)), rng.exponential(1.0, (m - m // 2, 3))])
    else:  # many exact ties, and box edges falling exactly on values
        data = rng.integers(0, 50, (m, 3)).astype(float) / 7.0
    kv = NDKVector.build(data)
    q = 300
    centre = data[rng.integers(0, m, q)] + rng.normal(0, 0.02, (q, 3))
    half = rng.uniform(0.0, 0.2, (q, 3))
    lo, hi = centre - half, centre + half
    if dist == "ties":
        lo, hi = np.round(lo * 7) / 7, np.round(hi * 7) / 7
    offsets, rows = kv.query_many(lo, hi)
    off_v, rows_v, values = kv.query_many_values(lo, hi)
    np.testing.assert_array_equal(off_v, offsets)
    np.testing.assert_array_equal(rows_v, rows)
    np.testing.assert_array_equal(values, data[rows].astype(np.float32))  # the entries' float32 copies
    counts, first = kv.count_many(lo, hi, max_keep=2)
    counts1, last = kv.count_many(lo, hi, max_keep=1)
    sizes = kv.window_sizes(lo, hi)
    positions = np.argsort(np.stack([np.argsort(data[:, d], kind="stable") for d in range(3)]), axis=1)
    for t in range(q):
        want = _brute(data, lo[t], hi[t])
        # in ascending sorted position of the dimension with the smallest window (the first such)
        in_order = want[np.argsort(positions[np.argmin(sizes[t])][want])]
        np.testing.assert_array_equal(rows[offsets[t] : offsets[t + 1]], in_order)
        np.testing.assert_array_equal(first[t][first[t] >= 0], in_order[:2])
        assert counts1[t] == want.size and (want.size == 0 or last[t, 0] == in_order[-1])
        got = np.sort(rows[offsets[t] : offsets[t + 1]])
        np.testing.assert_array_equal(got, want)
        assert counts[t] == want.size
        assert set(first[t][first[t] >= 0]) <= set(want) and np.sum(first[t] >= 0) == min(2, want.size)
        # the O(1) counts are upper bounds per dimension
        for d in range(3):
            assert sizes[t, d] >= np.count_nonzero((data[:, d] >= lo[t, d]) & (data[:, d] <= hi[t, d]))
    np.testing.assert_array_equal(np.sort(kv.query(lo[0], hi[0])), _brute(data, lo[0], hi[0]))
    # the order is checked both where a box's many hits lie close together in sorted position (placed
    # by position) and where they are spread (sorted); "dense": within 8 positions a hit
    best = np.argmin(sizes, axis=1)
    hits = [_brute(data, lo[t], hi[t]) for t in range(q)]
    spans = [(np.ptp(positions[best[t]][h]) + 1 if h.size else 0, h.size) for t, h in enumerate(hits)]
    dense = [n > 32 and span <= 8 * n for span, n in spans]
    if dist == "correlated":
        assert any(dense)
    if dist == "uniform":
        assert any(n > 32 and not d for (_, n), d in zip(spans, dense))


def test_boxes_outside_empty_and_everything():
    rng = np.random.default_rng(11)
    data = rng.uniform(0, 1, (1000, 2))
    kv = NDKVector.build(data, n_bins=17)
    assert kv.query([2, 2], [3, 3]).size == 0
    assert kv.query([-3, -3], [-2, -2]).size == 0
    assert kv.query([0.5, 0.5], [0.4, 0.6]).size == 0  # inverted bounds
    np.testing.assert_array_equal(np.sort(kv.query([-1, -1], [2, 2])), np.arange(1000))
    # two dimensions (the general scan), several boxes at once, with their values
    rng_lo = rng.uniform(-0.1, 1.0, (50, 2))
    rng_hi = rng_lo + rng.uniform(-0.05, 0.4, (50, 2))
    offsets, rows, values = kv.query_many_values(rng_lo, rng_hi)
    for t in range(50):
        got = rows[offsets[t] : offsets[t + 1]]
        np.testing.assert_array_equal(np.sort(got), _brute(data, rng_lo[t], rng_hi[t]))
    np.testing.assert_array_equal(values, data[rows].astype(np.float32))  # the entries' float32 copies
    # a box exactly on the extreme values
    lo, hi = data.min(axis=0), data.max(axis=0)
    np.testing.assert_array_equal(np.sort(kv.query(lo, hi)), np.arange(1000))


def test_round_trip_through_arrays_and_bad_input():
    rng = np.random.default_rng(12)
    data = rng.uniform(0, 1, (500, 3))
    kv = NDKVector.build(data)
    kv2 = NDKVector.from_arrays(data, kv.arrays())
    np.testing.assert_array_equal(np.sort(kv2.query([0.1] * 3, [0.6] * 3)), _brute(data, [0.1] * 3, [0.6] * 3))
    with pytest.raises(ValueError, match="finite"):
        NDKVector.build(np.array([[0.0, np.nan]]))
    with pytest.raises(ValueError, match=r"\(M, n\)"):
        NDKVector.build(np.zeros(5))
    with pytest.raises(ValueError, match="box bounds"):
        kv.query([0, 0], [1, 1])
    with pytest.raises(ValueError, match="do not match"):
        NDKVector.from_arrays(data[:10], kv.arrays())
    empty = NDKVector.build(np.zeros((0, 3)))
    assert empty.query([0, 0, 0], [1, 1, 1]).size == 0


@pytest.mark.jit  # the scan kernels called on their own
def test_unique_box_scans_stop_at_the_second_row_and_agree_with_the_count():
    """The scans a uniqueness test makes, ``_scan(stop_at=2)`` and NDSIA's 3-D ``_unique_row3`` (the box as
    scalars): the count up to 2 of the full scan, and the box's row when it holds exactly one, against brute
    force; also on boxes whose edges lie within float32 rounding of a point (the float64 data decide)."""
    from startrack.identify.ndkv_kernels import _scan, _unique_row3

    rng = np.random.default_rng(5)
    data = rng.uniform(0, 1, (20000, 3))
    kv = NDKVector.build(data)
    q = 400
    centre = data[rng.integers(0, data.shape[0], q)] + rng.normal(0, 0.01, (q, 3))
    half = rng.uniform(0.0, 0.03, (q, 3)) ** 2 * 30  # many empty or single-row boxes, some crowded
    lo, hi = centre - half, centre + half
    rows = rng.integers(0, data.shape[0], 100)  # boxes with an edge one float64 ulp inside or outside a point
    for side in (-1.0, 1.0):
        edge = np.nextafter(data[rows], data[rows] + side * np.inf)
        lo = np.concatenate([lo, edge])
        hi = np.concatenate([hi, edge + rng.uniform(0.0, 2e-3, (rows.size, 3))])
    counts, _ = kv.count_many(lo, hi, max_keep=1)
    args = (kv.entries, kv.values, kv.fence, kv.kvs, kv.z0, kv.inv_h, kv.n_bins)
    seen = set()
    for t in range(lo.shape[0]):
        want = _brute(data, lo[t], hi[t])
        out = np.full(1, -1, np.int64)
        got = _scan(data, *args, lo[t], hi[t], out, 1, 2)
        assert got == min(want.size, 2) == min(counts[t], 2)
        n3, row3 = _unique_row3(data, *args, *lo[t], *hi[t])
        assert n3 == got
        assert row3 == (want[0] if want.size == 1 else -1)
        if want.size == 1:
            assert out[0] == want[0]
        seen.add(min(want.size, 2))
    assert seen == {0, 1, 2}
    for t in range(q, lo.shape[0]):  # the nudged edges include (side < 0) or exclude the point
        side = -1.0 if t < q + rows.size else 1.0
        assert (rows[(t - q) % rows.size] in _brute(data, lo[t], hi[t])) == (side < 0)


def test_box_edges_within_float32_rounding_follow_the_float64_data():
    """The entries hold float32 copies of the values: a box edge one float64 ulp inside or outside a
    value (far below float32's rounding) must still include or exclude it as the float64 data say."""
    rng = np.random.default_rng(12)
    data = rng.uniform(0.1, 3.0, (30000, 3))
    kv = NDKVector.build(data)
    rows = rng.integers(0, data.shape[0], 200)
    half = rng.uniform(1e-4, 1e-2, (200, 3))
    for side in (-1.0, 1.0):  # the edges on each point's values, nudged one ulp in or out
        lo = np.nextafter(data[rows], data[rows] + side * np.inf)
        hi = lo + half
        other = (data[rows] - half, np.nextafter(data[rows], data[rows] - side * np.inf))  # the upper edge on it
        lo_b, hi_b = np.where(rng.random((200, 3)) < 0.5, (lo, hi), other)
        offsets, got = kv.query_many(lo_b, hi_b)
        counts, _ = kv.count_many(lo_b, hi_b)
        for t in range(200):
            want = _brute(data, lo_b[t], hi_b[t])
            np.testing.assert_array_equal(np.sort(got[offsets[t] : offsets[t + 1]]), want)
            assert counts[t] == want.size
            assert (rows[t] in want) == (side < 0), (t, side)


@pytest.mark.parametrize("max_rows", [0, 1, 37, 500])
def test_boxes_over_max_rows_come_back_empty_and_the_rest_whole(max_rows):
    """``query_many_values(max_rows=)``: a box with more rows than ``max_rows`` (brute count) is empty, every
    other box gives exactly the unlimited query's rows and values, in its order."""
    rng = np.random.default_rng(21)
    m = 40000  # several blocks, so that a stopped scan leaves blocks unread
    data = rng.uniform(0, 1, (m, 3))
    kv = NDKVector.build(data)
    centre = rng.uniform(0, 1, (60, 3))
    half = np.concatenate([rng.uniform(0.0, 0.03, (30, 3)), rng.uniform(0.0, 0.2, (30, 3))])  # few rows, many
    lo, hi = centre - half, centre + half
    full_off, full_rows, full_vals = kv.query_many_values(lo, hi)
    off, rows, vals = kv.query_many_values(lo, hi, max_rows=max_rows)
    sizes = np.diff(full_off)
    assert np.any(sizes > max_rows) and (max_rows == 0 or np.any((sizes > 0) & (sizes <= max_rows)))
    for t in range(lo.shape[0]):
        assert sizes[t] == _brute(data, lo[t], hi[t]).size
        got, want = slice(off[t], off[t + 1]), slice(full_off[t], full_off[t + 1])
        if sizes[t] > max_rows:
            assert off[t + 1] == off[t]
        else:
            np.testing.assert_array_equal(rows[got], full_rows[want])
            np.testing.assert_array_equal(vals[got], full_vals[want])
    with pytest.raises(ValueError, match="max_rows"):
        kv.query_many_values(lo, hi, max_rows=-1)
