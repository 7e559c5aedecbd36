"""A power-law response for dark-subtracted frames (startrack.app.twin.power_response, issue 19).

The background under the curve is checked against sampled truth (the level and noise recovered from the
file-level fractions, the next fractions predicted), the level thresholds against a scan of every ADU,
and fit-scene against frames the simulator rendered through a known curve: 8-bit, the dark level removed
before the curve, as openstartracker's feb16 frames look.
"""

from __future__ import annotations

import io
import shutil
from contextlib import redirect_stderr, redirect_stdout
from types import SimpleNamespace

import numpy as np
import pytest

from startrack.app.twin.estimate import Estimate
from startrack.app.twin.power_response import curved_background, level_thresholds, power_response
from startrack.cli import main


def _file_values(level, sigma, power, n, seed, full=255.0):
    z = np.random.default_rng(seed).standard_normal(n)
    a = np.clip(np.floor(level + sigma * z + 0.5), 0, full)
    return np.clip(np.floor(full * (a / full) ** power + 0.5), 0, full)


@pytest.mark.parametrize("level, sigma, power", [(1.0, 6.3, 1.89), (3.5, 5.5, 1.89), (8.0, 3.0, 1.5)])
def test_level_and_noise_come_back_from_the_file_levels(level, sigma, power):
    v = _file_values(level, sigma, power, 2_000_000, seed=3)
    fractions = np.array([np.mean(v == j) for j in range(4)])
    bg = curved_background(fractions, power, 255.0)
    assert bg.level_adu == pytest.approx(level, abs=0.15)
    assert bg.sigma_adu == pytest.approx(sigma, rel=0.02)
    assert bg.predicted[:2] == pytest.approx(fractions[:2], abs=1e-9)  # the two it is fitted to
    assert bg.predicted[2] == pytest.approx(fractions[2], rel=0.05)  # the check: the model's next level


def test_level_thresholds_are_a_scan_of_every_adu():
    a = np.arange(256.0)
    for power in (1.0, 1.5, 1.89, 2.4):
        v = np.floor(255.0 * (a / 255.0) ** power + 0.5)
        scan = [a[v <= j].max() for j in range(4)]
        assert np.array_equal(level_thresholds(power, 255.0), scan)


def test_bad_fractions_and_powers_are_refused():
    with pytest.raises(ValueError, match="fractions"):
        curved_background([1.0, 0.0, 0.0, 0.0], 1.9, 255.0)
    with pytest.raises(ValueError, match="fractions"):
        curved_background([0.9, 0.0, 0.1, 0.0], 1.9, 255.0)
    with pytest.raises(ValueError, match="power"):
        curved_background([0.85, 0.13, 0.01, 0.0], 0.0, 255.0)


def test_linear_or_not_dark_subtracted_frames_keep_their_model():
    dark = SimpleNamespace(dark_subtract=Estimate(5.0))
    plain = SimpleNamespace(dark_subtract=Estimate(0.0))
    assert power_response([], None, dark, 255.0) is None  # no response power beyond linear
    assert power_response([], Estimate(1.9, 0.1), plain, 255.0) is None  # a background above 0: the tone curve's


SCENE = """
[scene]
name = "power-{tag}"
[camera]
width_px = 640
height_px = 480
focal_length_px = 1800.0
[sensor]
exposure_s = 1.0
zero_point_photons_per_s = 1.5e5
quantum_efficiency = 1.0
read_noise_e = 6.0
dark_current_e_per_s = 0.0
gain_e_per_adu = 1.0
bias_adu = 2.0
bit_depth = 8
full_well_e = 300.0
[optics]
psf_sigma_px = 1.3
[background]
sky_e_per_s = 0.0
[output]
gamma = {gamma}
[catalog]
mag_limit = 6.5
render_mag_limit = 8.0
[attitude]
mode = "fixed"
ra_deg = [83.8, 280.0, 10.0, 300.0]
dec_deg = [-5.0, 38.0, 60.0, 20.0]
roll_deg = [0.0, 40.0, 100.0, 10.0]
[frames]
count = 4
seed = 2
"""

GAMMA = 1.0 / 1.9


def _cli(argv) -> tuple[int, str]:
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        rc = main([str(a) for a in argv])
    return rc, err.getvalue()


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """Four frames rendered through v = M (a/M)^1.9 with the dark level removed before the curve."""
    root = tmp_path_factory.mktemp("power")
    (root / "truth.toml").write_text(SCENE.format(tag="truth", gamma=GAMMA))
    rc, err = _cli(["simulate", root / "truth.toml", "-o", root / "sim", "-q"])
    assert rc == 0, err
    folder = root / "frames"
    folder.mkdir()
    for png in sorted((root / "sim").glob("*.png")):
        shutil.copy(png, folder / png.name)
    return {"folder": folder, "camera": root / "sim" / "nominal.cameramodel"}


