"""The camera twin's tone curve (issue 19): ``[output] gamma`` fitted back from rendered frames of a known γ by
forced aperture photometry of catalogue stars, linear frames found linear, the linearisation against the
renderer's output stage, the linear-domain measurements, bad input."""

import numpy as np
import pytest

from startrack.app.twin.estimate import Estimate
from startrack.app.twin.linear_domain import linear_frame, slope_at
from startrack.app.twin.measure import FrameMeasurement
from startrack.app.twin.noise import Plane, TileStats
from startrack.app.twin.tone_curve import (
    FrameSample,
    fit_tone_curve,
    frame_samples,
    gamma_estimate,
    linearise,
)
from startrack.catalog import load_catalog
from startrack.render import Renderer
from startrack.render.output import stored_levels
from startrack.scene import parse_scene

SCENE = """
[camera]
width_px = 640
height_px = 480
focal_length_px = 900.0
[sensor]
bit_depth = 12
exposure_s = 1.0
zero_point_photons_per_s = 2000000.0
full_well_e = 200000.0
[optics]
psf_sigma_px = 1.0
[catalog]
mag_limit = 8.0
[output]
gamma = {gamma}
[frames]
seed = {seed}
"""
FULL = 4095.0
RADIUS_PX = 4


@pytest.fixture(scope="module")
def catalog():
    return load_catalog(8.0, 2025.0)


def _samples(gamma: float, seed: int, catalog, n_frames: int = 5):
    r = Renderer(parse_scene(SCENE.format(gamma=gamma, seed=seed), "tone"), catalog)
    out = []
    for i in range(n_frames):
        fr = r.render_index(i)
        out.append(frame_samples(fr.image, catalog, np.asarray(fr.truth["R_cam_icrs"]), r.actual, RADIUS_PX))
    return out


@pytest.mark.parametrize("gamma,seed", [(1.8, 11), (1.0, 12), (0.7, 13)])
def test_a_rendered_tone_curve_is_fitted_back_within_3_sigma(gamma, seed, catalog):
    fit = fit_tone_curve(_samples(gamma, seed, catalog), FULL)
    assert fit is not None and fit.n_frames >= 3 and np.isfinite(fit.sigma)
    assert 0 < fit.sigma < 0.15
    assert abs(fit.gamma - gamma) <= 3 * fit.sigma
    est = gamma_estimate(fit, low_bit=True)
    assert est.status == "measured" and est.sigma == pytest.approx(fit.sigma)
    if gamma == 1.0:  # a linear camera keeps a linear twin, with the fitted value in the note
        assert est.value == 1.0 and f"{fit.gamma:.3f}" in est.note
    else:
        assert est.value == pytest.approx(fit.gamma)


@pytest.mark.parametrize("gamma,seed", [(0.55, 21), (1.0, 22)])
def test_a_super_linear_response_is_reported_star_by_star_when_the_twin_stays_linear(gamma, seed, catalog):
    from startrack.app.twin.tone_curve import POWER_WARNING, response_power, response_power_term

    samples = _samples(gamma, seed, catalog)
    p, sig, n = response_power(samples, FULL)
    assert n >= 20 and 0 < sig < 0.1
    # light in file units grows as flux^(1/γ) where a star outshines the level it sits on, and linearly (the
    # curve's slope at that level) where it does not: p lies between 1 and 1/γ; selecting bright-enough stars
    # flattens it a little more
    if gamma < 1:
        assert 1 + POWER_WARNING + 3 * sig < p <= 1 / gamma + 3 * sig
    else:
        assert 1 - 0.25 - 3 * sig <= p <= 1 + 3 * sig
    term = response_power_term(samples, FULL, gamma=1.0)
    if gamma < 1:  # the scene keeps gamma 1 (say the binned fit gave none): the diagnostic says so
        assert term is not None and term.value == pytest.approx(p) and "not linear" in term.note
    else:
        assert term is None
    assert response_power_term(samples, FULL, gamma=0.55) is None  # a scene with the curve: nothing to report
    assert response_power([None], FULL)[2] == 0


