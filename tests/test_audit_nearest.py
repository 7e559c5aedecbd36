"""identify.audit.nearest_stars: the k nearest catalogue stars without a k-d tree, against scipy's cKDTree."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from startrack.identify.audit import nearest_stars


def _sphere(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


@pytest.mark.parametrize(("n_cat", "spread_deg"), [(20000, 10.0), (300, 10.0), (5000, 60.0), (4, 1.0)])
def test_nearest_stars_equal_the_kd_tree(n_cat, spread_deg):
    rng = np.random.default_rng(n_cat)
    cat = _sphere(rng, n_cat)
    axis = _sphere(rng, 1)[0]
    w = axis + np.radians(spread_deg) * rng.normal(size=(40, 3)) / 2
    m = min(5, n_cat)
    w[:m] = cat[:m] + 1e-7 * rng.normal(size=(m, 3))  # directions on top of catalogue stars
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    k = min(3, n_cat)
    d_ref, j_ref = cKDTree(cat).query(w, k=k)
    d, j = nearest_stars(w, cat, k=3)
    assert np.array_equal(j, np.asarray(j_ref).reshape(len(w), k))
    assert np.allclose(d, np.asarray(d_ref).reshape(len(w), k), rtol=1e-12, atol=1e-15)


def test_nearest_stars_of_nothing():
    d, j = nearest_stars(np.zeros((0, 3)), _sphere(np.random.default_rng(0), 10))
    assert d.shape == (0, 3) and j.shape == (0, 3)
