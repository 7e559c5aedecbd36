"""`startrack calibrate` and `startrack demo`: the closed loop of the paper's conclusion, and bad input."""
import json

import numpy as np
import pytest

from startrack.camera import Camera
from startrack.cli import main


@pytest.fixture(scope="module")
def test7_folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("t7") / "frames"
    assert main(["simulate", "paper/test7", "-o", str(out), "--frames", "6", "--seed", "21", "--quiet"]) == 0
    return out


def test_closed_loop_on_paper_test7(test7_folder, tmp_path, capsys):
    cal = tmp_path / "cal.cameramodel"
    rep = tmp_path / "report.json"
    rrd = tmp_path / "cal.rrd"
    assert main(["calibrate", str(test7_folder), "-o", str(cal), "--report", str(rep), "--rrd", str(rrd)]) == 0
    out = capsys.readouterr().out
    assert "Pyramid identifies" in out and "wrote" in out
    report = json.loads(rep.read_text())
    assert report["consistency"]["verdict"] in ("consistent", "excess scatter")
    assert len(report["consistency"]["frames"]) == 6
    actual = Camera.read(test7_folder / "actual.cameramodel")
    got = Camera.read(cal)
    p = report["calibration"]["parameters"]
    for name, true in (("f_px", actual.focal_length_px), ("cx_px", actual.cx_px), ("cy_px", actual.cy_px)):
        est, sig = p[name]["value"], p[name]["sigma"]
        assert abs(est - true) <= 3 * sig + 1e-9, (name, est, true, sig)
    assert abs(got.focal_length_px - actual.focal_length_px) / actual.focal_length_px < 1e-4
    # the nominal camera is 2 % off: Pyramid fails; with the calibrated one it works again
    assert report["identified_before"]["pyramid"] <= 1
    assert report["identified_before"]["any_method"] == 6
    assert report["identified_after"]["pyramid"] >= 5
    assert report["truth"]["error"]["f_px"] == pytest.approx(got.focal_length_px - actual.focal_length_px, abs=1e-4)
    assert rrd.stat().st_size > 10_000


def test_no_images(tmp_path, capsys):
    Camera.pinhole(1000.0, 100, 100).write(tmp_path / "nominal.cameramodel")
    assert main(["calibrate", str(tmp_path), "-o", str(tmp_path / "c.cameramodel")]) == 2
    assert "no images" in capsys.readouterr().err
    assert not (tmp_path / "c.cameramodel").exists()


