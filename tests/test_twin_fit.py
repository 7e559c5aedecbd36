"""fit-scene (startrack.app.twin): a scene fitted to frames the simulator rendered with known truth.

Two scenes of one camera (sky 150 and 900 e/s, so that the tiles span levels for photon transfer)
render three frames each; the fit must recover the truth within 3σ of its stated uncertainty (or the
documented tolerance), write a scene that startrack.scene loads, refuse a folder where nothing is
identified, and mark as assumed what one frame cannot determine.
"""

from __future__ import annotations

import io
import json
import shutil
from contextlib import redirect_stderr, redirect_stdout

import numpy as np
import pytest

from startrack.cli import main

TRUTH = dict(gain=2.0, read_noise=5.0, bias=100.0, sky=(150.0, 900.0), gradient=(0.2, -0.1), zp=2.0e6)
TRUTH.update(sigma=1.0, ellipticity=0.15, angle=30.0)

SCENE = """
[scene]
name = "twin-truth-{tag}"
[camera]
width_px = 512
height_px = 384
focal_length_px = 2000.0
[sensor]
exposure_s = 1.0
zero_point_photons_per_s = 2.0e6
quantum_efficiency = 1.0
read_noise_e = 5.0
dark_current_e_per_s = 0.0
gain_e_per_adu = 2.0
bias_adu = 100.0
bit_depth = 16
full_well_e = 60000.0
hot_pixel_count = 12
hot_pixel_e_per_s = 4000.0
hot_pixel_seed = 7
[optics]
psf_sigma_px = 1.0
psf_ellipticity = 0.15
psf_angle_deg = 30.0
[background]
sky_e_per_s = {sky}
gradient_fraction = [0.2, -0.1]
[catalog]
mag_limit = 6.5
render_mag_limit = 8.5
[attitude]
mode = "fixed"
ra_deg = {ra}
dec_deg = {dec}
roll_deg = [0.0, 40.0, 100.0]
[frames]
count = 3
seed = 1
"""


