"""`startrack simulate`: the frame folder it writes, seeds, errors, and the .rrd recording."""

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from startrack import cli
from startrack.cli import main
from startrack.frames import list_frames, read_cameras, read_image, read_truth, truth_path, truth_star_arrays
from startrack.scene import load_scene


@pytest.fixture(autouse=True)
def only_simulate(monkeypatch):
    """Build the CLI with the simulate subcommand alone, independent of the other subcommands' modules."""
    monkeypatch.setattr(cli, "SUBCOMMANDS", ["simulate"])


def run(argv):
    return main(["simulate", *argv, "--quiet"])


def test_demo_scene_writes_every_file_and_a_readable_recording(tmp_path):
    out, rrd = tmp_path / "demo", tmp_path / "demo.rrd"
    assert run(["-o", str(out), "--frames", "3", "--rrd", str(rrd)]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == [
        "actual.cameramodel",
        "frame_0000.json",
        "frame_0000.png",
        "frame_0001.json",
        "frame_0001.png",
        "frame_0002.json",
        "frame_0002.png",
        "nominal.cameramodel",
        "scene.toml",
    ]
    scene = load_scene("demo")
    nominal, actual = read_cameras(out)
    np.testing.assert_allclose(nominal.intrinsics, scene.nominal_camera().intrinsics, rtol=1e-6)
    np.testing.assert_allclose(actual.intrinsics, scene.actual_camera().intrinsics, rtol=1e-6)
    copy = load_scene(out / "scene.toml")
    assert copy.frames.count == 3 and copy.camera == scene.camera and copy.perturbation == scene.perturbation
    frames = list_frames(out)
    assert [p.name for p in frames] == ["frame_0000.png", "frame_0001.png", "frame_0002.png"]
    for p in frames:
        img = read_image(p)
        assert img.dtype == np.uint16 and img.shape == (1024, 1024)
        t = read_truth(truth_path(p))
        assert t["R_cam_icrs"].shape == (3, 3)
        assert np.allclose(t["R_cam_icrs"] @ t["R_cam_icrs"].T, np.eye(3), atol=1e-12)
        assert {"quaternion_wxyz", "ra_deg", "dec_deg", "roll_deg", "stars", "spikes"} <= t.keys()
        hip, xy, mag = truth_star_arrays(t)
        assert len(hip) > 10 and np.all(np.diff(mag) >= 0)
        assert all({"hip", "x", "y", "mag", "flux_e"} <= s.keys() for s in t["stars"])
        assert all({"x", "y"} <= s.keys() for s in t["spikes"])
        # each truth star is where the actual camera images its catalogue direction
        cat = scene.load_catalog(render=True)
        rows = [cat.index_of(h) for h in hip[:5]]
        np.testing.assert_allclose(actual.project(cat.vectors_icrs[rows] @ t["R_cam_icrs"].T), xy[:5], atol=1e-6)
    # the recording is readable by rerun
    import rerun as rr

    rec = rr.dataframe.load_recording(str(rrd))
    paths = {c.entity_path for c in rec.schema().component_columns()}
    assert {"/frame/image", "/frame/image/stars", "/frame/image/spikes"} <= paths
    table = rec.view(index="frame", contents="/frame/image").select().read_all()
    assert table.num_rows == 3
    exe = shutil.which("rerun") or str(Path(rr.__file__).parents[3] / "bin" / "rerun")
    if Path(exe).exists():
        res = subprocess.run([exe, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr


def test_same_seed_same_bytes_and_other_seed_differs(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    for folder, seed in ((a, 3), (b, 3), (c, 4)):
        assert run(["scenes/paper/test7.toml", "-o", str(folder), "--frames", "2", "--seed", str(seed)]) == 0
    for name in ("frame_0000.png", "frame_0001.png", "frame_0001.json", "scene.toml", "actual.cameramodel"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    assert (a / "frame_0000.png").read_bytes() != (c / "frame_0000.png").read_bytes()
    t = json.loads((a / "frame_0000.json").read_text())
    assert t["scene"] == "paper-test7"


def test_fewer_frames_are_refused_then_overwrite_removes_stale_ones(tmp_path, capsys):
    out = tmp_path / "o"
    assert run(["paper/test1", "-o", str(out), "--frames", "3"]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert run(["paper/test1", "-o", str(out), "--frames", "2"]) == 2  # other frames: refused, nothing touched
    assert "--overwrite" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert run(["paper/test1", "-o", str(out), "--frames", "2", "--overwrite"]) == 0
    assert not (out / "frame_0002.png").exists() and not (out / "frame_0002.json").exists()
    assert (out / "frame_0001.png").read_bytes() == before["frame_0001.png"]  # frame i does not depend on the count
    assert not (out / ".startrack.lock").exists()


def test_same_scene_again_is_allowed_and_another_scene_is_refused(tmp_path, capsys):
    out = tmp_path / "o"
    assert run(["paper/test1", "-o", str(out), "--frames", "2"]) == 0
    first = (out / "frame_0000.png").read_bytes()
    assert run(["scenes/paper/test1.toml", "-o", str(out), "--frames", "2"]) == 0  # same scene, same frames
    assert (out / "frame_0000.png").read_bytes() == first
    assert run(["paper/test2", "-o", str(out), "--frames", "1"]) == 2
    assert "another scene" in capsys.readouterr().err
    assert read_truth(out / "frame_0001.json")["scene"] == "paper-test1"  # no mix of two scenes
    assert run(["paper/test2", "-o", str(out), "--frames", "1", "--overwrite"]) == 0
    assert sorted(p.name for p in out.glob("frame_*")) == ["frame_0000.json", "frame_0000.png"]
    assert read_truth(out / "frame_0000.json")["scene"] == "paper-test2"


def test_unrelated_folder_is_refused(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("mine")
    assert run(["paper/test1", "-o", str(tmp_path), "--frames", "1"]) == 2
    assert "not a startrack frame folder" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_lock_file_refuses_a_concurrent_run_and_names_the_file(tmp_path, capsys):
    import os

    out = tmp_path / "o"
    out.mkdir()
    lock = out / ".startrack.lock"
    lock.write_text(f"{os.getpid()} startrack simulate\n")  # a live process holds it
    assert run(["paper/test1", "-o", str(out), "--frames", "1"]) == 1
    err = capsys.readouterr().err
    assert str(lock) in err and "another startrack run" in err
    assert not list(out.glob("frame_*"))
    lock.write_text("999999999 startrack simulate\n")  # no such process: a stale lock
    assert run(["paper/test1", "-o", str(out), "--frames", "1"]) == 1
    err = capsys.readouterr().err
    assert "stale lock file" in err and str(lock) in err
    lock.unlink()
    assert run(["paper/test1", "-o", str(out), "--frames", "1"]) == 0
    assert not lock.exists() and (out / "frame_0000.png").is_file()


def test_folder_named_like_a_packaged_scene_does_not_hide_it(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "demo").mkdir()
    assert main(["simulate", "demo", "-o", str(tmp_path / "o"), "--frames", "1"]) == 0
    cap = capsys.readouterr()
    assert "startrack.scenes:demo.toml" in cap.out
    assert "demo is a folder" in cap.err


def test_bad_scene_and_bad_options_fail_with_a_message(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[camera]\nwidth_px = 64\nheight_px = 64\nfocal_length_px = 100.0\n[optics]\npsf_sigma_px = -1.0\n")
    assert run([str(bad), "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "psf_sigma_px = -1.0" in err
    assert run([str(tmp_path / "missing.toml"), "-o", str(tmp_path / "o")]) == 2
    assert "missing.toml" in capsys.readouterr().err
    assert run(["demo", "-o", str(tmp_path / "o"), "--frames", "0"]) == 2
    assert "count = 0" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_summary_and_progress(tmp_path, capsys):
    assert main(["simulate", "paper/test2", "-o", str(tmp_path / "s"), "--frames", "2"]) == 0
    cap = capsys.readouterr()
    assert "paper-test2" in cap.out and "frames     2 (seed 0)" in cap.out and "1668 stars" in cap.out
    assert "2/2" in cap.err  # the tqdm progress bar


def test_frame_readers_reject_bad_files(tmp_path):
    from startrack.frames import read_frame, write_frame

    img = np.arange(12, dtype=np.uint16).reshape(3, 4) * 1000
    png, js = write_frame(tmp_path, 5, img, {"R_cam_icrs": np.eye(3).tolist(), "stars": [], "spikes": []})
    assert png.name == "frame_0005.png" and js.name == "frame_0005.json"
    back, truth = read_frame(png)
    assert back.dtype == np.uint16 and np.array_equal(back, img)  # 16-bit PNG round trip, exact
    assert truth["frame"] == 5 and truth["format"] == "startrack-frame-truth"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary files left
    (tmp_path / "frame_0006.json").write_text("{not json")
    with pytest.raises(ValueError, match="frame_0006.json: not valid JSON"):
        read_truth(tmp_path / "frame_0006.json")
    (tmp_path / "frame_0007.json").write_text('{"stars": []}')
    with pytest.raises(ValueError, match="not a startrack frame truth file"):
        read_truth(tmp_path / "frame_0007.json")
    (tmp_path / "frame_0008.png").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="frame_0008.png: not an image"):
        read_image(tmp_path / "frame_0008.png")
    with pytest.raises(FileNotFoundError, match="nominal.cameramodel"):
        read_cameras(tmp_path)
    with pytest.raises(FileNotFoundError):
        list_frames(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="uint16"):
        write_frame(tmp_path, 9, img.astype(np.float32), {})


def test_recording_never_overwrites_the_scene_or_a_frame(tmp_path, capsys):
    scene = tmp_path / "s.toml"
    scene.write_text(load_scene("paper/test1").to_toml())
    text = scene.read_text()
    out = tmp_path / "o"
    assert run([str(scene), "-o", str(out), "--frames", "2", "--rrd", str(scene)]) == 2
    assert "would overwrite the scene file" in capsys.readouterr().err and scene.read_text() == text
    assert run([str(scene), "-o", str(out), "--frames", "2", "--rrd", str(out / "frame_0001.png")]) == 2
    assert "would overwrite the file this run writes" in capsys.readouterr().err
    assert not out.exists()