def test_16_bit_input_stays_linear_unless_clearly_not_and_a_bound_is_no_measurement():
    from startrack.app.twin.tone_curve import ToneCurveFit

    slight = ToneCurveFit(1.06, 0.01, 0.95, 5, 20, 300, np.zeros(5))  # 6σ, but within 0.1 of 1
    assert gamma_estimate(slight, low_bit=False).value == 1.0
    assert gamma_estimate(slight, low_bit=True).value == pytest.approx(1.06)
    clear = ToneCurveFit(2.2, 0.05, 0.5, 5, 20, 300, np.zeros(5))
    assert gamma_estimate(clear, low_bit=False).value == pytest.approx(2.2)
    bound = ToneCurveFit(0.25, 0.3, 1.34, 2, 4, 25, np.zeros(0))  # feb16's: the search's bound, not a measurement
    est = gamma_estimate(bound, low_bit=True)
    assert est.value == 1.0 and est.status == "assumed" and "bound" in est.note


def test_linearise_inverts_the_renderers_output_stage():
    from startrack.scene import OutputSpec

    a = np.arange(0, 4096, 7)
    for gamma in (0.6, 1.0, 2.2):
        v = stored_levels(a, OutputSpec(gamma=gamma), 12).astype(float)
        back = linearise(v, gamma, FULL)
        assert np.array_equal(stored_levels(back, OutputSpec(gamma=gamma), 12), v)  # exact in the file's units
        # and the sensor's ADU within what one stored step of ±1/2 spans
        step = np.maximum(linearise(v + 0.5, gamma, FULL) - back, back - linearise(v - 0.5, gamma, FULL))
        assert np.all(np.abs(back - a) <= step + 1e-9)
    assert np.array_equal(linearise([-3.0, 5000.0], 2.0, FULL), [0.0, FULL])  # clipped to the file's range


def test_linear_frame_moves_levels_and_slopes_into_linear_adu():
    tiles = TileStats(
        *(np.array([10.0, 20.0]),) * 2, np.array([50.0, 60.0]), np.array([4.0, 9.0]), np.array([100, 100]), np.zeros(2)
    )
    plane = Plane(50.0, 2.0, -1.0, (0.1, 0.2, 0.2), 1.5)
    fm = FrameMeasurement(
        "f",
        "f.png",
        (10, 10),
        True,
        tiles=tiles,
        plane=plane,
        noise_adu=3.0,
        level_median_adu=50.0,
        level_q84_adu=53.0,
        star_flux_adu=np.array([100.0]),
    )
    assert linear_frame(fm, 1.0, 255.0) is fm
    lin = linear_frame(fm, 2.0, 255.0)
    d = slope_at(50.0, 2.0, 255.0)
    assert d == pytest.approx(2.0 * 50.0 / 255.0)
    assert lin.plane.level_adu == pytest.approx(255.0 * (50.0 / 255.0) ** 2)
    assert lin.plane.slope_x_adu == pytest.approx(2.0 * d) and lin.noise_adu == pytest.approx(3.0 * d)
    assert np.allclose(lin.tiles.mean_adu, 255.0 * (np.array([50.0, 60.0]) / 255.0) ** 2)
    assert lin.star_flux_adu[0] == pytest.approx(100.0 * d)  # no catalogue stars measured: L' at the level
    assert fm.plane.level_adu == 50.0  # the file-unit measurement is left as it was


def test_bad_input_gives_no_fit_and_an_assumed_linear_response(catalog):
    assert fit_tone_curve([], FULL) is None
    assert fit_tone_curve([None, None], FULL) is None
    empty = FrameSample(np.zeros(0), np.zeros((0, 5, 5)), np.ones((5, 5), bool), np.ones((5, 5), bool))
    assert fit_tone_curve([empty], FULL) is None
    est = gamma_estimate(None, low_bit=True, linearity=(0.8, 0.05))
    assert isinstance(est, Estimate) and est.status == "assumed" and est.value == 1.0 and "0.800" in est.note
    # a frame whose attitude points no catalogue star into view has no sample
    far = np.eye(3)
    r = Renderer(parse_scene(SCENE.format(gamma=1.0, seed=1), "tone"), catalog)
    img = np.zeros((480, 640))
    got = frame_samples(img, catalog.subset(np.zeros(0, np.int64)), far, r.actual, RADIUS_PX)
    assert got is None