def _cli(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        rc = main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def _simulated_folder(root, optics: str = ""):
    """Six frames of the two scenes (``optics`` lines added to their ``[optics]``) in ``root/frames``."""
    folder = root / "frames"
    folder.mkdir()
    pointings = {"a": ([83.8, 280.0, 10.0], [-5.0, 38.0, 60.0]), "b": ([300.0, 50.0, 120.0], [40.0, 20.0, 10.0])}
    for tag, sky in zip("ab", TRUTH["sky"]):
        ra, dec = pointings[tag]
        text = SCENE.format(tag=tag, sky=sky, ra=ra, dec=dec).replace("[optics]\n", "[optics]\n" + optics)
        (root / f"{tag}.toml").write_text(text)
        rc, _, err = _cli(["simulate", root / f"{tag}.toml", "-o", root / tag, "-q"])
        assert rc == 0, err
        for png in sorted((root / tag).glob("*.png")):
            shutil.copy(png, folder / f"{tag}_{png.name}")
    return folder


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """Six simulated frames in one folder, the camera, and the truth hot pixels."""
    root = tmp_path_factory.mktemp("twin")
    folder = _simulated_folder(root)
    hot = json.loads((root / "a" / "frame_0000.json").read_text())["hot_pixels"]
    return {"folder": folder, "camera": root / "a" / "nominal.cameramodel", "hot": hot, "root": root}


def _within(est: dict, truth: float, n_sigma: float = 3.0, floor: float = 0.0) -> bool:
    return abs(est["value"] - truth) <= n_sigma * est["sigma"] + floor


def test_fit_recovers_the_simulated_camera(frames, tmp_path):
    from startrack.app.twin.fit import fit_scene
    from startrack.scene import load_scene

    out = tmp_path / "twin.toml"
    rep = fit_scene(frames["folder"], out, camera_path=frames["camera"], bias_adu=TRUTH["bias"])
    e = rep["estimates"]
    assert rep["sensor_mode"] == "photon-transfer"
    assert e["sensor.gain_e_per_adu"]["status"] == "measured"
    assert _within(e["sensor.gain_e_per_adu"], TRUTH["gain"])
    assert _within(e["sensor.read_noise_e"], TRUTH["read_noise"])
    # per-frame sky (the scene holds the median): each frame against its scene's truth, 1 %
    for row in rep["frames"]:
        sky = TRUTH["sky"][0 if row["name"].startswith("a_") else 1]
        assert abs(row["sky_e_per_s"] - sky) < 0.01 * sky
    gx, gy = e["background.gradient_fraction"]["value"]
    sgx, sgy = e["background.gradient_fraction"]["sigma"]
    assert abs(gx - TRUTH["gradient"][0]) <= 3 * sgx + 0.01 and abs(gy - TRUTH["gradient"][1]) <= 3 * sgy + 0.01
    # PSF: σ, ellipticity and angle within 3σ plus 1 % (the fit's model error at σ = 1 px)
    assert _within(e["optics.psf_sigma_px"], TRUTH["sigma"], floor=0.01)
    assert _within(e["optics.psf_ellipticity"], TRUTH["ellipticity"], floor=0.005)
    assert _within(e["optics.psf_angle_deg"], TRUTH["angle"], floor=0.5)
    assert _within(e["optics.psf_sigma_radial_fraction"], 0.0)
    # photometry: zero point (QE 1), no colour term, no vignetting
    zp = e["sensor.zero_point_photons_per_s"]
    assert abs(zp["value"] - TRUTH["zp"]) <= 3 * zp["sigma"] + 0.005 * TRUTH["zp"]
    assert _within(e["photometry.colour_term"], 0.0, floor=0.005)
    v2, v4 = e["vignetting.radial_coeffs"]["value"]
    s2, s4 = e["vignetting.radial_coeffs"]["sigma"]
    assert abs(v2) <= 3 * s2 + 0.01 and abs(v4) <= 3 * s4 + 0.01
    # hot pixels: exactly the renderer's, at its rate (4000 e/s, ± 5 %)
    csv = np.atleast_2d(np.loadtxt(out.with_name("twin.hotpixels.csv"), delimiter=",", skiprows=1))
    assert {(int(x), int(y)) for x, y, _ in csv} == {(h["x"], h["y"]) for h in frames["hot"]}
    assert np.all(np.abs(csv[:, 2] - 4000.0) < 200.0)
    # no false stars rendered: none claimed
    assert e["false_stars.max_count"]["value"] <= 1
    # the stars lie where the camera puts them: no scatter beyond the twin's own centroids
    ps = e["optics.position_scatter_px"]
    assert ps["value"] == 0.0 or ps["value"] <= 3 * ps["sigma"] + 0.1, ps
    scene = load_scene(out)
    assert scene.sensor.hot_pixel_map is not None and scene.camera.cameramodel is not None
    assert scene.frames.count == 6 and scene.attitude.mode == "fixed"


def test_fit_recovers_a_simulated_position_scatter(tmp_path):
    """Frames whose stars the renderer moved by N(0, 1.5²) px per axis: the fitted scatter within 3σ plus 10 %,
    and the twin's stars then as far off the camera as the frames' (startrack.app.twin.position_scatter)."""
    from startrack.app.twin.fit import fit_scene

    truth = 1.5
    folder = _simulated_folder(tmp_path, f"position_scatter_px = {truth}\n")
    rep = fit_scene(folder, tmp_path / "s.toml", camera_path=tmp_path / "a" / "nominal.cameramodel")
    ps = rep["estimates"]["optics.position_scatter_px"]
    assert ps["status"] == "measured" and ps["sigma"] > 0
    assert abs(ps["value"] - truth) <= 3 * ps["sigma"] + 0.1 * truth, ps
    row = rep["position_scatter"]
    assert row["real_rms_px"] > 2 * row["twin_rms_px"]  # 2-D RMS √2 · 1.5 px against the centroids' own
    assert row["twin_scattered_rms_px"] == pytest.approx(row["real_rms_px"], rel=0.25)


def test_cli_writes_a_scene_the_schema_loads(frames, tmp_path):
    from startrack.scene import load_scene

    out = tmp_path / "cli" / "twin.toml"
    md = tmp_path / "cli" / "twin.md"
    rc, text, err = _cli(["fit-scene", frames["folder"], "-o", out, "--camera", frames["camera"], "--report", md])
    assert rc == 0, err
    assert "gain_e_per_adu" in text and md.read_text().startswith("# Camera twin")
    rep = json.loads(out.with_name("twin.fit.json").read_text())
    pt = rep["photon_transfer"]
    # the intercept r²/g² - bias/g of the truth: 25/4 - 100/2
    truth = TRUTH["read_noise"] ** 2 / TRUTH["gain"] ** 2 - TRUTH["bias"] / TRUTH["gain"]
    assert abs(pt["intercept_adu2"] - truth) <= 3 * pt["sigma_intercept_adu2"]
    assert rep["estimates"]["sensor.bias_adu"]["status"] == "assumed"
    # real against twin: six pairs, the twin rendered with the real frames' stems; PSF, identified stars
    # and zero point match (background and detections do not pair by pair: one scene holds one sky)
    comp = rep["comparison"]
    assert len(comp["pairs"]) == 6 and (out.parent / "twin.twin" / "a_frame_0000.png").is_file()
    for key in ("psf_sigma_px", "identified", "zero_point_mag"):
        assert comp["summary"][key]["met"], (key, comp["summary"][key])
    assert md.with_name("twin_flux.png").stat().st_size > 1000 and "Real against twin" in md.read_text()
    scene = load_scene(out)
    assert scene.output.file_format == "png"
    assert "# ±" in out.read_text() or "± " in out.read_text()


def test_one_frame_marks_what_it_cannot_determine(frames, tmp_path):
    from startrack.app.twin.fit import fit_scene
    from startrack.scene import load_scene

    one = tmp_path / "one"
    one.mkdir()
    shutil.copy(next(frames["folder"].glob("a_*.png")), one)
    out = tmp_path / "one.toml"
    rep = fit_scene(one, out, camera_path=frames["camera"])
    e = rep["estimates"]
    assert e["sensor.bias_adu"]["status"] == "assumed"
    assert e["sensor.read_noise_e"]["status"] == "assumed"
    assert "one frame" in e["sensor.hot_pixel_map"]["note"]
    assert "one frame" in e["background.sky_e_per_s"]["note"]
    assert e["optics.position_scatter_px"]["status"] == "assumed" and rep["position_scatter"] is None
    load_scene(out)


def test_nothing_identified_is_a_clear_error(frames, tmp_path):
    import cv2

    noise = tmp_path / "noise"
    noise.mkdir()
    rng = np.random.default_rng(3)
    for i in range(2):
        cv2.imwrite(str(noise / f"n{i}.png"), rng.normal(300, 10, (384, 512)).astype(np.uint16))
    rc, _, err = _cli(["fit-scene", noise, "-o", tmp_path / "n.toml", "--camera", frames["camera"], "-q"])
    assert rc == 2 and "no frame identified" in err and "camera" in err
    rc, _, err = _cli(["fit-scene", noise, "-o", tmp_path / "n.toml", "-q"])
    assert rc == 2 and "no camera given" in err and "--fov-deg" in err
    empty = tmp_path / "empty"
    empty.mkdir()
    rc, _, err = _cli(["fit-scene", empty, "-o", tmp_path / "e.toml", "--camera", frames["camera"], "-q"])
    assert rc == 2 and "no images" in err
    assert not (tmp_path / "n.toml").exists()


def test_jpeg_frames_get_an_effective_noise_model(frames, tmp_path):
    import cv2

    from startrack.app.twin.fit import fit_scene
    from startrack.scene import load_scene

    jp = tmp_path / "jpeg"
    jp.mkdir()
    for png in sorted(frames["folder"].glob("a_*.png")):
        img = cv2.imread(str(png), cv2.IMREAD_UNCHANGED).astype(float)
        cv2.imwrite(
            str(jp / (png.stem + ".jpg")), np.clip(img / 4, 0, 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 85]
        )
    out = tmp_path / "j.toml"
    rep = fit_scene(jp, out, camera_path=frames["camera"])
    e = rep["estimates"]
    assert rep["sensor_mode"] == "effective" and "ill-posed" in e["sensor.gain_e_per_adu"]["note"]
    assert e["output.file_format"]["value"] == "jpeg" and abs(e["output.jpeg_quality"]["value"] - 85) <= 2
    scene = load_scene(out)
    assert scene.sensor.bit_depth == 8
