"""Camera: mrcal projection round trips, hand-computed pinhole, files, FOV."""

import numpy as np
import pytest

from startrack.camera import Camera


def _dirs(rng, n, half_angle_rad):
    th = rng.uniform(0, half_angle_rad, n)
    ph = rng.uniform(0, 2 * np.pi, n)
    return np.column_stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])


@pytest.mark.parametrize("dist", [None, [-0.05, 0.01, 1e-4, -2e-4], [-0.05, 0.01, 1e-4, -2e-4, 0.002]])
def test_project_unproject_roundtrip(dist):
    cam = Camera.pinhole(2803.9, 1024, 1024, 515.0, 505.0, distortion=dist)
    v = _dirs(np.random.default_rng(0), 200, np.radians(12))
    q = cam.project(v)
    assert np.allclose(cam.unproject(q), v, atol=1e-10)
    q2 = np.random.default_rng(1).uniform(0, 1023, (100, 2))
    assert np.allclose(cam.project(cam.unproject(q2)), q2, atol=1e-6)


def test_pinhole_matches_hand_computation():
    cam = Camera.from_mm(50.47, 0.018, 1024, 1024, cx_px=520.25, cy_px=500.5)
    f = 50.47 / 0.018
    v = np.array([[0.01, -0.02, 1.0], [-0.1, 0.05, 0.9]])
    x = f * v[:, 0] / v[:, 2] + 520.25
    y = f * v[:, 1] / v[:, 2] + 500.5
    assert np.allclose(cam.project(v), np.column_stack([x, y]), atol=1e-9)
    assert cam.focal_length_px == pytest.approx(2803.888, abs=1e-3)


def test_default_principal_point_is_imager_centre():
    cam = Camera.pinhole(1000.0, 1024, 768)
    assert (cam.cx_px, cam.cy_px) == (511.5, 383.5)
    assert np.allclose(cam.project([[0, 0, 1.0]]), [[511.5, 383.5]])


def test_fov_of_paper_camera():
    fov = Camera.from_mm(50.47, 0.018, 1024, 1024).fov_deg()
    assert fov["horizontal"] == pytest.approx(2 * np.degrees(np.arctan(512 / (50.47 / 0.018))), abs=1e-9)
    assert fov["horizontal"] == pytest.approx(20.70, abs=0.01)
    assert fov["diagonal"] == pytest.approx(28.96, abs=0.01)


def test_write_read_roundtrip(tmp_path):
    cam = Camera.pinhole(2803.9, 1024, 1024, 512.3, 510.1, distortion=[-0.05, 0.01, 1e-4, -2e-4])
    p = tmp_path / "cam.cameramodel"
    cam.write(p)
    back = Camera.read(p)
    assert back.lensmodel == "LENSMODEL_OPENCV4"
    assert np.allclose(back.intrinsics, cam.intrinsics) and back.size_px == (1024, 1024)
    assert not list(tmp_path.glob(".*"))  # no temporary files left behind


def test_behind_camera_is_nan():
    q = Camera.pinhole(1000.0, 100, 100).project([[0, 0, -1.0], [0, 0, 1.0]])
    assert np.all(np.isnan(q[0])) and np.all(np.isfinite(q[1]))


def test_bad_input(tmp_path):
    with pytest.raises(ValueError, match="focal"):
        Camera.pinhole(-5.0, 100, 100)
    with pytest.raises(ValueError, match="distortion"):
        Camera.pinhole(100.0, 100, 100, distortion=[0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="imager size"):
        Camera.pinhole(100.0, 1, 100)
    with pytest.raises(FileNotFoundError, match="nope.cameramodel"):
        Camera.read(tmp_path / "nope.cameramodel")
    bad = tmp_path / "bad.cameramodel"
    bad.write_text("garbage {")
    with pytest.raises(ValueError, match="bad.cameramodel"):
        Camera.read(bad)
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        Camera.pinhole(100.0, 100, 100).unproject(np.zeros((3, 3)))


def test_pixel_columns_is_column_stack():
    """``pixel_columns`` is ``np.column_stack`` of two pixel columns as float64 (ints converted); columns of
    other shapes are refused."""
    from startrack.camera import pixel_columns

    rng = np.random.default_rng(2)
    x, y = rng.uniform(0, 1023, 17), rng.uniform(0, 767, 17)
    q = pixel_columns(x, y)
    assert q.dtype == np.float64 and q.flags.c_contiguous
    np.testing.assert_array_equal(q, np.column_stack([x, y]))
    np.testing.assert_array_equal(pixel_columns([1, 2], [3, 4]), [[1.0, 3.0], [2.0, 4.0]])
    assert pixel_columns(x[:0], y[:0]).shape == (0, 2)
    for bad in ((x, y[:3]), (x.reshape(1, -1), y.reshape(1, -1))):
        with pytest.raises(ValueError, match="x_px and y_px"):
            pixel_columns(*bad)
