"""The measurement modules of startrack.app.twin against independent truth (seeded, pixel-level draws)."""

from __future__ import annotations

import numpy as np
import pytest

from startrack.app.twin.estimate import Estimate, assumed
from startrack.app.twin.hotpixels import candidates, hot_pixel_map
from startrack.app.twin.measure import exposure_from_name
from startrack.app.twin.noise import fit_plane, photon_transfer, star_mask, tile_statistics
from startrack.app.twin.photometry import fit_photometry
from startrack.app.twin.psf_fit import field_radius, fit_elliptical, summarise_psf
from startrack.app.twin.scene_writer import scene_text
from startrack.render.psf import accumulate, psf_stamps
from startrack.render.sensor import SensorModel, sample_adu


def test_photon_transfer_recovers_gain_and_intercept():
    rng = np.random.default_rng(5)
    sensor = SensorModel(read_noise_e=6.0, gain_e_per_adu=1.5, bias_adu=80.0, bit_depth=16, full_well_e=1e6)
    h, w = 128, 256
    x = np.arange(w) / (w - 1) - 0.5
    means, variances, ns = [], [], []
    for level_e in (50.0, 400.0, 1500.0):
        lam = np.broadcast_to(level_e * (1 + 0.3 * x)[None, :], (h, w))
        img = sample_adu(lam, sensor, rng).astype(float)
        t = tile_statistics(img, np.zeros((h, w), bool), tile_px=16)
        means.append(t.mean_adu), variances.append(t.var_adu2), ns.append(t.n)
        # the plane's slope: 0.3 of the level above the bias (in ADU), over the width
        plane = fit_plane(t, w, h)
        assert abs(plane.slope_x_adu - 0.3 * level_e / 1.5) <= 3 * plane.sigma[1] + 0.5
    pt = photon_transfer(np.concatenate(means), np.concatenate(variances), np.concatenate(ns))
    g, r, b = sensor.gain_e_per_adu, sensor.read_noise_e, sensor.bias_adu
    assert abs(1 / pt.slope_adu - g) <= 3 * pt.sigma_slope / pt.slope_adu**2
    # the intercept r²/g² - bias/g (+ 1/12 ADU² of the ADC's rounding)
    assert abs(pt.intercept_adu2 - (r**2 / g**2 - b / g + 1 / 12)) <= 3 * pt.sigma_intercept


def test_star_mask_covers_disks():
    m = star_mask((20, 30), [5.0, 29.4], [5.0, 19.6], 2.0)
    assert m[5, 5] and m[5, 7] and not m[5, 8] and m[19, 29] and not m[10, 15]
    # a full disk of radius 2 (13 pixels); the second centre rounds to row 20, off the imager: 3 pixels of its disk
    assert m.sum() == 13 + 3


@pytest.mark.parametrize("sigma, ell, angle", [(0.7, 0.0, 0.0), (1.2, 0.25, 60.0)])
def test_elliptical_psf_fit_recovers_the_renderer_psf(sigma, ell, angle):
    rng = np.random.default_rng(2)
    w, h, n = 400, 300, 150
    x, y = rng.uniform(12, w - 12, n), rng.uniform(12, h - 12, n)
    fs, vs = psf_stamps(x, y, np.full(n, 3.0e4), sigma, w, h, ellipticity=ell, angle_deg=angle)
    idx, val = accumulate(fs, vs)
    lam = np.full(h * w, 50.0)
    lam[idx] += val
    img = rng.poisson(lam).reshape(h, w).astype(float)
    fits = fit_elliptical(img, x + rng.normal(0, 0.2, n), y + rng.normal(0, 0.2, n), sigma)
    assert fits.ok.mean() > 0.9
    assert np.median(np.abs(fits.flux_adu[fits.ok] / 3.0e4 - 1)) < 0.01
    s = summarise_psf(fits, w, h)
    assert abs(s.sigma_px - sigma) <= 3 * s.sigma_sigma_px + 0.005 * sigma
    assert abs(s.ellipticity - ell) <= 3 * s.sigma_ellipticity + 0.005
    if ell:
        assert abs(s.angle_deg - angle) <= 3 * s.sigma_angle_deg + 0.5
    assert abs(s.radial_fraction) <= 3 * s.sigma_radial_fraction


def test_field_radius_is_one_at_the_corner():
    assert field_radius([-0.5], [-0.5], 100, 50)[0] == pytest.approx(1.0)
    assert field_radius([49.5], [24.5], 100, 50)[0] == 0.0


