"""identify.sizing: the declination sweep counts the neighbours a k-d tree counts (brute force on a sphere)."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from startrack.identify.sizing import _count_within


@pytest.mark.parametrize("angle_deg", [0.5, 10.0, 29.0, 95.0, 200.0])
def test_sweep_counts_equal_the_kd_tree(angle_deg):
    rng = np.random.default_rng(int(angle_deg * 10))
    v = rng.normal(size=(3000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v[:20] = [0.0, 0.0, 1.0]  # duplicates at the pole
    v[20:40] = [0.0, 0.0, -1.0]
    chord = 2.0 * np.sin(np.radians(min(angle_deg, 180.0)) / 2.0) * (1.0 + 1e-9)
    rows = np.sort(rng.choice(len(v), 700, replace=False))
    rows[:2] = [0, 25]
    expect = cKDTree(v).query_ball_point(v[rows], chord, return_length=True)
    assert np.array_equal(_count_within(v, rows, chord, block=64), expect)