def _gain_samples(scales, catalog, seed: int = 21):
    """Frames of one camera whose zero points differ by ``scales`` (a folder mixing gains)."""
    base = parse_scene(SCENE.format(gamma=1.0, seed=seed), "gains")
    out = []
    for i, s in enumerate(scales):
        sc = base.with_section("sensor", zero_point_photons_per_s=base.sensor.zero_point_photons_per_s * s)
        r = Renderer(sc, catalog)
        fr = r.render_index(i)
        out.append(frame_samples(fr.image, catalog, np.asarray(fr.truth["R_cam_icrs"]), r.actual, RADIUS_PX))
    return out


def test_frames_at_other_gains_get_their_own_zero_point_and_one_setting_keeps_one(catalog):
    from startrack.app.twin.frame_gain import MIN_SPREAD_MAG, frame_scales
    from startrack.app.twin.tone_curve import frame_offsets_mag

    scales = [1.0, 2.5, 0.4, 1.0, 6.0]
    samples = _gain_samples(scales, catalog)
    dm, sig = frame_offsets_mag(samples, [1.0] * 5, FULL)
    truth = -2.5 * np.log10(scales)
    truth -= np.median(truth)
    assert np.all(np.isfinite(dm)) and np.all(sig > 0)
    assert np.all(np.abs(dm - truth) <= np.maximum(3 * sig, 0.03))  # light per catalogue flux, frame by frame
    got, off, rep = frame_scales(samples, [1.0] * 5, FULL)
    assert rep["used"] and rep["spread_mag"] > MIN_SPREAD_MAG
    assert np.allclose(np.array(got) / np.median(got), np.array(scales) / np.median(scales), rtol=0.05)
    # the exposure is taken out: the same frames called 2 s long are 0.75 mag fainter per second
    dm2, _ = frame_offsets_mag(samples[:3] + [samples[3]], [1.0, 1.0, 1.0, 2.0], FULL)
    assert dm2[3] - dm2[0] == pytest.approx(dm[3] - dm[0] + 2.5 * np.log10(2.0), abs=1e-9)
    # shifted onto a reference (the photometric residuals), which also fills a frame without an offset
    ref = np.array([0.5, np.nan, np.nan, 0.5, np.nan])
    _, off_ref, _ = frame_scales(samples[:4] + [None], [1.0] * 5, FULL, reference_mag=ref)
    assert off_ref[0] == pytest.approx(0.5 + (dm[0] - dm[3]) / 2, abs=0.05) and off_ref[4] == 0.0
    one, _, rep1 = frame_scales(_gain_samples([1.0] * 4, catalog, seed=22), [1.0] * 4, FULL)
    assert one is None and not rep1["used"] and rep1["spread_mag"] < MIN_SPREAD_MAG


def test_a_frames_zero_point_scale_reaches_the_twins_renders_and_the_replay(tmp_path):
    import json

    from startrack.app.twin.matching import _frame_scene, frame_key
    from startrack.app.twin.replay import ReplaySource, frame_scene
    from startrack.app.twin.replay_sources import sources_from_fit_report

    sc = parse_scene(SCENE.format(gamma=1.0, seed=1), "gains")
    zp = sc.sensor.zero_point_photons_per_s
    key = frame_key([1.0, 2.0], [None, 3.0], None, 1, [1.0, 0.25])
    assert key == (2.0, 3.0, None, 0.25)
    s = _frame_scene(sc, *key)
    assert s.sensor.zero_point_photons_per_s == pytest.approx(0.25 * zp) and s.sensor.exposure_s == 2.0
    assert frame_key([1.0], None, None, 0)[3] is None and _frame_scene(sc, 1.0, None).sensor == sc.sensor
    R = np.eye(3)
    src = ReplaySource(image="f.png", stem="f", R_cam_icrs=R, zero_point_scale=4.0)
    assert frame_scene(sc, src).sensor.zero_point_photons_per_s == pytest.approx(4.0 * zp)
    rep = {
        "folder": str(tmp_path),
        "frames": [{"name": "f.png", "identified": True, "R_cam_icrs": R.tolist(), "zero_point_scale": 0.5}],
    }
    (tmp_path / "f.fit.json").write_text(json.dumps(rep))
    got = sources_from_fit_report(tmp_path / "f.fit.json", sc)
    assert got[0].zero_point_scale == 0.5
