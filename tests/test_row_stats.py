"""startrack.centroid.row_stats: the rows' robust level and noise from bucketed rows, against the same
statistics read from numpy-sorted rows (np.sort, np.searchsorted: brute truth)."""

import numpy as np
import pytest

from startrack.centroid.background import robust_level_noise
from startrack.centroid.row_stats import P16, P84, P98, robust_level_noise_rows


def _sorted_rows_statistics(rows, clip, tail):
    """The definition of robust_level_noise on each numpy-sorted row, in float32 arithmetic."""
    clip, tail, half = np.float32(clip), np.float32(tail), np.float32(0.5)
    m, n = rows.shape
    level, noise = np.empty(m, np.float32), np.empty(m, np.float32)
    i84, i16, i98 = int(P84 * (n - 1) + 0.5), int(P16 * (n - 1) + 0.5), int(P98 * (n - 1) + 0.5)
    for k, row in enumerate(np.sort(rows, axis=-1)):  # NaN last
        med = row[n // 2]
        spread = half * (row[i84] - row[i16])
        if not spread > 0:
            spread = row[i98] - med
        n_lo = int(np.searchsorted(row, med - clip * spread, side="left"))
        n_keep = max(int(np.searchsorted(row, med + clip * spread, side="right")) - n_lo, 1)
        lev = row[min(n_lo + n_keep // 2, n - 1)]
        hi = row[min(max(n_lo + round(P84 * (n_keep - 1)), 0), n - 1)]
        lo = row[min(max(n_lo + round(P16 * (n_keep - 1)), 0), n - 1)]
        central = half * (hi - lo)
        n_tail = max(int(np.searchsorted(row, lev + tail * max(central, spread), side="right")), 1)
        upper = half * (row[min(max(round(P98 * (n_tail - 1)), 0), n - 1)] - lev)
        level[k], noise[k] = lev, max(central, upper)
    return level, noise


def _rows(kind, rng):
    m, n = int(rng.integers(1, 40)), int(rng.integers(1, 600))
    a = rng.normal(rng.uniform(-1e4, 1e4), rng.uniform(1e-3, 1e3), (m, n)).astype(np.float32)
    if kind == "quantised":  # 8- and 16-bit frames: many ties
        a = np.round(a / 100)
    elif kind == "box_means":  # a 3×3 box's means of integer pixels: few distinct values
        a = (np.round(rng.normal(900, 12, (m, n))) / np.float32(9)).astype(np.float32)
    elif kind == "comb":  # integer pixels minus a smooth level: values bunched near integers
        a = (np.round(rng.normal(100, 3, (m, n))) - np.linspace(99.2, 99.9, n)).astype(np.float32)
    elif kind == "bunched":  # 8-bit residuals (ninths minus a smooth level) under stars: one bucket of ~n values
        a = (np.round(rng.normal(0.3, 0.6, (m, n))).clip(0) / np.float32(9) - np.linspace(0.10, 0.12, n)).astype(
            np.float32
        )
        a[rng.random(a.shape) < 0.02] += np.float32(rng.uniform(1, 50))
        a[rng.random(a.shape) < 0.05] *= np.float32(-1)  # both signs in a bucket (the radix sort's keys)
    elif kind == "stars":  # a few values far above the rest stretch the range
        a[rng.random(a.shape) < 0.03] += np.float32(rng.uniform(1e2, 1e6))
        a[rng.random(a.shape) < 0.01] -= np.float32(1e5)
    elif kind == "infinities":
        a[rng.random(a.shape) < 0.2] = np.inf
        a[rng.random(a.shape) < 0.1] = -np.inf
    elif kind == "zeros":  # −0.0 beside +0.0
        a[rng.random(a.shape) < 0.3] = 0.0
        a[rng.random(a.shape) < 0.1] = -0.0
    elif kind == "nan":  # NaN sorts last, as np.sort puts it
        a[rng.random(a.shape) < rng.choice([0.01, 0.5, 1.0])] = np.nan
    elif kind == "constant":
        a[:] = np.float32(rng.normal())
    elif kind == "wide":  # every exponent byte, subnormals too
        a = (rng.standard_normal((m, n)) * 10.0 ** rng.uniform(-44, 38, (m, n))).astype(np.float32)
    elif kind == "huge":  # spans near float32's limits (a float64 span, overflow of med + 3σ)
        a = rng.choice(np.array([-3.4e38, 3.4e38, 1.0, 2.0], np.float32), (m, n))
    return a


@pytest.mark.parametrize(
    "kind",
    [
        "normal",
        "quantised",
        "box_means",
        "comb",
        "bunched",
        "stars",
        "infinities",
        "zeros",
        "nan",
        "constant",
        "wide",
        "huge",
    ],
)
def test_statistics_are_those_of_the_sorted_rows(kind):
    rng = np.random.default_rng([ord(c) for c in kind])
    for _ in range(25):
        a = _rows(kind, rng)
        clip, tail = (3.0, 5.0) if rng.random() < 0.5 else (float(rng.uniform(0.5, 4)), float(rng.uniform(1, 8)))
        before = a.copy()
        with np.errstate(over="ignore", invalid="ignore"):
            want = _sorted_rows_statistics(a, clip, tail)
        got = robust_level_noise_rows(a, clip, tail)
        assert np.array_equal(a, before, equal_nan=True)  # the rows are left as they were
        for g, w in zip(got, want):
            assert g.dtype == np.float32 and np.array_equal(g, w, equal_nan=True), (kind, a.shape)


def test_background_cells_with_a_star():
    rng = np.random.default_rng(5)
    cells = np.round(100 + rng.normal(0, 4, (12, 9, 256))).astype(np.float32)
    cells[3, 4, :20] += 3000  # a star in a cell
    level, noise = robust_level_noise(cells)
    want = _sorted_rows_statistics(cells.reshape(-1, 256), 3.0, 5.0)
    assert level.shape == noise.shape == (12, 9)
    assert np.array_equal(level.ravel(), want[0]) and np.array_equal(noise.ravel(), want[1])
    assert abs(float(np.median(noise)) - 4.0) < 0.5 and abs(float(np.median(level)) - 100.0) < 1.0
    # a non-contiguous float64 view gives the same (converted, not modified)
    wide = np.asarray(cells, np.float64)[:, :, ::-1]
    assert np.array_equal(robust_level_noise(wide)[1], noise)


def test_radix_sort_of_a_bucket_is_numpy_sort():
    """The radix sort of a bucket (more than _RADIX_MIN values) against np.sort: both signs, subnormals, values
    sharing their high bits (the digits it skips) and ones that share none. Its Python source (the compiled
    one runs inside the row statistics: the bunched rows above)."""
    from startrack.centroid.row_stats import _DIGITS, _RADIX_MIN, _VALS, _radix_sort

    rng = np.random.default_rng(11)
    n = 300
    cases = [
        rng.normal(0.05, 0.01, n),  # one narrow band: high bits shared
        rng.normal(0, 1, n),  # both signs
        rng.standard_normal(n) * 10.0 ** rng.uniform(-44, 38, n),  # every exponent, subnormals
        np.round(rng.normal(0, 2, n)) / 9 - 0.1,  # ties in bunches
    ]
    for vals in cases:
        vals = vals.astype(np.float32)
        s, e = 17, 17 + _RADIX_MIN + 100
        fv = np.zeros((2, n), np.float32)
        fv[_VALS] = vals
        tab = np.zeros((_DIGITS + 1, max(n + 2, 257)), np.int32)
        _radix_sort.py_func(fv, tab, s, e)
        want = vals.copy()
        want[s:e] = np.sort(vals[s:e])
        assert np.array_equal(fv[_VALS].view(np.uint32), want.view(np.uint32))  # the bits: no ±0 here


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="float32"):
        robust_level_noise_rows(np.zeros((3, 4)), 3.0, 5.0)
    with pytest.raises(ValueError, match="C-contiguous"):
        robust_level_noise_rows(np.zeros((4, 6), np.float32)[:, ::2], 3.0, 5.0)
    with pytest.raises(ValueError, match="at least one"):
        robust_level_noise_rows(np.zeros((4, 0), np.float32), 3.0, 5.0)
    level, noise = robust_level_noise_rows(np.zeros((0, 5), np.float32), 3.0, 5.0)
    assert level.shape == noise.shape == (0,)