def test_photometry_recovers_zero_point_colour_and_vignetting():
    rng = np.random.default_rng(9)
    n = 400
    hp, bv, rho = rng.uniform(3, 8, n), rng.uniform(-0.2, 1.6, n), np.sqrt(rng.uniform(0, 1, n))
    zp, c, v2, v4 = 5.0e5, -0.12, -0.3, 0.1
    rate = zp * 10 ** (-0.4 * (hp + c * bv)) * (1 + v2 * rho**2 + v4 * rho**4)
    rate *= 10 ** (-0.4 * rng.normal(0, 0.03, n))
    rate[:10] *= 5  # blends: outliers
    fit = fit_photometry(rate, hp, bv, rho)
    assert set(fit.names) == {"z", "c", "v2", "v4"}
    assert abs(fit.zero_point_e_per_s - zp) <= 3 * fit.sigma_zero_point_e_per_s
    for got, truth, k in ((fit.colour_term, c, "c"), (fit.v2, v2, "v2"), (fit.v4, v4, "v4")):
        assert abs(got - truth) <= 3 * fit.sigma[k], k
    # no colours: no colour term fitted
    assert "c" not in fit_photometry(rate, hp, None, rho).names
    with pytest.raises(ValueError, match="need at least 3"):
        fit_photometry([1.0, -1.0], [5.0, 6.0])


def test_hot_pixels_need_most_frames_and_stars_are_not_hot():
    rng = np.random.default_rng(4)
    h, w = 64, 96
    hot = [(10, 20), (50, 40), (90, 60)]
    cands = []
    for k in range(5):
        img = rng.normal(100, 3, (h, w))
        for x, y in hot:
            img[y, x] += 200
        if k < 3:  # a transient (cosmic ray) at one place in 3 of 5 frames: below 80 %
            img[30, 30] += 300
        sx, sy = rng.uniform(5, w - 5), rng.uniform(5, h - 5)  # a star: light over its neighbours
        fs, vs = psf_stamps([sx], [sy], [5000.0], 0.8, w, h)
        idx, val = accumulate(fs, vs)
        img.reshape(-1)[idx] += val
        cands.append(candidates(img, 3.0))
    m = hot_pixel_map(cands, w)
    assert set(zip(m.x_px.tolist(), m.y_px.tolist())) == set(hot)
    assert np.allclose(m.excess, 200, atol=15)


def test_exposure_from_names():
    assert exposure_from_name("polar_05sec") == 5.0
    assert exposure_from_name("science_cam_0.1s_gain40") == 0.1
    assert exposure_from_name("sagittarius2_10sec_gain700") == 10.0
    assert exposure_from_name("2019-07-29T204726_Alt40_Azi-135_Try1") is None
    assert exposure_from_name("img7") is None


def test_scene_text_carries_sigma_and_status():
    text = scene_text(
        {"sensor": {"gain_e_per_adu": Estimate(1.5, 0.01, "measured", "photon transfer")}, "empty": {}},
        header="fitted",
    )
    assert text.startswith("# fitted\n") and "gain_e_per_adu = 1.5  # ± 0.01, measured: photon transfer" in text
    assert "[empty]" not in text
    assert assumed(0.0, "why").comment() == "assumed: why"
    with pytest.raises(ValueError):
        Estimate(1.0, status="guessed")


def test_noise_correlation_is_one_for_white_noise_and_more_when_smoothed():
    from scipy.ndimage import uniform_filter

    from startrack.app.twin.noise import noise_correlation

    rng = np.random.default_rng(1)
    white = rng.normal(0, 3, (384, 512))
    free = np.zeros(white.shape, bool)
    assert abs(noise_correlation(white, free) - 1.0) < 0.05
    assert noise_correlation(uniform_filter(white, 2), free) > 1.5
    assert np.isnan(noise_correlation(white, np.ones(white.shape, bool)))


def test_fov_ladder_goes_outwards_and_focal_from_fov_round_trips():
    from startrack.app.twin.blind import focal_from_fov, fov_ladder
    from startrack.camera import Camera

    lad = fov_ladder(15.0, 1.25, (2.0, 70.0))
    assert lad[:3] == pytest.approx([15.0, 12.0, 18.75])
    assert min(lad) >= 2.0 and max(lad) <= 70.0 and len(lad) == len(set(lad))
    cam = Camera.pinhole(focal_from_fov(11.4, 1024), 1024, 768)
    assert cam.fov_deg()["horizontal"] == pytest.approx(11.4, abs=1e-3)
