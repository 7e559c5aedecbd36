"""`startrack simulate SCENE --attitudes-from DIR`: one frame per identified real frame, at its attitude, named with
its stem (startrack.app.twin.replay); from images or from identify JSON; folder safety and bad input."""

import json
import shutil

import numpy as np
import pytest

from startrack import cli
from startrack.app.twin.replay import image_exposure_s, sources_from_identify_json
from startrack.attitude import R_from_radec_roll
from startrack.cli import main
from startrack.frames import read_image, read_truth, write_image
from startrack.imageio import load_image
from startrack.scene import load_scene

SCENE = """
[camera]
width_px = 320
height_px = 240
focal_length_px = 800.0
[sensor]
exposure_s = 0.2
hot_pixel_count = 3
[catalog]
mag_limit = 6.5
[attitude]
mode = "fixed"
ra_deg = [40.0, 250.0]
dec_deg = [20.0, -35.0]
roll_deg = [10.0, 200.0]
[frames]
count = 2
seed = 3
"""


@pytest.fixture(autouse=True)
def only_simulate(monkeypatch):
    """The CLI with the simulate subcommand alone."""
    monkeypatch.setattr(cli, "SUBCOMMANDS", ["simulate"])


def run(argv):
    return main(["simulate", *argv, "--quiet"])


def _angle_arcsec(Ra, Rb) -> float:
    c = (np.trace(Ra @ Rb.T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))) * 3600.0)


@pytest.fixture(scope="module")
def real_folder(tmp_path_factory):
    """Two seeded 'real' frames, renamed img7.png and img8.fits (with EXPTIME and DATE-OBS), and their truth."""
    root = tmp_path_factory.mktemp("replay")
    (root / "scene.toml").write_text(SCENE)
    sim = root / "sim"
    assert main(["simulate", str(root / "scene.toml"), "-o", str(sim), "--quiet"]) == 0
    real = root / "real"
    real.mkdir()
    shutil.copy(sim / "frame_0000.png", real / "img7.png")
    write_image(
        real / "img8.fits",
        read_image(sim / "frame_0001.png"),
        fits_cards={"EXPTIME": 0.35, "DATE-OBS": "2025-03-20T12:00:00"},
    )
    truth = {"img7": read_truth(sim / "frame_0000.json"), "img8": read_truth(sim / "frame_0001.json")}
    return root, real, truth


