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


@pytest.mark.parametrize(
    "opt, val, f_expected",
    [
        ("--pixscale-arcsec", "15.72", 1 / np.radians(15.72 / 3600)),
        ("--fov-deg", "11.4", 512 / np.tan(np.radians(5.7))),
        ("--focal-px", "2803.9", 2803.9),
    ],
)
def test_other_focal_forms(tmp_path, opt, val, f_expected):
    out = tmp_path / "c.cameramodel"
    assert main(["camera", opt, val, "--size", "1024x768", "--cx", "500", "-o", str(out)]) == 0
    cam = Camera.read(out)
    assert cam.focal_length_px == pytest.approx(f_expected) and cam.cx_px == 500.0


def test_distortion_selects_opencv(tmp_path):
    out = tmp_path / "d.cameramodel"
    assert (
        main(["camera", "--focal-px", "1000", "--size", "640x480", "--distortion=-0.1,0.01,0,0", "-o", str(out)]) == 0
    )
    assert Camera.read(out).lensmodel == "LENSMODEL_OPENCV4"


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["--size", "1024x768"], "exactly one of"),
        (["--size", "1024x768", "--focal-mm", "35"], "--pixel-um"),
        (["--size", "1024x768", "--focal-px", "10", "--fov-deg", "3"], "exactly one of"),
        (["--size", "1024x768", "--fov-deg", "200"], "fov-deg"),
    ],
)
def test_bad_input(tmp_path, capsys, argv, msg):
    assert main(["camera", *argv, "-o", str(tmp_path / "x.cameramodel")]) == 2
    assert msg in capsys.readouterr().err
    assert not (tmp_path / "x.cameramodel").exists()


def test_bad_size(tmp_path):
    with pytest.raises(SystemExit):
        main(["camera", "--size", "1024", "--focal-px", "10", "-o", str(tmp_path / "x.cameramodel")])


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["--focal-px", "1e-300"], "--focal-px = 1e-300 is not allowed"),
        (["--focal-px", "1e300"], "--focal-px = 1e+300 is not allowed"),
        (["--focal-px", "nan"], "--focal-px = nan"),
        (["--focal-px", "1000", "--cx", "1e12"], "--cx = 1000000000000.0 is not allowed"),
        (["--focal-px", "1000", "--cy", "-3"], "--cy = -3.0 is not allowed"),
        (["--focal-px", "1000", "--distortion=1e300,0,0,0"], "--distortion coefficient 1 = 1e+300"),
        (["--focal-px", "1000", "--distortion=0,0,0,inf"], "--distortion coefficient 4 = inf"),
        (["--focal-mm", "1e9", "--pixel-um", "5"], "--focal-mm"),
        (["--focal-mm", "50", "--pixel-um", "1e9"], "--pixel-um"),
        (["--pixscale-arcsec", "1e30"], "as a focal length in px"),
    ],
)
def test_nonsense_is_refused_with_the_schema_ranges(tmp_path, capsys, argv, msg):
    out = tmp_path / "x.cameramodel"
    assert main(["camera", "--size", "1024x768", *argv, "-o", str(out)]) == 2
    assert msg in capsys.readouterr().err
    assert not out.exists()


def test_range_edges_are_accepted(tmp_path):
    """The edges of the ranges are cameras: the principal point at the corner pixel's edge, |k| = 10."""
    out = tmp_path / "x.cameramodel"
    assert (
        main(
            [
                "camera",
                "--size",
                "64x48",
                "--focal-px",
                "100",
                "--cx",
                "-0.5",
                "--cy",
                "47.5",
                "--distortion=10,-10,0,0",
                "-o",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    cam = Camera.read(out)
    assert (cam.cx_px, cam.cy_px) == (-0.5, 47.5) and cam.distortion.tolist() == [10, -10, 0, 0]


def test_quiet_rrd_and_exit_status_in_help(tmp_path, capsys):
    import rerun as rr

    out, rrd = tmp_path / "c.cameramodel", tmp_path / "c.rrd"
    assert (
        main(["camera", "--size", "1024x768", "--focal-px", "2000", "-o", str(out), "--rrd", str(rrd), "--quiet"]) == 0
    )
    assert capsys.readouterr().out == ""
    assert Camera.read(out).focal_length_px == 2000.0
    rec = rr.dataframe.load_recording(str(rrd))
    paths = {c.entity_path for c in rec.schema().component_columns()}
    assert {"/camera/principal_point", "/camera/imager_corners", "/camera/summary"} <= paths
    with pytest.raises(SystemExit):
        main(["camera", "--help"])
    assert "0  it wrote the camera file" in capsys.readouterr().out


def test_output_that_is_a_folder_or_cannot_be_written(tmp_path, capsys):
    assert main(["camera", "--size", "64x48", "--focal-px", "100", "-o", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err
    (tmp_path / "file").write_text("x")
    bad = tmp_path / "file" / "c.cameramodel"  # its folder is a file: an I/O error, exit status 1
    assert main(["camera", "--size", "64x48", "--focal-px", "100", "-o", str(bad)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("startrack camera: error:") and "Traceback" not in err