def test_missing_folder_and_camera(tmp_path, capsys):
    assert main(["calibrate", str(tmp_path / "nope")]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert main(["calibrate", str(tmp_path)]) == 2
    assert "nominal.cameramodel" in capsys.readouterr().err


def test_unreadable_and_unidentifiable_frames(test7_folder, tmp_path, capsys):
    """Bad frames are reported and skipped; with nothing identifiable, no camera file is written."""
    import shutil
    d = tmp_path / "mixed"
    d.mkdir()
    shutil.copy(test7_folder / "nominal.cameramodel", d)
    (d / "broken.png").write_bytes(b"junk")
    rng = np.random.default_rng(0)
    import cv2
    cv2.imwrite(str(d / "noise.png"), rng.normal(1000, 20, (1024, 1024)).clip(0).astype(np.uint16))
    assert main(["calibrate", str(d), "-o", str(d / "c.cameramodel"), "--report", str(d / "r.json")]) == 1
    captured = capsys.readouterr()
    assert "broken.png" in captured.err
    assert not (d / "c.cameramodel").exists()
    r = json.loads((d / "r.json").read_text())
    assert r["written"] is False and r["unreadable"][0]["image"] == "broken.png"
    # one good frame among the bad ones is still used
    shutil.copy(test7_folder / "frame_0000.png", d)
    assert main(["calibrate", str(d), "-o", str(d / "c.cameramodel"), "--report", str(d / "r.json")]) == 0
    r = json.loads((d / "r.json").read_text())
    assert r["calibration"]["frames_used"] == 1 and (d / "c.cameramodel").exists()


def test_calibrate_opencv4_distortion(tmp_path, capsys):
    """A distorted actual camera, calibrated with --model opencv4: residuals at the noise, k1 within 3σ."""
    from startrack.scene import load_scene
    scene = load_scene("paper/test1").with_section("perturbation", distortion=[-0.08, 0.0, 0.0, 0.0])
    (tmp_path / "s.toml").write_text(scene.to_toml())
    out = tmp_path / "frames"
    assert main(["simulate", str(tmp_path / "s.toml"), "-o", str(out), "--frames", "6", "--seed", "4", "--quiet"]) == 0
    rep = tmp_path / "r.json"
    assert main(["calibrate", str(out), "--model", "opencv4", "-o", str(tmp_path / "c.cameramodel"),
                 "--report", str(rep)]) == 0
    r = json.loads(rep.read_text())
    cal = r["calibration"]
    assert Camera.read(tmp_path / "c.cameramodel").lensmodel == "LENSMODEL_OPENCV4"
    k1 = cal["distortion"]["k1"]
    assert abs(k1["value"] - (-0.08)) <= 3 * k1["sigma"]
    assert cal["rms_after_px"] < 0.5 * cal["rms_before_px"]


# ---- frames of two cameras (issue 11) ---------------------------------------------
def _simulate_demo(tmp_path, name, frames, seed, delta_f_px=None):
    """The demo scene (2 % focal error) or, with ``delta_f_px``, the same scene with another actual focal length."""
    from pathlib import Path
    text = (Path(__file__).resolve().parents[1] / "scenes" / "demo.toml").read_text()
    assert "delta_f_fraction = 0.02" in text
    if delta_f_px is not None:
        text = text.replace("delta_f_fraction = 0.02", f"delta_f_px = {delta_f_px}")
    scene = tmp_path / f"{name}.toml"
    scene.write_text(text)
    out = tmp_path / name
    assert main(["simulate", str(scene), "-o", str(out), "--frames", str(frames), "--seed", str(seed), "--quiet"]) == 0
    return out


def test_frames_of_two_cameras_are_refused(tmp_path, capsys):
    """f = 2860 px (demo) and f = 2805 px frames in one folder: no camera explains both; nothing is written."""
    import shutil
    a = _simulate_demo(tmp_path, "a", 3, 1)
    b = _simulate_demo(tmp_path, "b", 2, 2, delta_f_px=1.1)
    assert abs(Camera.read(a / "actual.cameramodel").focal_length_px - 2860.0) < 1
    assert abs(Camera.read(b / "actual.cameramodel").focal_length_px - 2805.0) < 1
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    shutil.copy(a / "nominal.cameramodel", mixed)
    for src, prefix in ((a, "a_"), (b, "b_")):
        for f in src.glob("frame_*"):
            shutil.copy(f, mixed / (prefix + f.name))
    out = tmp_path / "cal" / "calibrated.cameramodel"
    out.parent.mkdir()
    capsys.readouterr()
    assert main(["calibrate", str(mixed), "-o", str(out)]) == 1
    captured = capsys.readouterr()
    assert not out.exists()
    report_path = out.with_name("report.json")  # the report is always written, by default beside the camera
    assert f"report: {report_path}" in captured.out
    report = json.loads(report_path.read_text())
    cons = report["consistency"]
    assert report["written"] is False and cons["verdict"] == "inconsistent"
    second = sorted(p.name for p in mixed.glob("b_*.png"))
    assert sorted(cons["disagreeing"]) == second
    assert all(n in captured.err and n in captured.out for n in second)
    assert "not consistent with one camera" in captured.err
    assert cons["p_value"] < 1e-6 and cons["chi2"] > cons["dof"]
    f = {fr["name"]: fr["f_px"] for fr in cons["frames"]}
    for name, fit in f.items():  # each frame alone recovers its own camera
        true = 2805.0 if name.startswith("b_") else 2860.0
        assert abs(fit["value"] - true) < 1.5, (name, fit)
        assert 0 < fit["sigma"] < 0.5


def test_frames_of_one_camera_calibrate(tmp_path, capsys):
    """The same demo scene alone: consistent, written, the report beside the camera says so."""
    a = _simulate_demo(tmp_path, "a", 3, 1)
    out = tmp_path / "c.cameramodel"
    assert main(["calibrate", str(a), "-o", str(out)]) == 0
    report = json.loads((tmp_path / "report.json").read_text())
    cons = report["consistency"]
    assert out.exists() and report["written"] is True
    assert cons["verdict"] == "consistent" and cons["disagreeing"] == [] and cons["p_value"] > 1e-3
    assert 0.5 < cons["residual_ratio"] < 1.5
    assert "one camera: the 3 frames fitted alone agree" in capsys.readouterr().out