def test_replay_recovers_the_stems_and_the_attitudes_of_the_real_frames(real_folder, tmp_path):
    root, real, truth = real_folder
    scene = tmp_path / "tiff.toml"
    scene.write_text(SCENE + '[output]\nfile_format = "tiff"\n')
    out = tmp_path / "out"
    assert run([str(scene), "--attitudes-from", str(real), "-o", str(out), "--seed", "11"]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert {"img7.tiff", "img7.json", "img8.tiff", "img8.json", "replay.json", "scene.toml"} <= set(names)
    listing = json.loads((out / "replay.json").read_text())
    assert listing["format"] == "startrack.replay/1" and listing["mode"] == "images" and listing["skipped"] == []
    assert [f["image"] for f in listing["frames"]] == ["img7.tiff", "img8.tiff"]
    for stem in ("img7", "img8"):
        t = read_truth(out / f"{stem}.json")
        assert t["image"] == f"{stem}.tiff" and t["source_image"].endswith(
            f"{stem}.{'png' if stem == 'img7' else 'fits'}"
        )
        ident = t["source_identification"]
        assert ident["n_identified"] >= 10
        # the replayed frame is at the identified attitude, which is the real frame's truth within its error
        err = _angle_arcsec(t["R_cam_icrs"], truth[stem]["R_cam_icrs"])
        assert err < max(3 * ident["sigma_boresight_arcsec"], 3 * ident["residual_rms_arcsec"])
        assert err < 30.0  # 0.1 px at 258″/px
        img = load_image(out / f"{stem}.tiff")
        assert img.pixels.shape == (240, 320) and img.dtype == "uint16"
    # the header's exposure time and epoch are used: the FITS frame's 0.35 s and 2025-03-20
    t8 = read_truth(out / "img8.json")
    assert t8["exposure_s"] == 0.35 and t8["obstime_utc"].startswith("2025-03-20T12:00:00")
    assert t8["observer_velocity_kms"] is not None  # aberration rendered as the identification corrected it
    t7 = read_truth(out / "img7.json")
    assert t7["exposure_s"] == 0.2 and t7["obstime_utc"] is None
    # the same stars at the same places: the replayed truth against the real frame's truth
    hip7 = {s["hip"]: (s["x"], s["y"]) for s in truth["img7"]["stars"]}
    common = [(hip7[s["hip"]], (s["x"], s["y"])) for s in t7["stars"] if s["hip"] in hip7]
    assert len(common) >= 0.9 * len(hip7)
    d = np.array([[a[0] - b[0], a[1] - b[1]] for a, b in common])
    assert np.max(np.hypot(d[:, 0], d[:, 1])) < 0.2
    # a rerun of the same replay into the folder is allowed; another source is refused without --overwrite
    assert run([str(scene), "--attitudes-from", str(real), "-o", str(out), "--seed", "11"]) == 0
    assert run([str(scene), "-o", str(out), "--seed", "11"]) == 2
    other = tmp_path / "other"
    shutil.copytree(real, other)
    assert run([str(scene), "--attitudes-from", str(other), "-o", str(out), "--seed", "11"]) == 2
    assert run([str(scene), "--attitudes-from", str(other), "-o", str(out), "--seed", "11", "--overwrite"]) == 0


def test_replay_from_identify_json_uses_its_attitudes_without_identifying(real_folder, tmp_path):
    root, real, truth = real_folder
    R = R_from_radec_roll(41.0, 21.0, 12.0)
    docs = [
        {
            "format": "startrack.identify/1",
            "image": str(real / "img7.png"),
            "status": "identified",
            "attitude": {"R_cam_icrs": R.tolist(), "sigma_boresight_arcsec": 1.0, "sigma_roll_arcsec": 2.0},
            "obstime_utc": None,
        },
        {"format": "startrack.identify/1", "image": "gone/img9.jpg", "status": "failed", "reason": "too few stars"},
    ]
    jsonl = tmp_path / "ids.jsonl"
    jsonl.write_text("\n".join(json.dumps(d) for d in docs) + "\n")
    out = tmp_path / "out"
    assert run([str(root / "scene.toml"), "--attitudes-from", str(jsonl), "-o", str(out)]) == 0
    t = read_truth(out / "img7.json")
    np.testing.assert_allclose(t["R_cam_icrs"], R, atol=1e-12)
    assert t["attitude_source"] == "identify-json"
    listing = json.loads((out / "replay.json").read_text())
    assert listing["mode"] == "identify-json"
    assert listing["skipped"] == [{"source_image": "gone/img9.jpg", "reason": "not identified: too few stars"}]
    assert t["source_identification"]["refitted_to_scene_camera"] is False  # no stars to refit from
    # a folder of .json files is read the same way
    folder = tmp_path / "json"
    folder.mkdir()
    (folder / "a.json").write_text(json.dumps(docs))
    src = sources_from_identify_json(folder)
    assert [s.stem for s in src] == ["img7", "img9"] and src[0].ok and not src[1].ok


def test_identified_attitude_is_refitted_to_the_scene_camera_from_json_and_images_alike(real_folder):
    """The solver's attitude refers to its in-frame camera fit; replay refits it to the scene's actual camera from
    the identified stars, the same from an identify JSON as from the images, and nearer the truth."""
    from startrack.app.output import frame_result_to_dict
    from startrack.app.solver import Solver, SolverConfig
    from startrack.app.twin.replay import sources_from_images

    root, real, truth = real_folder
    scene = load_scene(root / "scene.toml")
    res = Solver(scene.nominal_camera(), SolverConfig()).identify_image(real / "img7.png")
    doc = frame_result_to_dict(res)
    from_json = sources_from_identify_json(_write(root / "img7.identify.json", doc), scene)[0]
    from_images = sources_from_images(scene, [real / "img7.png"])[0]
    assert from_json.identification["refitted_to_scene_camera"]
    assert from_images.identification["refitted_to_scene_camera"]
    assert _angle_arcsec(from_json.R_cam_icrs, from_images.R_cam_icrs) < 0.05  # arccos resolves ~0.01″
    assert from_images.identification["scene_camera_rms_px"] < 0.3
    # within the attitude error of ~60 stars at 0.05 px (boresight ~2″, roll ~15″ at 258″/px)
    assert _angle_arcsec(from_images.R_cam_icrs, truth["img7"]["R_cam_icrs"]) < 30.0


def _write(path, doc):
    path.write_text(json.dumps(doc))
    return path


def test_exposure_time_is_read_from_fits_and_exif(tmp_path):
    from PIL import Image

    write_image(tmp_path / "a.fits", np.zeros((4, 5), np.uint16), fits_cards={"EXPTIME": 2.5})
    assert image_exposure_s(tmp_path / "a.fits") == 2.5
    im = Image.fromarray(np.zeros((4, 5), np.uint8))
    exif = Image.Exif()
    exif.get_ifd(0x8769)[0x829A] = 0.125
    im.save(tmp_path / "b.jpg", exif=exif)
    assert image_exposure_s(tmp_path / "b.jpg") == 0.125
    write_image(tmp_path / "c.png", np.zeros((4, 5), np.uint16))
    assert image_exposure_s(tmp_path / "c.png") is None


def test_bad_input_gives_clear_errors(real_folder, tmp_path, capsys):
    root, real, _ = real_folder
    scene = str(root / "scene.toml")
    noise = tmp_path / "noise"
    noise.mkdir()
    write_image(noise / "a.png", np.random.default_rng(0).integers(90, 110, (240, 320)).astype(np.uint16))
    write_image(noise / "b.png", np.zeros((100, 100), np.uint16))  # another size than the camera
    capsys.readouterr()
    assert run([scene, "--attitudes-from", str(noise), "-o", str(tmp_path / "o1")]) == 2
    err = capsys.readouterr().err
    assert f"{noise}: no frame was identified" in err and "b.png: size 100x100 does not match" in err
    assert not (tmp_path / "o1").exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    assert run([scene, "--attitudes-from", str(empty), "-o", str(tmp_path / "o2")]) == 2
    assert "no images (looked for .png" in capsys.readouterr().err
    assert run([scene, "--attitudes-from", str(tmp_path / "missing"), "-o", str(tmp_path / "o3")]) == 2
    assert "no such file or folder" in capsys.readouterr().err
    assert run([scene, "--attitudes-from", str(real), "-o", str(real)]) == 2
    assert "is the --attitudes-from folder" in capsys.readouterr().err
    assert run([scene, "--attitudes-from", str(real), "-o", str(tmp_path / "o4"), "--frames", "3"]) == 2
    assert "--frames does not apply" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "startrack-frame-truth", "image": "x.png"}))
    assert run([scene, "--attitudes-from", str(bad), "-o", str(tmp_path / "o5")]) == 2
    assert "not a startrack identify object" in capsys.readouterr().err
    # one unidentifiable frame among good ones is skipped and listed, not an error
    mixed = tmp_path / "mixed"
    shutil.copytree(real, mixed)
    shutil.copy(noise / "b.png", mixed / "zz.png")
    out = tmp_path / "o6"
    assert run([scene, "--attitudes-from", str(mixed), "-o", str(out)]) == 0
    listing = json.loads((out / "replay.json").read_text())
    assert [f["image"] for f in listing["frames"]] == ["img7.png", "img8.png"]
    assert [s["source_image"].split("/")[-1] for s in listing["skipped"]] == ["zz.png"]
    assert load_scene(out / "scene.toml").camera.width_px == 320


