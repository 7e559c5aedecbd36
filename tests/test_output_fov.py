"""startrack.app.output: the field of view written for a camera, computed once per camera, is its own."""

from startrack.app.output import camera_to_dict, fov_deg_of
from startrack.camera import Camera


def test_fov_written_is_each_cameras_own():
    a = Camera.pinhole(3000.0, 1024, 1024)
    b = Camera.pinhole(3060.0, 1024, 1024)  # +2 % focal length
    c = Camera.pinhole(3000.0, 1024, 1024, 522.24, 501.76)  # another principal point
    d = Camera.pinhole(3000.0, 2048, 1024)  # another imager
    for _ in range(2):  # computed, then remembered
        for cam in (a, b, c, d):
            assert fov_deg_of(cam) == cam.fov_deg()
            assert camera_to_dict(cam)["fov_deg"] == cam.fov_deg()
    assert len({fov_deg_of(cam)["diagonal"] for cam in (a, b, c, d)}) == 4
    camera_to_dict(a)["fov_deg"]["horizontal"] = 0.0  # a caller's copy: the remembered value is kept
    assert fov_deg_of(a) == a.fov_deg()
