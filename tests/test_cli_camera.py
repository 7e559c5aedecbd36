"""`startrack camera`: nominal camera from datasheet numbers."""
import numpy as np
import pytest

from startrack.camera import Camera
from startrack.cli import main


def test_focal_mm_and_pixel_um(tmp_path, capsys):
    out = tmp_path / "nominal.cameramodel"
    assert main(["camera", "--focal-mm", "35", "--pixel-um", "6.9", "--size", "1024x768", "-o", str(out)]) == 0
    cam = Camera.read(out)
    assert cam.size_px == (1024, 768)
    assert cam.focal_length_px == pytest.approx(35 / 6.9e-3)
    assert (cam.cx_px, cam.cy_px) == (511.5, 383.5)
    assert "FOV 11.5" in capsys.readouterr().out  # 2 atan(512 / 5072.46) = 11.53 deg


@pytest.mark.parametrize("opt, val, f_expected", [
    ("--pixscale-arcsec", "15.72", 1 / np.radians(15.72 / 3600)),
    ("--fov-deg", "11.4", 512 / np.tan(np.radians(5.7))),
    ("--focal-px", "2803.9", 2803.9),
])
def test_other_focal_forms(tmp_path, opt, val, f_expected):
    out = tmp_path / "c.cameramodel"
    assert main(["camera", opt, val, "--size", "1024x768", "--cx", "500", "-o", str(out)]) == 0
    cam = Camera.read(out)
    assert cam.focal_length_px == pytest.approx(f_expected) and cam.cx_px == 500.0


def test_distortion_selects_opencv(tmp_path):
    out = tmp_path / "d.cameramodel"
    assert main(["camera", "--focal-px", "1000", "--size", "640x480", "--distortion=-0.1,0.01,0,0",
                 "-o", str(out)]) == 0
    assert Camera.read(out).lensmodel == "LENSMODEL_OPENCV4"


@pytest.mark.parametrize("argv, msg", [
    (["--size", "1024x768"], "exactly one of"),
    (["--size", "1024x768", "--focal-mm", "35"], "--pixel-um"),
    (["--size", "1024x768", "--focal-px", "10", "--fov-deg", "3"], "exactly one of"),
    (["--size", "1024x768", "--fov-deg", "200"], "fov-deg"),
])
def test_bad_input(tmp_path, capsys, argv, msg):
    assert main(["camera", *argv, "-o", str(tmp_path / "x.cameramodel")]) == 2
    assert msg in capsys.readouterr().err
    assert not (tmp_path / "x.cameramodel").exists()


def test_bad_size(tmp_path):
    with pytest.raises(SystemExit):
        main(["camera", "--size", "1024", "--focal-px", "10", "-o", str(tmp_path / "x.cameramodel")])