def test_fit_scene_puts_the_sensor_under_the_fitted_curve(frames, tmp_path):
    """The binned tone curve determines γ here; the sensor's level goes under it (the linear model's bias removed
    again after the curve left the twin's background at 0: bias = dark_subtract = 5 ADU, 0.5 e of noise)."""
    from startrack.app.twin.fit import fit_scene
    from startrack.scene import load_scene

    out = tmp_path / "fit.toml"
    rep = fit_scene(frames["folder"], out, camera_path=frames["camera"])
    est = rep["estimates"]
    g = est["output.gamma"]
    assert g["status"] == "measured" and abs(g["value"] - GAMMA) < 3.0 * g["sigma"]
    assert est["output.dark_subtract_adu"]["value"] == 0.0
    assert "power-law response" in est["sensor.bias_adu"]["note"]
    # the level and noise follow the fitted γ (here 1/2.06 against the true 1/1.9: a level of ~4 ADU, not 2)
    assert 0.0 <= est["sensor.bias_adu"]["value"] < 6.0
    assert est["sensor.read_noise_e"]["value"] == pytest.approx(6.0, rel=0.35)
    assert load_scene(out).output.dark_subtract_adu == 0.0


def test_the_stars_power_gives_gamma_and_the_sensor_under_it(frames):
    """Where the binned fit is undetermined (feb16), the stars' power p gives γ = 1/p with the same sensor terms."""
    from startrack.app.solver import Solver
    from startrack.app.twin.measure import measure_frame
    from startrack.app.twin.sensor_fit import fit_sensor
    from startrack.camera import Camera

    solver = Solver(Camera.read(frames["camera"]))
    measured = [measure_frame(solver, p) for p in sorted(frames["folder"].glob("*.png"))]
    ident = [f for f in measured if f.identified]
    assert len(ident) >= 3
    sensor = fit_sensor(measured, low_bit=True)
    assert sensor.dark_subtract.value > 0  # the linear model sees a dark-subtracted background
    curve = power_response(ident, Estimate(1.9, 0.1), sensor, 255.0)
    assert curve.gamma.value == pytest.approx(GAMMA) and curve.gamma.sigma == pytest.approx(0.1 / 1.9**2)
    assert curve.sensor.dark_subtract.value == 0.0 and curve.sensor.gain.value == 1.0
    assert curve.background.level_adu == pytest.approx(2.0, abs=1.0)
    assert curve.background.sigma_adu == pytest.approx(6.0, rel=0.1)
    assert curve.background.predicted[2] == pytest.approx(curve.background.measured[2], rel=0.15)


def _plane_frame(level, sx, sy, sigma_level):
    from startrack.app.twin.noise import Plane

    plane = Plane(level, sx, sy, (sigma_level, 0.1, 0.1), 1.0)
    return SimpleNamespace(plane=plane, level_median_adu=level)


def _linear_sensor(bias):
    from startrack.app.twin.estimate import assumed

    return SimpleNamespace(gain=Estimate(1.0), bias=Estimate(bias), dark_subtract=assumed(0.0, "none"))


def test_a_level_within_its_noise_of_the_bias_has_no_gradient():
    """Under a power-law curve a dark-subtracted frame's linearised level is its bias's: a gradient as a fraction of
    the sky above it was 2 and more, which the scene refuses (|gx| + |gy| <= 2)."""
    from startrack.app.twin.sensor_fit import sky_and_gradient

    frames = [_plane_frame(3.6, 0.4, -0.5, 0.2), _plane_frame(3.55, 0.3, -0.4, 0.2)]
    sky, grad, _ = sky_and_gradient(frames, _linear_sensor(3.5), [1.0, 1.0])
    assert grad.status == "assumed" and grad.value == (0.0, 0.0)
    assert sky.value == pytest.approx(0.075)


def test_gradients_keep_the_sky_positive():
    from startrack.app.twin.sensor_fit import sky_and_gradient

    frames = [_plane_frame(110.0, 30.0, -15.0, 0.1), _plane_frame(110.0, 2.0, -1.0, 0.1)]  # 3.0 + 1.5 > 2 on one
    _, grad, _ = sky_and_gradient(frames, _linear_sensor(100.0), [1.0, 1.0])
    gx, gy = grad.value
    assert abs(gx) + abs(gy) <= 2.0 + 1e-12
    assert gx / gy == pytest.approx(-2.0)  # the direction kept
