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
    assert (
        main(["calibrate", str(out), "--model", "opencv4", "-o", str(tmp_path / "c.cameramodel"), "--report", str(rep)])
        == 0
    )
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


# ---- data safety, --centroids, --quiet, exit statuses (issue 17) ---------------------------------
def _snapshot(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


@pytest.mark.parametrize(
    "outputs, msg",
    [
        (["-o", "{d}/frame_0001.png", "--report", "{d}/frame_0000.json"], "would overwrite the input image"),
        (["-o", "{d}/../frames/nominal.cameramodel"], "would overwrite the nominal camera"),
        (["-o", "{t}/x.cameramodel", "--report", "{t}/x.cameramodel"], "is also the -o output"),
        (["-o", "{t}/x.cameramodel", "--report", "{d}/frame_0002.json"], "would overwrite the truth file"),
        (["-o", "{d}/actual.cameramodel"], "would overwrite the actual camera"),
        (["-o", "{t}/x.cameramodel", "--rrd", "{d}/frame_0003.png"], "would overwrite the input image"),
        (["-o", "{t}/report.json"], "is also the -o output"),  # the default report goes beside -o
        (["-o", "{t}"], "is a folder"),
    ],
)
def test_outputs_never_overwrite_inputs_or_each_other(test7_folder, tmp_path, capsys, outputs, msg):
    before = _snapshot(test7_folder)
    argv = [a.format(d=test7_folder, t=tmp_path) for a in outputs]
    assert main(["calibrate", str(test7_folder), *argv]) == 2
    err = capsys.readouterr().err
    assert msg in err
    assert _snapshot(test7_folder) == before
    assert not (tmp_path / "x.cameramodel").exists()


def test_nominal_camera_replaced_only_with_overwrite(test7_folder, tmp_path, capsys):
    import shutil

    d = tmp_path / "f"
    d.mkdir()
    for name in ("nominal.cameramodel", "actual.cameramodel", "frame_0000.png", "frame_0001.png", "frame_0002.png"):
        shutil.copy(test7_folder / name, d)
    nominal = (d / "nominal.cameramodel").read_bytes()
    assert main(["calibrate", str(d), "-o", str(d / "nominal.cameramodel"), "--quiet"]) == 2
    assert "give --overwrite" in capsys.readouterr().err
    assert (d / "nominal.cameramodel").read_bytes() == nominal
    assert main(["calibrate", str(d), "-o", str(d / "nominal.cameramodel"), "--overwrite", "--quiet"]) == 0
    assert capsys.readouterr().out == ""  # --quiet: no summary
    actual = Camera.read(d / "actual.cameramodel")
    assert abs(Camera.read(d / "nominal.cameramodel").focal_length_px - actual.focal_length_px) < 0.5
    assert json.loads((d / "report.json").read_text())["written"] is True  # the report beside the camera


def _huge_png_header(width, height) -> bytes:
    """A PNG signature and IHDR chunk announcing a 16-bit grey width × height image (no pixel data)."""
    import struct
    import zlib

    ihdr = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + chunk


def test_an_image_over_the_memory_budget_is_skipped_not_fatal(test7_folder, tmp_path, capsys):
    import shutil

    d = tmp_path / "f"
    d.mkdir()
    for name in ("nominal.cameramodel", "frame_0000.png", "frame_0001.png", "frame_0002.png"):
        shutil.copy(test7_folder / name, d)
    (d / "frame_0001b.png").write_bytes(_huge_png_header(40000, 30000))
    assert main(["calibrate", str(d), "-o", str(tmp_path / "c.cameramodel"), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "skipping frame_0001b.png" in err and "40000" in err
    r = json.loads((tmp_path / "report.json").read_text())
    assert [u["image"] for u in r["unreadable"]] == ["frame_0001b.png"]
    assert r["calibration"]["frames_used"] == 3 and (tmp_path / "c.cameramodel").is_file()


def test_centroid_files_calibrate_like_images(test7_folder, tmp_path, capsys):
    """Truth star positions (plus 0.05 px noise) as centroid files: the fit recovers the actual camera."""
    from startrack.frames import read_truth

    rng = np.random.default_rng(5)
    files = []
    for i in range(6):
        truth = read_truth(test7_folder / f"frame_{i:04d}.json")
        stars = [
            {"x": s["x"] + rng.normal(0, 0.05), "y": s["y"] + rng.normal(0, 0.05), "flux": s["flux_e"]}
            for s in truth["stars"]
        ]
        f = tmp_path / f"c{i}.json"
        f.write_text(json.dumps(stars))
        files += ["--centroids", str(f)]
    out = tmp_path / "cal.cameramodel"
    assert main(["calibrate", str(test7_folder), *files, "-o", str(out)]) == 0
    assert "6 centroid frames" in capsys.readouterr().out
    actual = Camera.read(test7_folder / "actual.cameramodel")
    got = Camera.read(out)
    r = json.loads((tmp_path / "report.json").read_text())
    assert r["input"] == "centroids" and r["images"] == 6
    p = r["calibration"]["parameters"]
    for name, true in (("f_px", actual.focal_length_px), ("cx_px", actual.cx_px), ("cy_px", actual.cy_px)):
        assert abs(p[name]["value"] - true) <= 4 * p[name]["sigma"], (name, p[name], true)
    assert abs(got.focal_length_px - actual.focal_length_px) / actual.focal_length_px < 1e-4
    # a centroid file is an input: the report may not overwrite it
    assert main(["calibrate", str(test7_folder), *files, "-o", str(out), "--report", files[1]]) == 2
    assert "would overwrite the centroid file" in capsys.readouterr().err


def test_bad_centroid_file_is_a_usage_error(test7_folder, tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text('[{"x": 1, "y": 2}, [3, 4]]')
    assert main(["calibrate", str(test7_folder), "--centroids", str(bad), "-o", str(tmp_path / "c.cameramodel")]) == 2
    assert "bad.json" in capsys.readouterr().err
    assert not (tmp_path / "c.cameramodel").exists()


def test_model_choices_are_the_fitters_and_help_states_exit_statuses(capsys):
    from startrack.calibrate.model import MODEL_LENSMODELS
    from startrack.cli.calibrate import MODELS

    assert set(MODELS) == set(MODEL_LENSMODELS) | {"auto"} and MODELS[0] == "auto"
    with pytest.raises(SystemExit):
        main(["calibrate", "--help"])
    out = capsys.readouterr().out
    assert "opencv8" in out and "--quiet" in out and "--centroids" in out and "--focal-uncertainty" in out
    assert "0  it wrote the calibrated camera" in out and "1  it refused" in out and "2  usage error" in out


def test_demo_quiet_recordings_and_folder_safety(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "-o", str(out), "--frames", "4", "--quiet"]) == 0
    assert capsys.readouterr().out == ""
    assert (out / "calibrated.cameramodel").is_file() and (out / "demo.rrd").stat().st_size > 10_000
    r = json.loads((out / "report.json").read_text())
    assert r["written"] is True and r["images"] == 4
    # other frames over the same folder: refused, the earlier frames untouched; --overwrite replaces them
    before = _snapshot(out / "frames")
    assert main(["demo", "-o", str(out), "--frames", "3", "--no-rrd", "--quiet"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert _snapshot(out / "frames") == before
    rrd = tmp_path / "elsewhere.rrd"
    assert main(["demo", "-o", str(out), "--frames", "3", "--overwrite", "--rrd", str(rrd), "--quiet"]) == 0
    assert sorted(p.name for p in (out / "frames").glob("frame_*.png")) == [f"frame_000{i}.png" for i in range(3)]
    assert rrd.stat().st_size > 10_000
    assert json.loads((out / "report.json").read_text())["images"] == 3
    # contradictory recording options, and a recording over an input frame, are usage errors
    assert main(["demo", "-o", str(out), "--frames", "3", "--no-rrd", "--rrd", str(rrd)]) == 2
    assert main(["demo", "-o", str(out), "--frames", "3", "--rrd", str(out / "frames" / "frame_0000.png")]) == 2
    assert "would overwrite the frame file" in capsys.readouterr().err
    assert _snapshot(out / "frames")["frame_0000.png"][:8] == b"\x89PNG\r\n\x1a\n"
