"""The Pyramid pair build's blocked angles and angle order (issue 13) against the direct numpy forms."""

import numpy as np
import pytest

import startrack.identify.pairs as pairs


def test_compiled_angles_are_the_direct_ones():
    """The compiled arguments and numpy's arctan2: interstellar_angles_rad's values, bit for bit (int32 and
    int64 rows, pairs of one star, antipodes and near neighbours, either order of a pair)."""
    rng = np.random.default_rng(0)
    v = rng.normal(size=(400, 3))
    v[1] = -v[0]
    v[3] = v[2] + 1e-9
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    rows = rng.integers(0, 400, size=(5000, 2))
    rows[:4] = [[0, 1], [2, 3], [5, 5], [3, 2]]
    want = pairs.interstellar_angles_rad(v[rows[:, 0]], v[rows[:, 1]]).tobytes()
    for r in (rows, rows.astype(np.int32)):
        assert pairs._angles_blocked(v, r).tobytes() == want
    assert pairs._angles_blocked(v, rows[:, ::-1]).tobytes() == want
    assert pairs._angles_blocked(v, rows[:0]).shape == (0,)


@pytest.mark.parametrize("n_stars", [50, 118_000])  # the rows' key a·n + b beyond 2**31 for the whole catalogue
def test_sorted_by_angle_is_lexsort_with_ties(n_stars):
    rng = np.random.default_rng(1)
    rows = np.sort(rng.integers(0, n_stars, size=(3000, 2)), axis=1).astype(np.int32)
    rows[:5] = [n_stars - 2, n_stars - 1]  # the largest key, and duplicates
    for ang in (rng.integers(0, 400, size=3000) * 0.001, rng.random(3000)):  # many runs of equal angles; none
        order = np.lexsort((rows[:, 1], rows[:, 0], ang))
        got_rows, got_ang = pairs._sorted_by_angle(rows, ang, n_stars)
        assert got_rows.dtype == np.int32 and got_rows.flags.c_contiguous and got_ang.flags.c_contiguous
        np.testing.assert_array_equal(got_rows, rows[order])
        np.testing.assert_array_equal(got_ang, ang[order])
    got_rows, got_ang = pairs._sorted_by_angle(rows[:0], ang[:0], n_stars)
    assert got_rows.shape == (0, 2) and got_ang.size == 0


def test_build_matches_the_lexsort_build():
    from startrack.catalog import load_catalog

    cat = load_catalog(5.0, 2000.0)
    v = np.ascontiguousarray(cat.vectors_icrs)
    got = pairs._build_arrays(v, 20.0)
    rows = np.sort(got["pair_rows"], axis=1)
    assert got["pair_rows"].shape[0] > 30000
    # independent: every pair within 20°, by brute force, ordered by (angle, rows)
    ang = pairs.interstellar_angles_rad(v[:, None, :], v[None, :, :])
    i, j = np.nonzero(np.triu(ang <= np.radians(20.0), 1))
    a = ang[i, j]
    order = np.lexsort((j, i, a))
    np.testing.assert_array_equal(rows, np.column_stack([i, j])[order])
    np.testing.assert_array_equal(got["pair_angle_rad"], a[order])
