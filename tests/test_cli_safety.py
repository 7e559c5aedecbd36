"""Data safety of the commands: outputs never overwrite inputs, clear errors instead of tracebacks, exit statuses."""

import os

import mrcal
import numpy as np
import pytest

from startrack.camera import SUPPORTED_LENSMODELS, Camera
from startrack.cli import main
from startrack.cli.safety import check_outputs
from startrack.folders import FolderLock


def _write_model(path, lensmodel, intrinsics, size=(640, 480)):
    m = mrcal.cameramodel(
        intrinsics=(lensmodel, np.asarray(intrinsics, float)),
        imagersize=np.array(size),
        extrinsics_rt_fromref=np.zeros(6),
    )
    m.write(str(path))


@pytest.mark.parametrize(
    "lensmodel",
    [
        "LENSMODEL_LATLON",
        "LENSMODEL_STEREOGRAPHIC",
        "LENSMODEL_LONLAT",
        "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=8_Ny=6_fov_x_deg=30",
    ],
)
def test_unsupported_lens_models_are_refused_on_read(tmp_path, lensmodel):
    n = mrcal.lensmodel_num_params(lensmodel)
    intr = np.r_[500.0, 500.0, 319.5, 239.5, np.zeros(n - 4)]
    path = tmp_path / "cam.cameramodel"
    _write_model(path, lensmodel, intr)
    with pytest.raises(ValueError, match="is not supported") as exc:
        Camera.read(path)
    assert lensmodel.split("_order")[0] in str(exc.value) and str(path) in str(exc.value)


def test_supported_lens_models_read_back(tmp_path):
    for lm in SUPPORTED_LENSMODELS:
        n = mrcal.lensmodel_num_params(lm)
        intr = np.r_[500.0, 501.0, 319.5, 239.5, 1e-3 * np.arange(1, n - 3)]
        _write_model(tmp_path / "c.cameramodel", lm, intr)
        cam = Camera.read(tmp_path / "c.cameramodel")
        assert cam.lensmodel == lm and np.allclose(cam.intrinsics, intr)


def test_identify_and_calibrate_refuse_a_stereographic_camera(tmp_path, capsys):
    cam = tmp_path / "s.cameramodel"
    _write_model(cam, "LENSMODEL_STEREOGRAPHIC", [500.0, 500.0, 319.5, 239.5])
    img = tmp_path / "frame.png"
    import cv2

    cv2.imwrite(str(img), np.full((480, 640), 100, np.uint16))
    assert main(["calibrate", str(tmp_path), "--camera", str(cam)]) == 2
    err = capsys.readouterr().err
    assert "LENSMODEL_STEREOGRAPHIC is not supported" in err
    assert not (tmp_path / "calibrated.cameramodel").exists()
    assert main(["identify", str(img), "--camera", str(cam)]) == 2
    assert "LENSMODEL_STEREOGRAPHIC is not supported" in capsys.readouterr().err


def test_cache_dir_that_is_a_file(tmp_path, monkeypatch, capsys):
    from startrack.io_util import cache_dir

    f = tmp_path / "cachefile"
    f.write_text("not a folder")
    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(f))
    with pytest.raises(NotADirectoryError, match=f"STARTRACK_CACHE_DIR={f} is a file"):
        cache_dir()
    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(f / "sub"))
    with pytest.raises(NotADirectoryError, match="a part of the path is a file"):
        cache_dir()
    # a command reports it (exit status 1, an I/O error) instead of a traceback
    assert main(["simulate", "paper/test1", "-o", str(tmp_path / "o"), "--frames", "1", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "STARTRACK_CACHE_DIR" in err and "Traceback" not in err
    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path / "new" / "cache"))
    assert cache_dir() == tmp_path / "new" / "cache" and cache_dir().is_dir()


def test_check_outputs_resolves_paths(tmp_path):
    from startrack.cli import CliError

    (tmp_path / "d").mkdir()
    img = tmp_path / "d" / "a.png"
    img.write_bytes(b"x")
    check_outputs({"image": [img]}, {"-o": tmp_path / "out.cameramodel", "--report": tmp_path / "r.json"})
    with pytest.raises(CliError, match="would overwrite the image"):
        check_outputs({"image": [img]}, {"-o": tmp_path / "d" / ".." / "d" / "a.png"})
    os.symlink(img, tmp_path / "link.png")
    with pytest.raises(CliError, match="would overwrite the image"):
        check_outputs({"image": [img]}, {"-o": tmp_path / "link.png"})
    with pytest.raises(CliError, match="is also the -o output"):
        check_outputs({}, {"-o": tmp_path / "x", "--report": tmp_path / "x"})
    with pytest.raises(CliError, match="is a folder"):
        check_outputs({}, {"-o": tmp_path / "d"})
    check_outputs({"nominal camera": img}, {"-o": img}, allow_overwrite={"-o": ("nominal camera",)})
    with pytest.raises(CliError, match="would overwrite the nominal camera"):
        check_outputs({"nominal camera": img}, {"--report": img}, allow_overwrite={"-o": ("nominal camera",)})


def test_folder_lock_is_exclusive_and_removed(tmp_path):
    with FolderLock(tmp_path, "test") as lock:
        assert lock.path.read_text().split()[0] == str(os.getpid())
        with pytest.raises(FileExistsError, match="another startrack run"):
            FolderLock(tmp_path, "test").__enter__()
    assert not (tmp_path / ".startrack.lock").exists()
    with pytest.raises(RuntimeError):
        with FolderLock(tmp_path, "test"):
            raise RuntimeError("boom")
    assert not (tmp_path / ".startrack.lock").exists()  # removed after an error too


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_rerun_without_a_display_is_reported(tmp_path, monkeypatch, capsys):
    """The real viewer, with no display: a usage error naming the cause, and nothing written."""
    from startrack.app import viz

    for var in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(viz, "VIEWER_PORT", _free_port())
    out = tmp_path / "c.cameramodel"
    assert main(["camera", "--size", "64x48", "--focal-px", "100", "-o", str(out), "--rerun"]) == 2
    err = capsys.readouterr().err
    assert "could not start the rerun viewer" in err and "--rrd FILE.rrd" in err
    assert not out.exists()


def test_spawned_viewer_binds_to_localhost_and_its_error_is_reported(tmp_path, monkeypatch):
    import sys

    from startrack.app import viz

    argv_file = tmp_path / "argv.txt"
    fake = tmp_path / "rerun"
    fake.write_text(
        f"#!{sys.executable}\nimport sys\nopen({str(argv_file)!r}, 'w').write(' '.join(sys.argv[1:]))\n"
        "sys.stderr.write('[x INFO  grpc] Listening\\nError: no display here\\n')\nsys.exit(3)\n"
    )
    fake.chmod(0o755)
    monkeypatch.setattr(viz, "_viewer_executable", lambda: str(fake))
    with pytest.raises(RuntimeError, match="exited with status 3: Error: no display here"):
        viz.init("t", spawn=True, port=_free_port())
    args = argv_file.read_text().split()
    assert args[args.index("--bind") + 1] == "127.0.0.1"


def test_a_listening_viewer_is_reused_not_spawned(monkeypatch):
    import socket

    from startrack.app import viz

    def no_spawn():
        raise AssertionError("a second viewer was started")

    monkeypatch.setattr(viz, "_viewer_executable", no_spawn)
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen()
        viz._spawn_viewer(srv.getsockname()[1])  # returns: the listening one is used