def test_rerun_shows_the_real_frame_beside_its_twin(real_folder, tmp_path):
    """``--rrd``: each pair under parallel entity paths (frames/real, frames/twin), the real image as startrack
    reads it, the twin's stars on both."""
    rr = pytest.importorskip("rerun")
    root, real, truth = real_folder
    rrd = tmp_path / "replay.rrd"
    assert (
        run([str(root / "scene.toml"), "--attitudes-from", str(real), "-o", str(tmp_path / "out"), "--rrd", str(rrd)])
        == 0
    )
    rec = rr.dataframe.load_recording(str(rrd))
    paths = {c.entity_path for c in rec.schema().component_columns()}
    want = {"/frames/real/image", "/frames/twin/image", "/frames/real/image/twin_stars", "/frames/twin/image/stars"}
    assert want <= paths, paths
    for entity in ("/frames/real/image", "/frames/twin/image", "/frames/pair"):
        assert rec.view(index="frame", contents=entity).select().read_all().num_rows == 2
    # the real image logged is the real frame's pixels (16-bit PNG: uint16, the same values)
    t = rec.view(index="frame", contents="/frames/real/image").select().read_all()
    buf = [c for c in t.column_names if "buffer" in c.lower()][0]
    pixels = np.asarray(t.column(buf)[0].as_py()[0], np.uint8).view(np.uint16)
    np.testing.assert_array_equal(pixels.reshape(240, 320), load_image(real / "img7.png").pixels.astype(np.uint16))
