"""Lens-model selection, the residual map, priors instead of refusals, and mrcal interoperability (issue 15).

Truth is simulated: synthetic matches (startrack.calibrate.synthetic: stars projected by the actual
camera, Gaussian centroid noise) for the library, and rendered scenes (a copy of scenes/demo.toml)
for the command line.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import mrcal
import numpy as np
import pytest

from startrack.calibrate import calibrate_camera
from startrack.calibrate.selection import residual_map, select_model
from startrack.calibrate.synthetic import simulate_matches
from startrack.calibrate.validity import layout_of, projection_sigma_px, valid_intrinsics_region
from startrack.camera import Camera
from startrack.catalog import load_catalog
from startrack.cli import main

W, H = 1392, 1040
DEMO = Path(__file__).resolve().parents[1] / "scenes" / "demo.toml"


@pytest.fixture(scope="module")
def catalog():
    return load_catalog(6.0)


def _wide(fov_deg=27.0):
    f = (W / 2) / math.tan(math.radians(fov_deg / 2))
    nominal = Camera.pinhole(f, W, H)
    cx, cy = nominal.center_px
    actual = Camera("LENSMODEL_OPENCV4", [f * 1.01, f * 1.01, cx + 6, cy - 4, -0.12, 0, 0, 0], W, H)
    return nominal, actual


@pytest.fixture(scope="module")
def wide_sim(catalog):
    nominal, actual = _wide()
    return simulate_matches(catalog, nominal, actual, 6, 0.05, np.random.default_rng(3), max_stars=40)


@pytest.fixture(scope="module")
def wide_selection(wide_sim):
    return select_model(wide_sim.frames, wide_sim.nominal, candidates=("pinhole", "opencv4", "opencv5"), folds=3)


def test_auto_picks_opencv4_for_a_distorted_wide_lens(wide_selection, wide_sim):
    sel = wide_selection
    assert sel.chosen == "opencv4" and sel.criterion == "heldout" and sel.cv == "frames"
    rows = {s.model: s for s in sel.scores if not s.fxfy}
    assert rows["pinhole"].heldout_rms_px > 5 * rows["opencv4"].heldout_rms_px
    assert rows["opencv4"].heldout_rms_px < 2 * wide_sim.sigma_px
    cal, act = sel.result, wide_sim.actual
    assert abs(cal.camera.focal_length_px - act.focal_length_px) < 4 * cal.sigma["f"]
    assert abs(cal.estimate["k1"] - (-0.12)) < 4 * cal.sigma["k1"]
    table = "\n".join(sel.table_lines())
    assert "held-out" in table and re.search(r"opencv4 .*\*", table)
    assert [r["model"] for r in sel.to_dict()["table"] if not r["fxfy"]] == ["pinhole", "opencv4", "opencv5"]
    # square pixels: the chosen model with fx, fy separately is tried and not taken
    assert not sel.chosen_fxfy and not sel.score("opencv4", fxfy=True).chosen
    assert np.isfinite(sel.score("opencv4", fxfy=True).heldout_rms_px)


def test_auto_takes_fx_fy_for_an_anisotropic_scale(catalog):
    """fy 0.2 % below fx (non-square pixels, or refraction on the ground): auto fits them separately."""
    nominal, actual = _wide()
    fx, fy, cx, cy, *dist = actual.intrinsics
    aniso = Camera(actual.lensmodel, [fx, fy * 0.998, cx, cy, *dist], W, H)
    sim = simulate_matches(catalog, nominal, aniso, 6, 0.05, np.random.default_rng(5), max_stars=40)
    sel = select_model(sim.frames, nominal, candidates=("pinhole", "opencv4"), folds=3)
    assert sel.chosen == "opencv4" and sel.chosen_fxfy
    one_f, two_f = sel.score("opencv4"), sel.score("opencv4", fxfy=True)
    assert two_f.chosen and two_f.heldout_rms_px < 0.5 * one_f.heldout_rms_px
    est, sig = sel.result.estimate, sel.result.sigma
    assert abs(est["fy"] - fy * 0.998) < 4 * sig["fy"] and abs(est["fx"] - fx) < 4 * sig["fx"]
    assert any("fx and fy fitted separately" in n for n in sel.notes)


def test_residual_map_flags_the_wrong_model(wide_selection, wide_sim):
    rows = {s.model: s for s in wide_selection.scores if not s.fxfy}
    bad = residual_map(wide_sim.frames, rows["pinhole"].result)
    good = residual_map(wide_sim.frames, rows["opencv4"].result)
    assert bad.structured and bad.flagged.sum() >= 5 and "structured" in bad.message()
    assert not good.structured and good.p_value > 1e-3
    assert bad.count.shape == (6, 8) and bad.count.sum() == rows["pinhole"].result.n_stars_used
    # barrel distortion: the pinhole's residuals (project - observed) point outward at the corners
    corner = bad.mean_px[0, 0]
    assert np.all(np.isnan(corner)) or (corner[0] < 0 and corner[1] < 0)


def test_auto_picks_pinhole_for_a_pinhole_camera(catalog):
    nominal, actual = _wide()
    pin = Camera.pinhole(actual.focal_length_px, W, H, actual.cx_px, actual.cy_px)
    sim = simulate_matches(catalog, nominal, pin, 6, 0.05, np.random.default_rng(4), max_stars=40)
    sel = select_model(sim.frames, nominal, candidates=("pinhole", "opencv4"), folds=3)
    assert sel.chosen == "pinhole"
    assert not residual_map(sim.frames, sel.result).structured


def test_one_frame_cross_validates_by_star(wide_sim):
    sel = select_model(
        wide_sim.frames[:1] * 1, wide_sim.nominal, candidates=("pinhole", "opencv4"), folds=3, priors_when_weak=True
    )
    assert sel.cv == "stars" and all(np.isfinite(s.heldout_rms_px) for s in sel.scores)


@pytest.fixture(scope="module")
def narrow_sim():
    """A 6° field, 6 frames of at most 12 stars: the principal point is weakly determined (σ > 10 px)."""
    f = (W / 2) / math.tan(math.radians(3.0))
    nominal = Camera.pinhole(f, W, H)
    cx, cy = nominal.center_px
    actual = Camera.pinhole(f * 1.003, W, H, cx + 5, cy - 3)
    return simulate_matches(
        load_catalog(7.5), nominal, actual, 6, 0.1, np.random.default_rng(2), min_stars=8, max_stars=12
    )


def test_prior_instead_of_refusal(narrow_sim, tmp_path):
    plain = calibrate_camera(narrow_sim.frames, narrow_sim.nominal)
    assert not plain.determined and any("sigma_cx" in r or "sigma_cy" in r for r in plain.reasons)
    cal = calibrate_camera(narrow_sim.frames, narrow_sim.nominal, priors_when_weak=True, prior_pp_px=20.0)
    assert cal.determined and cal.warnings and "prior" in cal.warnings[0]
    assert set(cal.priors) == {"cx", "cy"} and cal.priors["cx"]["sigma"] == 20.0
    # the posterior σ is below both the stars' alone and the prior's
    for n in ("cx", "cy"):
        assert cal.sigma[n] < min(plain.sigma[n], 20.0)
        assert abs(cal.estimate[n] - getattr(narrow_sim.actual, f"{n}_px")) < 4 * cal.sigma[n]
    assert abs(cal.camera.focal_length_px - narrow_sim.actual.focal_length_px) < 4 * cal.sigma["f"]
    out = tmp_path / "cal.cameramodel"
    cal.write_camera(out)
    text = out.read_text()
    assert "cx = " in text and "+-" in text and "warning:" in text and "prior" in text
    m = mrcal.cameramodel(str(out))
    assert np.allclose(m.intrinsics()[1], cal.camera.intrinsics)
    region = m.valid_intrinsics_region()
    assert region is not None and region.shape[1] == 2 and np.allclose(region[0], region[-1])


def test_fix_principal_point_and_f_only(narrow_sim):
    nom = narrow_sim.nominal
    fixed = calibrate_camera(narrow_sim.frames, nom, fit_principal_point=False)
    assert fixed.param_names == ("f",) and fixed.determined
    assert (fixed.camera.cx_px, fixed.camera.cy_px) == (nom.cx_px, nom.cy_px)
    # the truth's principal point is 5.8 px away: f absorbs little of it on a 6° field
    assert abs(fixed.camera.focal_length_px / narrow_sim.actual.focal_length_px - 1) < 5e-4
    f_only = calibrate_camera(narrow_sim.frames, nom, model="opencv4", fit_principal_point=False, fit_distortion=False)
    assert f_only.param_names == ("f",) and np.all(f_only.camera.distortion == 0)


def test_distortion_prior_when_weak(narrow_sim):
    cal = calibrate_camera(narrow_sim.frames, narrow_sim.nominal, model="opencv4", priors_when_weak=True)
    assert cal.determined and {"k1", "k2"} <= set(cal.priors)
    assert cal.priors["k1"]["sigma"] == 0.05 and cal.sigma["k1"] <= 0.05
    with pytest.raises(ValueError, match="prior_sigma"):
        calibrate_camera(narrow_sim.frames, narrow_sim.nominal, prior_sigma={"k1": 0.1})


def test_projection_sigma_and_valid_region(narrow_sim, wide_selection):
    cal = calibrate_camera(narrow_sim.frames, narrow_sim.nominal, model="opencv4", priors_when_weak=True)
    layout = layout_of(cal)
    q = np.array([[696.0, 520.0], [0.0, 0.0], [1391.0, 1039.0], [100.0, 900.0]])
    sig = projection_sigma_px(cal.camera, layout, cal.covariance, q)
    # the prior-held distortion moves the corners more than the centre
    assert np.all(sig >= 0) and sig[1] > sig[0] and sig[2] > sig[0]
    # zero covariance: zero σ; a pure rotation-like principal-point shift is absorbed by the attitude
    assert np.allclose(projection_sigma_px(cal.camera, layout, 0 * cal.covariance, q), 0)
    tight = valid_intrinsics_region(cal, threshold_px=float(np.median(sig)))
    loose = valid_intrinsics_region(cal, threshold_px=100.0)
    assert tight.shape[0] >= 4 and np.allclose(tight[0], tight[-1])
    assert loose.shape == (5, 2)  # the whole imager

    def area(p):
        return abs(np.dot(p[:, 0], np.roll(p[:, 1], 1)) - np.dot(p[:, 1], np.roll(p[:, 0], 1))) / 2

    assert area(tight) < area(loose)
    assert valid_intrinsics_region(wide_selection.result).shape == (5, 2)


# ---- the command line on rendered scenes ---------------------------------------------------
def _scene(tmp: Path, distortion, frames=6) -> Path:
    s = DEMO.read_text()
    f_mm = (W / 2) * 0.018 / math.tan(math.radians(13.5))
    s = s.replace("width_px = 1024", f"width_px = {W}").replace("height_px = 1024", f"height_px = {H}")
    s = s.replace("focal_length_mm = 50.47", f"focal_length_mm = {f_mm:.4f}")
    s = re.sub(r"delta_f_fraction = .*", "delta_f_fraction = 0.01", s)
    s = re.sub(r"delta_x_px = .*", "delta_x_px = 6.0", s)
    s = re.sub(r"delta_y_px = .*", f"delta_y_px = -4.0\ndistortion = {list(distortion)}", s)
    s = re.sub(r"\ncount = \d+", f"\ncount = {frames}", s)
    s = s.replace("mag_limit = 6.0", "mag_limit = 5.5")  # ~35 stars a frame on 27°: fast fits
    path = tmp / "scene.toml"
    path.write_text(s)
    out = tmp / "frames"
    assert main(["simulate", str(path), "-o", str(out), "--quiet"]) == 0
    return out


def test_cli_auto_on_a_wide_distorted_scene(tmp_path, capsys):
    folder = _scene(tmp_path, [-0.12, 0, 0, 0])
    cal = tmp_path / "cal.cameramodel"
    assert main(["calibrate", str(folder), "-o", str(cal)]) == 0
    out = capsys.readouterr().out
    assert "lens models compared" in out and "held-out" in out
    report = json.loads((tmp_path / "report.json").read_text())
    sel = report["model_selection"]
    assert sel["chosen"] == "opencv4", sel
    got, actual = Camera.read(cal), Camera.read(folder / "actual.cameramodel")
    assert got.lensmodel == "LENSMODEL_OPENCV4"
    p = report["calibration"]["parameters"]
    assert abs(got.focal_length_px - actual.focal_length_px) < 5 * p["f_px"]["sigma"]
    assert abs(got.distortion[0] + 0.12) < 0.01
    assert not report["residual_map"]["structured"]
    png = tmp_path / "report_residuals.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    region = mrcal.cameramodel(str(cal)).valid_intrinsics_region()
    assert region is not None and len(region) >= 5
    # the explicit pinhole keeps its old behaviour, and the map says it is wrong
    pin = tmp_path / "pin.cameramodel"
    assert main(
        [
            "calibrate",
            str(folder),
            "-o",
            str(pin),
            "--model",
            "pinhole",
            "--report",
            str(tmp_path / "pin.json"),
            "--quiet",
        ]
    ) in (0, 1)
    rep = json.loads((tmp_path / "pin.json").read_text())
    assert "model_selection" not in rep and rep["residual_map"]["structured"]
    assert any("structured residuals" in w for w in rep["warnings"])


def test_cli_auto_on_the_undistorted_demo_and_f_only(tmp_path, capsys):
    folder = _scene(tmp_path, [])
    cal = tmp_path / "cal.cameramodel"
    assert main(["calibrate", str(folder), "-o", str(cal), "--quiet"]) == 0
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["model_selection"]["chosen"] == "pinhole"
    assert Camera.read(cal).lensmodel == "LENSMODEL_PINHOLE"
    # f only (for narrow fields): the principal point stays the nominal one; on this 27° field the frames then
    # disagree (the axis is 7 px off), which the one-camera test says: exit 0 or 1, the fit is reported either way
    f_only = tmp_path / "f.cameramodel"
    assert main(
        ["calibrate", str(folder), "-o", str(f_only), "--fit", "f", "--report", str(tmp_path / "f.json"), "--quiet"]
    ) in (0, 1)
    nominal = Camera.read(folder / "nominal.cameramodel")
    rep = json.loads((tmp_path / "f.json").read_text())
    assert rep["calibration"]["fitted"] == ["f"] and "model_selection" not in rep
    p = rep["calibration"]["parameters"]
    assert (p["cx_px"]["value"], p["cy_px"]["value"]) == (nominal.cx_px, nominal.cy_px)
    assert p["f_px"]["value"] != nominal.focal_length_px
