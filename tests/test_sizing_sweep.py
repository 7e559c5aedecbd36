"""identify.sizing: the sky grid's and the declination sweep's counts are the neighbours a k-d tree counts."""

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


@pytest.mark.parametrize("angle_deg", [0.05, 3.0, 7.57, 44.0])
def test_grid_counts_equal_the_sweep_and_the_kd_tree(angle_deg):
    """Below 45° the counts come from the sky grid: the same as the sweep's and a k-d tree's, at the poles
    (duplicates there), across RA 0 and for a catalogue of clustered stars."""
    from startrack.identify.sizing import _count_in_grid

    rng = np.random.default_rng(int(angle_deg * 100))
    v = rng.normal(size=(4000, 3))
    v[:600] = [1.0, 0.0, 0.0] + 0.02 * rng.normal(size=(600, 3))  # a cluster on RA 0
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v[600:610] = [0.0, 0.0, 1.0]
    v[610:620] = [0.0, 0.0, -1.0]
    chord = 2.0 * np.sin(np.radians(angle_deg) / 2.0) * (1.0 + 1e-9)
    rows = np.sort(rng.choice(len(v), 900, replace=False))
    rows[:3] = [0, 605, 615]
    expect = cKDTree(v).query_ball_point(v[rows], chord, return_length=True)
    angle = 2.0 * np.arcsin(chord / 2.0)
    cos_lim = 1.0 - 0.5 * chord * chord
    assert np.array_equal(_count_in_grid(v, rows, angle, cos_lim), expect)
    assert np.array_equal(_count_within(v, rows, chord), expect)
    assert expect.max() >= 10  # the duplicates at the poles (and, wider, the cluster) are counted
