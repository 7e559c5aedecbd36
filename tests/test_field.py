"""The frame's cone of the catalogue gives stars_in_view's stars; the extension's compiled matching, the k-d trees'."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from startrack.attitude import R_from_radec_roll, rotation_from_axis_angle
from startrack.camera import Camera, stars_in_view
from startrack.catalog import load_catalog
from startrack.identify.extend_kernels import _mutual_nearest
from startrack.identify.field import covers, field_catalog, stars_in_view_field

NOM = Camera.pinhole(2803.9, 1024, 1024)


@pytest.fixture(scope="module")
def catalog():
    return load_catalog(6.3, 2025.0)


@pytest.mark.parametrize("seed", range(4))
def test_cone_gives_stars_in_view_exactly(catalog, seed):
    rng = np.random.default_rng(seed)
    R0 = R_from_radec_roll(rng.uniform(0, 360), rng.uniform(-89, 89), rng.uniform(0, 360))
    field = field_catalog(catalog, R0, NOM, margin_deg=3.0)
    assert 0 < field.rows.size < len(catalog)
    cam = Camera.pinhole(2803.9 * 0.97, 1024, 1024, cx_px=530.0, cy_px=500.0)
    for angle_deg in (0.0, 0.5, 2.0, 8.0):  # the last is beyond the cone: the whole catalogue answers
        R = rotation_from_axis_angle(rng.normal(size=3), np.radians(angle_deg)) @ R0
        for margin_px in (0.0, -3.0):
            rows, v, px = stars_in_view_field(field, R, cam, margin_px=margin_px)
            rows0, v0, px0 = stars_in_view(catalog, R, cam, margin_px=margin_px)
            np.testing.assert_array_equal(rows, rows0)
            np.testing.assert_allclose(v, v0, rtol=0, atol=1e-15)
            np.testing.assert_allclose(px, px0, rtol=0, atol=1e-9)
    R_far = rotation_from_axis_angle(np.array([1.0, 0, 0]), np.radians(8.0)) @ R0
    assert covers(field, R0, NOM) and not covers(field, R_far, NOM)


def test_mutual_nearest_matches_kd_trees():
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(0, 1024, (rng.integers(1, 120), 2))
        pred = np.concatenate([q[: len(q) // 2] + rng.normal(0, 1.0, (len(q) // 2, 2)), rng.uniform(0, 1024, (40, 2))])
        tol = float(rng.uniform(0.5, 6.0))
        nearest = np.empty(len(q), np.int64)
        cand = np.empty(len(q), bool)
        _mutual_nearest(q, pred, tol, nearest, cand)
        d, idx = cKDTree(pred).query(q, k=2)
        want = (d[:, 0] <= tol) & (d[:, 1] > 2 * tol)
        _, back = cKDTree(q).query(pred[idx[:, 0]], k=1)
        want &= back == np.arange(len(q))
        np.testing.assert_array_equal(nearest, idx[:, 0])
        np.testing.assert_array_equal(cand, want)
    nearest = np.empty(2, np.int64)
    cand = np.empty(2, bool)
    _mutual_nearest(np.array([[np.nan, 1.0], [5.0, 5.0]]), np.array([[5.0, 5.5]]), 1.0, nearest, cand)
    assert list(cand) == [False, True]  # a non-finite centroid matches nothing; one star: no second


def test_view_cone_is_stars_in_views_formula_for_each_camera():
    """The cached cone (identify.field._view_cone_of) follows each camera's size, principal point and f."""
    from startrack.identify.field import _view_cone_rad

    for cam in (
        Camera.pinhole(2803.9, 1024, 1024),
        Camera.pinhole(2803.9 * 1.02, 1024, 1024, cx_px=522.0, cy_px=501.0),
        Camera.pinhole(1500.0, 1392, 1040, cx_px=690.0, cy_px=530.0),
    ):
        half_diag = np.hypot(cam.width_px, cam.height_px) / 2
        half_diag += abs(cam.cx_px - cam.center_px[0]) + abs(cam.cy_px - cam.center_px[1])
        want = min(np.arctan(half_diag / cam.focal_length_px) * 1.5 + 0.02, np.pi / 2 - 1e-6)
        assert _view_cone_rad(cam) == want


def test_camera_for_follows_the_fit():
    """Identification.camera_for's cached camera is the fit applied to the camera asked for, after changes too."""
    from startrack.identify.result import CameraFit, Identification

    nominal = Camera.pinhole(2803.9, 1024, 1024)
    other = Camera.pinhole(2000.0, 1024, 1024)
    ident = Identification(status="identified", method="pyramid", hip=np.zeros(3, np.int64))
    assert ident.camera_for(nominal) is nominal
    ident.camera_fit = CameraFit(2860.0, 515.0, 508.0, True, 0.2, 20)
    first = ident.camera_for(nominal)
    assert first == ident.camera_fit.apply_to(nominal) and ident.camera_for(nominal) is first
    assert ident.camera_for(other) == ident.camera_fit.apply_to(other)
    ident.camera_fit.focal_length_px = 2870.0
    assert ident.camera_for(nominal).focal_length_px == 2870.0
    ident.camera_fit = None
    assert ident.camera_for(nominal) is nominal
