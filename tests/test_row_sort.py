"""startrack.centroid.row_sort: the background cells' rows radix-sorted in place, against np.sort (brute truth)."""

import numpy as np
import pytest

from startrack.centroid.background import _robust_sorted, robust_level_noise
from startrack.centroid.row_sort import radix_is_faster, sort_rows


@pytest.mark.parametrize("kind", ["normal", "quantised", "infinities", "zeros", "nan", "constant", "wide"])
def test_rows_sort_as_numpy_sorts_them(kind):
    rng = np.random.default_rng([ord(c) for c in kind])
    for _ in range(30):
        m, n = int(rng.integers(1, 30)), int(rng.integers(2, 600))
        a = rng.normal(rng.uniform(-1e4, 1e4), rng.uniform(1e-3, 1e3), (m, n)).astype(np.float32)
        if kind == "quantised":  # 8- and 16-bit frames: many ties
            a = np.round(a / 100)
        elif kind == "infinities":
            a[rng.random(a.shape) < 0.2] = np.inf
            a[rng.random(a.shape) < 0.1] = -np.inf
        elif kind == "zeros":  # −0.0 sorts with +0.0 (np.sort leaves their order open; == holds)
            a[rng.random(a.shape) < 0.3] = 0.0
            a[rng.random(a.shape) < 0.1] = -0.0
        elif kind == "nan":  # a row with NaN: np.sort's order, NaN last
            a[int(rng.integers(0, m)), int(rng.integers(0, n))] = np.nan
        elif kind == "constant":
            a[:] = np.float32(rng.normal())
        elif kind == "wide":  # every exponent byte, subnormals too
            a = (rng.standard_normal((m, n)) * 10.0 ** rng.uniform(-44, 38, (m, n))).astype(np.float32)
        want = np.sort(a, axis=-1)
        for method in ("radix", "numpy", None):  # the choice changes the time only
            got = a.copy()
            sort_rows(got, method)
            assert np.array_equal(got, want, equal_nan=True), method


def test_robust_level_noise_is_that_of_numpy_sorted_rows():
    rng = np.random.default_rng(5)
    cells = np.round(100 + rng.normal(0, 4, (12, 9, 256))).astype(np.float32)
    cells[3, 4, :20] += 3000  # a star in a cell
    level, noise = robust_level_noise(cells)
    want = _robust_sorted(np.sort(cells.reshape(-1, 256), axis=-1), np.float32(3.0), np.float32(5.0))
    assert np.array_equal(level.ravel(), want[0]) and np.array_equal(noise.ravel(), want[1])
    same = cells.copy()
    assert np.array_equal(robust_level_noise(same, overwrite_input=True)[1], noise)
    assert np.array_equal(same.reshape(-1, 256), np.sort(cells.reshape(-1, 256), axis=-1))  # sorted in place


def test_bad_input_is_refused_and_tiny_rows_are_left():
    with pytest.raises(ValueError, match="float32"):
        sort_rows(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="C-contiguous"):
        sort_rows(np.zeros((4, 6), np.float32)[:, ::2])
    with pytest.raises(ValueError, match="method"):
        sort_rows(np.zeros((4, 6), np.float32), "quick")
    assert isinstance(radix_is_faster(), bool)
    one = np.array([[3.0], [1.0]], np.float32)
    sort_rows(one)
    assert one.ravel().tolist() == [3.0, 1.0]
    sort_rows(np.zeros((0, 5), np.float32))
