"""startrack.centroid against independent truth.

Frames come from a small generator written here (pixel-integrated Gaussian via
erf, Poisson shot noise, Gaussian read noise, hot pixels, gradients), so the
accuracy tests do not depend on startrack.render; further tests run on
startrack.render frames and, when STARTRACK_REAL_DATA is set, on real frames.

SNR of a true star (the quantity the accuracy targets refer to), in electrons:
``F / sqrt(F + 4π(σ² + 1/12)·(background + read_noise²))`` — the SNR of the
optimal PSF-weighted flux measurement of a Gaussian PSF of σ px (σ² + 1/12:
pixel-sampled width), with the star's own shot noise.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.special import erf

from startrack.centroid import CentroidFlag, RejectReason, extract_centroids

# ---------------------------------------------------------------- independent generator


def _stamp(x, y, sigma, half):
    ix0, iy0 = int(np.floor(x + 0.5)) - half, int(np.floor(y + 0.5)) - half
    px = np.arange(ix0, ix0 + 2 * half + 1)
    py = np.arange(iy0, iy0 + 2 * half + 1)
    s2 = np.sqrt(2.0) * sigma
    ex = 0.5 * (erf((px + 0.5 - x) / s2) - erf((px - 0.5 - x) / s2))
    ey = 0.5 * (erf((py + 0.5 - y) / s2) - erf((py - 0.5 - y) / s2))
    return iy0, ix0, ey[:, None] * ex[None, :]


def synth_frame(
    rng,
    shape,
    xs,
    ys,
    flux_e,
    sigma_px=1.0,
    bg_e=100.0,
    read_e=5.0,
    gain=1.0,
    bias_adu=100.0,
    hot=None,
    gradient=0.0,
    full_scale=65535,
    full_well_e=None,
):
    """uint16 frame: pixel-integrated Gaussians + background (+ linear gradient), Poisson + read noise."""
    h, w = shape
    mu = np.full(shape, float(bg_e))
    if gradient:
        yy, xx = np.mgrid[0:h, 0:w]
        mu = mu * (1.0 + gradient * (xx / w + 0.5 * yy / h))
    half = int(np.ceil(6 * sigma_px)) + 1
    for x, y, f in zip(xs, ys, flux_e):
        iy0, ix0, st = _stamp(x, y, sigma_px, half)
        y0, x0 = max(iy0, 0), max(ix0, 0)
        y1, x1 = min(iy0 + st.shape[0], h), min(ix0 + st.shape[1], w)
        if y1 > y0 and x1 > x0:
            mu[y0:y1, x0:x1] += f * st[y0 - iy0 : y1 - iy0, x0 - ix0 : x1 - ix0]
    e = rng.poisson(mu).astype(float)
    if full_well_e is not None:
        e = np.minimum(e, full_well_e)
    e += rng.normal(0.0, read_e, shape)
    adu = e / gain + bias_adu
    if hot is not None:
        hy, hx, amp = hot
        adu[hy, hx] += amp
    return np.clip(np.round(adu), 0, full_scale).astype(np.uint16)


def true_snr(flux_e, sigma_px, bg_e, read_e):
    neff = 4.0 * np.pi * (sigma_px**2 + 1.0 / 12.0)
    return flux_e / np.sqrt(flux_e + neff * (bg_e + read_e**2))


def flux_for_snr(snr, sigma_px, bg_e, read_e):
    neff = 4.0 * np.pi * (sigma_px**2 + 1.0 / 12.0)
    a = np.asarray(snr, float) ** 2
    return 0.5 * (a + np.sqrt(a * a + 4.0 * a * neff * (bg_e + read_e**2)))


def grid_positions(rng, shape, spacing, margin=12):
    """Star positions on a jittered grid (isolated: at least ``spacing - 2`` px apart)."""
    h, w = shape
    gy, gx = np.mgrid[margin : h - margin : spacing, margin : w - margin : spacing]
    x = gx.ravel() + rng.uniform(-1.0, 1.0, gx.size)
    y = gy.ravel() + rng.uniform(-1.0, 1.0, gy.size)
    return x, y


def match(res, xs, ys, radius=1.5):
    """Nearest detection of each true star: (found (N,) bool, index into res (N,), error px (N,))."""
    if len(res) == 0:
        return np.zeros(len(xs), bool), np.zeros(len(xs), int), np.full(len(xs), np.inf)
    d, j = cKDTree(res.xy).query(np.column_stack([xs, ys]))
    return d < radius, j, d


BG_E, READ_E = 100.0, 5.0


def _field(seed, snr_lo, snr_hi, sigma=1.0, shape=(512, 512), spacing=24, **kw):
    rng = np.random.default_rng(seed)
    xs, ys = grid_positions(rng, shape, spacing)
    snr = rng.uniform(snr_lo, snr_hi, xs.size)
    f = flux_for_snr(snr, sigma, BG_E, READ_E)
    img = synth_frame(rng, shape, xs, ys, f, sigma, BG_E, READ_E, **kw)
    return img, xs, ys, f, snr


# ---------------------------------------------------------------- accuracy


@pytest.mark.parametrize("snr_lo, snr_hi, max_rms_px", [(50, 60, 0.05), (20, 25, 0.10)])
@pytest.mark.parametrize("refine", ["none", "gaussian"])
def test_centroid_rms_error_at_snr(snr_lo, snr_hi, max_rms_px, refine):
    img, xs, ys, f, snr = _field(11, snr_lo, snr_hi)
    res = extract_centroids(img, refine=refine, gain_e_per_adu=1.0)
    found, j, d = match(res, xs, ys)
    assert found.mean() == 1.0
    rms = float(np.sqrt(np.mean(d**2)))
    assert rms <= max_rms_px, f"rms {rms:.4f} px at SNR {snr_lo}-{snr_hi} ({refine})"
    # errors are not biased towards pixel centres or along one axis
    dx = res.x[j] - xs
    assert abs(dx.mean()) < 0.3 * max_rms_px
    # estimated PSF and SNR agree with the truth
    assert res.psf_sigma_px == pytest.approx(np.sqrt(1.0 + 1.0 / 12.0), rel=0.08)
    assert np.median(res.snr[j] / snr) == pytest.approx(1.0, abs=0.12)


@pytest.mark.parametrize("refine", ["none", "gaussian"])
def test_sigma_px_matches_the_scatter_of_centroids(refine):
    """(measured − true) / sigma_px has unit RMS in every SNR bin (x and y pooled), with the gain known."""
    for lo, hi in [(6, 10), (10, 20), (20, 50), (50, 100), (100, 300)]:
        z = []
        for seed in (31, 32):
            img, xs, ys, *_ = _field(seed, lo, hi)
            res = extract_centroids(img, refine=refine, gain_e_per_adu=1.0)
            found, j, _ = match(res, xs, ys)
            assert found.mean() > (0.75 if lo < 10 else 0.97)
            assert res.sigma_px.shape == res.x.shape and np.all(res.sigma_px > 0)
            jj = j[found]
            z += [(res.x[jj] - xs[found]) / res.sigma_px[jj], (res.y[jj] - ys[found]) / res.sigma_px[jj]]
        rms = float(np.sqrt(np.mean(np.concatenate(z) ** 2)))
        assert 0.8 <= rms <= 1.25, f"RMS of normalised errors {rms:.2f} at SNR {lo}-{hi} ({refine})"


def test_sigma_px_without_gain_measures_the_gain():
    """Without the gain, the stars' own pixels measure it: sigma_px is close to that with the gain given."""
    img, xs, ys, *_ = _field(33, 30, 300, shape=(256, 256))
    with_gain = extract_centroids(img, gain_e_per_adu=1.0)
    no_gain = extract_centroids(img)
    assert np.allclose(with_gain.x, no_gain.x) and len(with_gain) > 20
    ratio = no_gain.sigma_px / with_gain.sigma_px
    assert np.median(ratio) == pytest.approx(1.0, abs=0.12)
    assert np.all((ratio > 0.75) & (ratio < 1.33))
    # and it falls with the SNR as psf / SNR does
    order = np.argsort(no_gain.snr)
    assert np.corrcoef(np.log(no_gain.snr[order]), np.log(no_gain.sigma_px[order]))[0, 1] < -0.95


def test_error_decreases_with_snr():
    rms = []
    for lo, hi in [(15, 20), (40, 50), (150, 200)]:
        img, xs, ys, *_ = _field(5, lo, hi)
        found, j, d = match(extract_centroids(img), xs, ys)
        rms.append(np.sqrt(np.mean(d[found] ** 2)))
    assert rms[0] > rms[1] > rms[2]
    assert rms[2] < 0.02


@pytest.mark.parametrize("filter_px", [1, 5])
def test_other_detection_filters(filter_px):
    img, xs, ys, *_ = _field(3, 40, 60, shape=(200, 200), spacing=30)
    res = extract_centroids(img, filter_px=filter_px)
    found, j, d = match(res, xs, ys)
    assert found.all() and len(res) == xs.size
    assert np.sqrt(np.mean(d**2)) < 0.08


@pytest.mark.parametrize(
    "kw, max_rms_px",
    [
        (dict(window_radius_px=12, refine="gaussian"), 0.08),
        (dict(window_radius_px=2), 0.1),
        (dict(cell_px=4), 0.08),
        (dict(cell_px=5000), 0.08),
        (dict(psf_sigma_px=0.3), 0.35),
    ],
)  # a PSF 3x too narrow: degraded
def test_option_extremes_still_work(kw, max_rms_px):
    img, xs, ys, *_ = _field(3, 40, 60, shape=(200, 200), spacing=30)
    found, j, d = match(extract_centroids(img, **kw), xs, ys)
    assert found.mean() >= 0.95
    assert np.sqrt(np.mean(d[found] ** 2)) < max_rms_px


def test_wider_psf_is_measured():
    img, xs, ys, *_ = _field(7, 60, 80, sigma=2.0, spacing=32)
    res = extract_centroids(img)
    found, j, d = match(res, xs, ys)
    assert found.mean() == 1.0
    assert res.psf_sigma_px == pytest.approx(np.sqrt(4.0 + 1.0 / 12.0), rel=0.08)
    assert np.sqrt(np.mean(d**2)) < 0.08


# ---------------------------------------------------------------- recall, false detections, hot pixels


def test_recall_at_snr_10_and_no_false_stars():
    img, xs, ys, f, snr = _field(3, 10, 12, shape=(640, 640), spacing=20)
    res = extract_centroids(img)
    found, j, d = match(res, xs, ys)
    assert found.mean() >= 0.99, f"recall {found.mean():.3f} of {xs.size} stars at SNR 10-12"
    # detections that are no star: noise peaks only, a handful at most
    dd, _ = cKDTree(np.column_stack([xs, ys])).query(res.xy)
    assert np.sum(dd > 2.0) <= 2


def test_pure_noise_gives_almost_nothing():
    rng = np.random.default_rng(0)
    img = synth_frame(rng, (1024, 1024), [], [], [], bg_e=BG_E, read_e=READ_E)
    assert len(extract_centroids(img)) <= 2


def test_hot_pixels_rejected():
    rng = np.random.default_rng(21)
    shape = (512, 512)
    xs, ys = grid_positions(rng, shape, 32)
    f = flux_for_snr(rng.uniform(15, 300, xs.size), 1.0, BG_E, READ_E)
    # hot pixels away from stars, from just detectable (~15 sigma) to saturated
    n_hot = 400
    cand = np.column_stack([rng.integers(3, 509, 4 * n_hot), rng.integers(3, 509, 4 * n_hot)])
    dist, _ = cKDTree(np.column_stack([xs, ys])).query(cand[:, ::-1])
    cand = cand[dist > 6][:n_hot]
    amp = np.exp(rng.uniform(np.log(200.0), np.log(70000.0), len(cand)))
    img = synth_frame(rng, shape, xs, ys, f, hot=(cand[:, 0], cand[:, 1], amp))
    res = extract_centroids(img)
    found, j, d = match(res, xs, ys)
    assert found.mean() >= 0.99
    dh, _ = cKDTree(res.xy).query(np.column_stack([cand[:, 1], cand[:, 0]]))
    reported = np.mean(dh < 1.5)
    assert reported <= 0.01, f"{reported:.3%} of hot pixels reported as stars"
    assert np.count_nonzero(res.rejected_reason == RejectReason.HOT_PIXEL) >= 0.9 * len(cand)


def test_cosmic_ray_track_rejected():
    rng = np.random.default_rng(4)
    img = synth_frame(rng, (128, 128), [40.3], [60.7], [20000.0]).astype(float)
    # a thin diagonal track and a 2-pixel hit, much sharper than the PSF
    for k in range(12):
        img[20 + k, 80 + k] += 3000.0
    img[100, 30] += 2500.0
    img[100, 31] += 2500.0
    res = extract_centroids(img)
    assert len(res) == 1
    assert np.hypot(res.x[0] - 40.3, res.y[0] - 60.7) < 0.1
    assert res.rejected_x.size >= 2


# ---------------------------------------------------------------- saturation, blends, edges, gradients


@pytest.mark.parametrize("x, y", [(50.0, 60.0), (50.37, 60.81)])
def test_saturated_star_one_centroid(x, y):
    rng = np.random.default_rng(8)
    # a 12-bit sensor in a 16-bit file, star ~60x full scale at the peak; full well clips it
    img = synth_frame(
        rng,
        (128, 128),
        [x, 20.2],
        [y, 100.6],
        [4.0e6, 8000.0],
        sigma_px=1.2,
        gain=5.0,
        full_scale=4095,
        full_well_e=20000.0,
    )
    res = extract_centroids(img)
    near = np.hypot(res.x - x, res.y - y) < 8
    assert near.sum() == 1, f"{near.sum()} centroids for one saturated star"
    i = int(np.nonzero(near)[0][0])
    assert res.has_flag(CentroidFlag.SATURATED)[i]
    assert res.saturation_adu == 4095
    assert np.hypot(res.x[i] - x, res.y[i] - y) <= 0.3
    assert i == 0  # the brightest comes first
    assert np.hypot(res.x[1] - 20.2, res.y[1] - 100.6) < 0.2 and not res.has_flag(CentroidFlag.SATURATED)[1]


def test_all_saturated_and_constant_images_give_no_stars():
    assert len(extract_centroids(np.full((64, 64), 65535, np.uint16))) == 0
    assert len(extract_centroids(np.full((64, 64), 1000.0))) == 0
    assert len(extract_centroids(np.zeros((300, 200), np.uint8))) == 0


def test_blended_pair_flagged_merged():
    rng = np.random.default_rng(9)
    xs, ys = [40.0, 43.2, 90.0], [50.0, 50.5, 90.0]
    img = synth_frame(rng, (128, 128), xs, ys, [30000.0, 20000.0, 30000.0])
    res = extract_centroids(img)
    assert len(res) == 3
    found, j, d = match(res, xs, ys, radius=0.6)
    assert found.all()
    merged = res.has_flag(CentroidFlag.MERGED)
    assert merged[j[0]] and merged[j[1]] and not merged[j[2]]


def test_smeared_star_flagged_elongated():
    rng = np.random.default_rng(10)
    xs = np.linspace(30, 37, 15)
    img = synth_frame(rng, (80, 80), list(xs) + [60.0], [40.0] * 15 + [20.0], [3000.0] * 15 + [40000.0])
    res = extract_centroids(img, psf_sigma_px=1.04)
    i = int(np.argmin(np.hypot(res.x - 33.5, res.y - 40.0)))
    assert np.hypot(res.x[i] - 33.5, res.y[i] - 40.0) < 0.5
    assert res.has_flag(CentroidFlag.ELONGATED)[i]
    k = int(np.argmin(np.hypot(res.x - 60.0, res.y - 20.0)))
    assert not res.has_flag(CentroidFlag.ELONGATED)[k]


def test_edge_star_flagged_and_located():
    rng = np.random.default_rng(12)
    img = synth_frame(rng, (100, 100), [1.3, 50.0], [50.2, 50.0], [40000.0, 40000.0])
    res = extract_centroids(img)
    found, j, d = match(res, [1.3, 50.0], [50.2, 50.0], radius=0.5)
    assert found.all()
    assert res.has_flag(CentroidFlag.EDGE)[j[0]] and not res.has_flag(CentroidFlag.EDGE)[j[1]]


def test_gradient_and_stray_light():
    rng = np.random.default_rng(13)
    shape = (512, 512)
    xs, ys = grid_positions(rng, shape, 32)
    snr = rng.uniform(20, 40, xs.size)
    f = flux_for_snr(snr, 1.0, BG_E * 4, READ_E)
    # background rises 4x across the frame, plus a broad stray-light glow
    img = synth_frame(rng, shape, xs, ys, f, bg_e=BG_E, gradient=6.0).astype(float)
    yy, xx = np.mgrid[0:512, 0:512]
    img += 400.0 * np.exp(-((xx - 380.0) ** 2 + (yy - 150.0) ** 2) / (2 * 90.0**2))
    res = extract_centroids(img)
    found, j, d = match(res, xs, ys)
    assert found.mean() >= 0.99
    dd, _ = cKDTree(np.column_stack([xs, ys])).query(res.xy)
    assert np.sum(dd > 2.0) <= 2
    bg = res.background.upsample()
    true_bg = (
        100.0
        + BG_E * (1.0 + 6.0 * (xx / 512 + 0.5 * yy / 512))
        + 400.0 * np.exp(-((xx - 380.0) ** 2 + (yy - 150.0) ** 2) / (2 * 90.0**2))
    )
    assert np.median(np.abs(bg - true_bg)) < 10.0  # ADU, against a 100..1000 ADU background


# ---------------------------------------------------------------- conventions, ordering, options


def test_pixel_convention_x_is_column():
    img = np.zeros((40, 60))
    img[10, 50] = 100.0  # row 10, column 50 and its neighbours: a symmetric blob at (x=50, y=10)
    img[9:12, 49:52] += 50.0
    img[10, 49:52] += 30.0
    img[9:12, 50] += 30.0
    res = extract_centroids(img, psf_sigma_px=1.0)
    assert len(res) == 1
    assert (res.x[0], res.y[0]) == pytest.approx((50.0, 10.0), abs=1e-6)


def test_sorted_brightest_first_and_max_stars():
    img, xs, ys, f, snr = _field(14, 15, 500)
    res = extract_centroids(img)
    assert np.all(np.diff(res.flux) <= 0)
    top = extract_centroids(img, max_stars=10)
    assert len(top) == 10
    np.testing.assert_allclose(top.xy, res.xy[:10])
    found, j, _ = match(res, xs, ys)
    assert np.corrcoef(np.log(res.flux[j[found]]), np.log(f[found]))[0, 1] > 0.99


def test_float_rgb_and_integer_inputs_agree():
    img, xs, ys, *_ = _field(15, 40, 100, shape=(200, 200), spacing=30)
    a = extract_centroids(img)
    b = extract_centroids(img.astype(np.float64))
    c = extract_centroids(np.repeat(img[:, :, None], 3, axis=2))
    np.testing.assert_allclose(a.xy, b.xy, atol=1e-4)
    np.testing.assert_allclose(a.xy, c.xy, atol=1e-4)
    np.testing.assert_allclose(a.flux, b.flux, rtol=1e-4)


def test_nan_pixels_are_ignored():
    img, xs, ys, *_ = _field(16, 40, 100, shape=(200, 200), spacing=30)
    f = img.astype(np.float32)
    f[5:20, 100:180] = np.nan
    f[150, 3] = np.inf
    res = extract_centroids(f)
    found, j, d = match(res, xs, ys)
    assert found.mean() >= 0.9
    assert np.all(np.isfinite(res.xy))
    assert len(extract_centroids(np.full((50, 50), np.nan))) == 0
    g = img.astype(np.float32)
    g[150, 3] = -np.inf  # only the minimum shows it (the row maxima stay finite)
    res = extract_centroids(g)
    assert np.all(np.isfinite(res.xy)) and match(res, xs, ys)[0].mean() >= 0.9


@pytest.mark.parametrize("n_at_max, expected", [(1, None), (2, None), (3, 2000.0)])
def test_auto_saturation_of_float_integer_data_is_a_plateau_at_the_maximum(n_at_max, expected):
    from startrack.centroid.extract import _auto_saturation, _count_max

    rng = np.random.default_rng(3)
    img = rng.integers(90, 110, (64, 80)).astype(np.float32)
    pos = rng.choice(img.size, n_at_max, replace=False)
    img.flat[pos] = 2000.0  # not an n-bit full scale: the plateau decides
    assert _count_max(img, np.float32(2000.0), img.max(axis=0)) == n_at_max == np.count_nonzero(img == 2000.0)
    assert _auto_saturation(img, img.dtype, True) == expected


@pytest.mark.parametrize("shape", [(1, 1), (2, 3), (3, 3), (5, 5), (7, 400), (400, 7)])
def test_tiny_images_do_not_crash(shape):
    rng = np.random.default_rng(1)
    img = rng.normal(100, 3, shape)
    img.flat[img.size // 2] += 500.0
    res = extract_centroids(img)
    assert len(res) <= 1
    assert np.all((res.x >= -0.5) & (res.x <= shape[1] - 0.5))


def test_star_in_tiny_image_found():
    rng = np.random.default_rng(2)
    img = synth_frame(rng, (24, 20), [9.2], [13.7], [20000.0])
    res = extract_centroids(img)
    assert len(res) == 1 and np.hypot(res.x[0] - 9.2, res.y[0] - 13.7) < 0.15


@pytest.mark.parametrize(
    "bad", [np.zeros((0, 10)), np.zeros(10), np.zeros((4, 4, 4, 4)), np.array([["a", "b"], ["c", "d"]])]
)
def test_bad_images_raise_value_error(bad):
    with pytest.raises(ValueError):
        extract_centroids(bad)


@pytest.mark.parametrize(
    "kw",
    [
        dict(k_sigma=0),
        dict(refine="psf"),
        dict(filter_px=2),
        dict(min_area_px=0),
        dict(min_area_px=10, max_area_px=5),
        dict(max_stars=-1),
        dict(psf_sigma_px=0.0),
        dict(gain_e_per_adu=-1.0),
        dict(cell_px=1),
        dict(window_radius_px=1),
        dict(psf_sigma_px=0.1),
    ],
)
def test_bad_options_raise_value_error(kw):
    with pytest.raises(ValueError):
        extract_centroids(np.zeros((32, 32)), **kw)


def test_area_limits():
    rng = np.random.default_rng(17)
    img = synth_frame(rng, (128, 128), [30.0, 90.0], [30.0, 90.0], [2.0e4, 2.0e5], sigma_px=1.0)
    all_ = extract_centroids(img)
    assert len(all_) == 2
    big_area = int(all_.area_px.max())
    only_small = extract_centroids(img, max_area_px=big_area - 1)
    assert len(only_small) == 1 and np.hypot(only_small.x[0] - 30, only_small.y[0] - 30) < 0.2
    assert RejectReason.LARGE in only_small.rejected_reason


def test_result_helpers():
    img, *_ = _field(18, 40, 100, shape=(200, 200), spacing=30)
    res = extract_centroids(img)
    d = res.stars_as_dicts()
    assert len(d) == len(res) and set(d[0]) == {"x", "y", "flux", "snr", "sigma_px", "flags"}
    json.dumps(d)
    sub = res.subset(np.arange(3))
    assert len(sub) == 3 and sub.x[0] == res.x[0] and sub.sigma_px[0] == res.sigma_px[0]
    assert set(res.timings_ms) >= {"background", "detect", "measure", "total"}


# ---------------------------------------------------------------- startrack.render frames


def _render_frames(n_frames=3, **sections):
    render = pytest.importorskip("startrack.render.renderer")
    scene = _demo_scene()
    for name, values in sections.items():
        scene = scene.with_section(name, **values)
    r = render.Renderer(scene)
    return scene, r, [r.render_index(i) for i in range(n_frames)]


def _demo_scene():
    from startrack.scene import load_scene

    return load_scene("demo")


def _truth_snr_adu(scene, flux_e, bg_e):
    s = scene.sensor
    sigma = scene.optics.psf_sigma_px
    return true_snr(np.asarray(flux_e), sigma, bg_e, s.read_noise_e)


def test_render_frames_recall_accuracy_hot_pixels():
    scene, r, frames = _render_frames(
        3, motion={"angular_rate_deg_per_s": [0.0, 0.0, 0.0]}, false_stars={"max_count": 0}
    )
    s = scene.sensor
    bg_e = float(np.mean(r.background_e))
    errs, snrs, found_all, n_hot, n_hot_reported = [], [], [], 0, 0
    for fr in frames:
        res = extract_centroids(fr.image, gain_e_per_adu=s.gain_e_per_adu)
        stars = fr.truth["stars"]
        xy = np.array([[t["x"], t["y"]] for t in stars]).reshape(-1, 2)
        flux = np.array([t["flux_e"] for t in stars])
        snr = _truth_snr_adu(scene, flux, bg_e)
        # isolated (no other star within 6 px), inside the frame, not saturated
        tree = cKDTree(xy)
        crowd = np.array([len(tree.query_ball_point(p, 6.0)) for p in xy]) > 1
        peak_e = flux * 0.147 / scene.optics.psf_sigma_px**2
        inside = (xy[:, 0] > 3) & (xy[:, 0] < 1020) & (xy[:, 1] > 3) & (xy[:, 1] < 1020)
        ok = ~crowd & inside & (peak_e + bg_e < 0.8 * s.full_well_e)
        found, j, d = match(res, xy[:, 0], xy[:, 1])
        sel = ok & (snr >= 10)
        found_all.append(found[sel])
        errs.append(d[ok & found])
        snrs.append(snr[ok & found])
        hot = np.array([[h["x"], h["y"]] for h in fr.truth["hot_pixels"]]).reshape(-1, 2)
        if len(hot) and len(res):
            far = cKDTree(xy).query(hot)[0] > 4
            dh = cKDTree(res.xy).query(hot[far])[0]
            n_hot += int(far.sum())
            n_hot_reported += int(np.sum(dh < 1.5))
    found_all, errs, snrs = np.concatenate(found_all), np.concatenate(errs), np.concatenate(snrs)
    assert found_all.size >= 20
    assert found_all.mean() >= 0.99
    hi = snrs >= 50
    if hi.sum() >= 5:
        assert np.sqrt(np.mean(errs[hi] ** 2)) <= 0.05
    mid = (snrs >= 20) & (snrs < 50)
    if mid.sum() >= 5:
        assert np.sqrt(np.mean(errs[mid] ** 2)) <= 0.1
    if n_hot:
        assert n_hot_reported <= 0.01 * n_hot


# ---------------------------------------------------------------- CLI


def _write_png16(path, img):
    import cv2

    assert cv2.imwrite(str(path), img)


def test_cli_json_and_bad_file(tmp_path, capsys):
    from startrack.cli import main

    img, xs, ys, *_ = _field(19, 60, 200, shape=(160, 160), spacing=40)
    good = tmp_path / "frame.png"
    _write_png16(good, img)
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"not an image at all")
    missing = tmp_path / "missing.tiff"
    rc = main(["centroid", str(bad), str(good), str(missing), "--json"])
    out = capsys.readouterr()
    assert rc != 0
    assert "broken.png" in out.err and "missing.tiff" in out.err
    doc = json.loads(out.out)
    assert len(doc) == 1 and doc[0]["image"] == str(good)
    assert set(doc[0]) >= {"image", "stars", "background", "noise"}
    stars = doc[0]["stars"]
    found, _, d = match(extract_centroids(img), xs, ys)
    assert len(stars) == found.sum() == xs.size
    got = np.array([[s["x"], s["y"]] for s in stars])
    assert np.max(cKDTree(got).query(np.column_stack([xs, ys]))[0]) < 0.2
    assert all(set(s) == {"x", "y", "flux", "snr", "sigma_px", "flags"} for s in stars)
    assert all(0 < s["sigma_px"] < 0.2 for s in stars)


def test_cli_text_and_rrd(tmp_path, capsys):
    from startrack.cli import main

    img, *_ = _field(20, 60, 200, shape=(128, 128), spacing=40)
    good = tmp_path / "a.tiff"
    _write_png16(good, img)
    rrd = tmp_path / "c.rrd"
    rc = main(["centroid", str(good), "--rrd", str(rrd), "--max-stars", "2", "--refine", "gaussian"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "a.tiff: 2 stars" in out
    assert rrd.is_file() and rrd.stat().st_size > 1000


# ---------------------------------------------------------------- real frames (STARTRACK_REAL_DATA)


def _real_dir() -> Path:
    d = os.environ.get("STARTRACK_REAL_DATA")
    if not d:
        pytest.skip("STARTRACK_REAL_DATA is not set (path of ../shared/real)")
    p = Path(d)
    if not p.is_dir():
        pytest.skip(f"STARTRACK_REAL_DATA={d} is not a folder")
    return p


def _read_corr_xy(path: Path) -> np.ndarray:
    """field_x, field_y (0-based px) of an astrometry.net .corr FITS table (no astropy needed)."""
    b = path.read_bytes()
    off, hdr, ended = 2880, {}, False
    while not ended:
        block = b[off : off + 2880]
        off += 2880
        for i in range(36):
            card = block[i * 80 : (i + 1) * 80].decode("ascii")
            if card.startswith("END"):
                ended = True
                break
            if card[8:10] == "= ":
                hdr[card[:8].strip()] = card[10:].split("/")[0].strip().strip("'").strip()
    names = [hdr[f"TTYPE{k}"] for k in range(1, int(hdr["TFIELDS"]) + 1)]
    assert names[:2] == ["field_x", "field_y"] and hdr["TFORM1"].startswith("1D")
    n, row = int(hdr["NAXIS2"]), int(hdr["NAXIS1"])
    xy = [struct.unpack(">dd", b[off + r * row : off + r * row + 16]) for r in range(n)]
    return np.array(xy).reshape(-1, 2) - 1.0  # FITS pixels are 1-based


def test_real_openstartracker_frames_match_astrometry_net():
    from startrack.imageio import read_image

    root = _real_dir() / "openstartracker"
    pngs = sorted(root.glob("*/*.png"))
    if not pngs:
        pytest.skip(f"no PNG frames under {root}")
    for png in pngs:
        ref = _read_corr_xy(png.with_suffix(".corr"))
        res = extract_centroids(read_image(png))
        assert 5 <= len(res) <= 300, f"{png}: {len(res)} detections"
        d = cKDTree(res.xy).query(ref)[0]
        # most of astrometry.net's matched stars are found, within a pixel or two
        assert np.mean(d < 2.0) >= 0.5, f"{png}: {np.mean(d < 2.0):.2f} of {len(ref)} matched stars found"
        # the brightest detections are stars, not noise or hot pixels: most are astrometry.net's
        top = min(8, len(res))
        dtop = cKDTree(ref).query(res.xy[:top])[0]
        assert np.mean(dtop < 3.0) >= 0.5, f"{png}: top {top} detections: {np.round(dtop, 1)}"


def test_real_esa_tetra3_frames():
    from startrack.imageio import load_image

    tiffs = sorted((_real_dir() / "esa_tetra3").glob("*.tiff"))
    if not tiffs:
        pytest.skip("no esa_tetra3 frames")
    for t in tiffs:
        im = load_image(t)
        assert im.dtype == "uint16" and im.pixels.shape == (768, 1024)
        res = extract_centroids(im.pixels)
        assert 15 <= len(res) <= 400, f"{t.name}: {len(res)} stars"
        assert 0.5 <= res.psf_sigma_px <= 1.2
        assert np.all(res.snr[:10] > 30)
        # hot pixels exist in these frames and are rejected
        assert np.count_nonzero(res.rejected_reason == RejectReason.HOT_PIXEL) >= 1
        # the Gaussian fit agrees with the windowed centroid on the bright stars
        g = extract_centroids(im.pixels, refine="gaussian", max_stars=15)
        d = cKDTree(res.xy[:30]).query(g.xy)[0]
        assert np.median(d) < 0.15


def test_render_saturated_bright_stars_one_centroid():
    pytest.importorskip("startrack.render.renderer")
    from startrack.attitude import R_from_radec_roll
    from startrack.render.renderer import Renderer

    scene = _demo_scene().with_section("motion", angular_rate_deg_per_s=[0.0, 0.0, 0.0])
    r = Renderer(scene)
    for ra, dec in [(101.287, -16.716), (279.23, 38.78)]:  # Sirius, Vega near the boresight
        fr = r.render(R_from_radec_roll(ra + 0.3, dec + 0.2, 10.0), np.random.default_rng(0), n_spikes=0)
        res = extract_centroids(fr.image.astype(np.float32))  # as startrack.imageio.read_image returns it
        star = fr.truth["stars"][0]
        d = np.hypot(res.x - star["x"], res.y - star["y"])
        assert np.sum(d < 8.0) == 1
        i = int(np.argmin(d))
        assert d[i] <= 0.3 and res.has_flag(CentroidFlag.SATURATED)[i] and i == 0


# ---------------------------------------------------------------- background map alone


def test_estimate_background_follows_gradient_not_stars():
    from startrack.centroid import estimate_background

    rng = np.random.default_rng(30)
    h, w = 300, 400
    yy, xx = np.mgrid[0:h, 0:w]
    truth = 500.0 + 0.8 * xx - 0.5 * yy  # ADU
    img = truth + rng.normal(0.0, 7.0, (h, w))
    xs, ys = grid_positions(rng, (h, w), 25)
    img += synth_frame(rng, (h, w), xs, ys, np.full(xs.size, 3e4), bg_e=0.0, read_e=0.0, bias_adu=0.0)
    bgm = estimate_background(img, cell_px=50)
    assert bgm.level_adu.shape == (6, 8)
    full = bgm.upsample()
    assert np.percentile(np.abs(full - truth), 95) < 3.0  # including the extrapolated borders
    # the noise is the larger of two robust spreads (see robust_level_noise): a few % high, never low
    assert np.median(bgm.noise_adu) == pytest.approx(7.0, rel=0.1)
    assert np.all((bgm.noise_adu > 6.3) & (bgm.noise_adu < 8.8))
    np.testing.assert_allclose(
        bgm.sample(bgm.level_adu, [10.0, 390.0], [5.0, 290.0]), truth[[5, 290], [10, 390]], atol=3.0
    )


@pytest.mark.parametrize("n", [60, 900])  # a sparse and a crowded list (the sweep needs one lag, then many)
def test_drop_duplicates_keeps_the_brighter_of_close_pairs(n):
    from startrack.centroid.extract import _drop_duplicates

    rng = np.random.default_rng(n)
    x, y = rng.uniform(0, 3 * np.sqrt(n), n), rng.uniform(0, 3 * np.sqrt(n), n)
    order = rng.permutation(n)  # brightest first
    rank = np.argsort(order)
    fainter = set()
    for i in range(n):
        for j in range(i + 1, n):
            if (x[i] - x[j]) ** 2 + (y[i] - y[j]) ** 2 < 1.0:
                fainter.add(i if rank[i] > rank[j] else j)
    assert fainter  # the case is exercised
    np.testing.assert_array_equal(_drop_duplicates(x, y, order), order[~np.isin(order, list(fainter))])


def test_gaussian_fit_recovers_noiseless_parameters():
    from startrack.centroid.gaussfit import fit_gaussians, gaussian_model

    truth = np.array([[0.3, -0.4, 5000.0, 1.1, 7.0], [-1.2, 0.8, 800.0, 0.6, 0.0]])
    c = np.arange(-4, 5)

    def profile(x0, s):
        return 0.5 * (erf((c + 0.5 - x0) / (np.sqrt(2) * s)) - erf((c - 0.5 - x0) / (np.sqrt(2) * s)))

    win = np.stack([p[2] * np.outer(profile(p[1], p[3]), profile(p[0], p[3])) + p[4] for p in truth])
    model = gaussian_model(truth, 4)
    np.testing.assert_allclose(model, win, rtol=1e-9, atol=1e-9)  # same erf pixel integral as the generator
    p0 = np.array([[0.0, 0.0, 4000.0, 1.0, 0.0], [0.0, 0.0, 1000.0, 1.0, 0.0]])
    p, ok = fit_gaussians(win, np.ones_like(win), p0, n_iter=40)
    assert ok.all()
    np.testing.assert_allclose(p, truth, rtol=1e-4, atol=1e-4)
    # saturated pixels left out (weight 0) do not move the fit
    clipped = np.minimum(win, 0.5 * win.max(axis=(1, 2), keepdims=True))
    p2, ok2 = fit_gaussians(clipped, (clipped == win).astype(float), p0, n_iter=40)
    assert ok2.all()
    np.testing.assert_allclose(p2[:, :2], truth[:, :2], atol=1e-3)


@pytest.mark.parametrize("density", [0.02, 0.3, 0.6])
def test_sparse_labels_equal_opencv_connected_components(density):
    """label_pixels on a raster-ordered pixel list = OpenCV's 8-connected components (areas and boxes)."""
    cv2 = pytest.importorskip("cv2")
    from startrack.centroid.sparse import label_pixels

    rng = np.random.default_rng(int(density * 100))
    mask = (rng.random((97, 131)) < density).astype(np.uint8)
    mask[40:44, :] = 1  # a component spanning the whole width
    ys, xs = np.nonzero(mask)
    lab, area, left, top, width, height = label_pixels(ys.astype(np.int32), xs.astype(np.int32))
    n, ref, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_32S)
    assert area.size == n - 1
    # same partition: a one-to-one map between the two labellings
    pairs = np.unique(np.column_stack([lab, ref[ys, xs]]), axis=0)
    assert len(pairs) == n - 1 and len(np.unique(pairs[:, 0])) == len(np.unique(pairs[:, 1])) == n - 1
    st = stats[pairs[:, 1]]
    k = pairs[:, 0] - 1
    assert np.array_equal(area[k], st[:, cv2.CC_STAT_AREA]) and np.array_equal(left[k], st[:, cv2.CC_STAT_LEFT])
    assert np.array_equal(top[k], st[:, cv2.CC_STAT_TOP]) and np.array_equal(width[k], st[:, cv2.CC_STAT_WIDTH])
    assert np.array_equal(height[k], st[:, cv2.CC_STAT_HEIGHT])


@pytest.mark.jit  # the dense threshold map and its crossings: kernels the pipeline never calls (no build holds them)
@pytest.mark.parametrize("filter_px", [1, 3, 5])
def test_separable_threshold_equals_dense_map(filter_px):
    """The row-by-row threshold (never built as an image) finds the same crossings as the dense map."""
    from startrack.centroid.extract import _background
    from startrack.centroid.smooth import box_sums
    from startrack.centroid.sparse import box_threshold_crossings_rows, threshold_crossings, threshold_crossings_rows
    from startrack.centroid.threshold import threshold_map, threshold_rows

    img, *_ = _field(41, 5, 50, shape=(300, 410), gradient=0.5)
    _, bg, noise_f = _background(img, filter_px, 64, 1 / np.sqrt(12))
    box = box_sums(img, filter_px)
    dense = threshold_map(bg, noise_f, 5.0, filter_px)
    t = threshold_rows(bg, noise_f, 5.0, filter_px)
    sums, div = box.sum_adu, box.divisor
    ys, xs = threshold_crossings_rows(sums, t.rows, t.i0, t.i1, t.b0, t.b1, t.row_add, t.col_add, t.corner, div)
    filt = box.mean()
    y2, x2 = np.nonzero(filt > dense)
    assert ys.size > 100 and np.array_equal(ys, y2) and np.array_equal(xs, x2)
    assert np.array_equal(threshold_crossings(sums, dense, div)[0], y2)
    assert np.array_equal(threshold_crossings(filt, dense)[0], y2)  # the means themselves, divisor 1
    if filter_px > 1:  # the box means inside the kernel: the same crossings (integer pixels: exact sums)
        yb, xb = box_threshold_crossings_rows(
            img.astype(np.float32), filter_px, t.rows, t.i0, t.i1, t.b0, t.b1, t.row_add, t.col_add, t.corner
        )
        assert np.array_equal(yb, y2) and np.array_equal(xb, x2)


@pytest.mark.parametrize("filter_px", [3, 5])
def test_box_sums_give_the_box_filter_means(filter_px):
    """Box sums / divisor: OpenCV's box filter exactly for integer pixels (float32 or uint16), within an ulp else."""
    import cv2

    from startrack.centroid.smooth import box_sums

    rng = np.random.default_rng(filter_px)
    ints = rng.integers(0, 4096, (37, 53)).astype(np.float32)
    for img in (ints, ints.astype(np.uint16)):
        ref = cv2.boxFilter(img, cv2.CV_32F, (filter_px, filter_px), normalize=True, borderType=cv2.BORDER_REFLECT)
        box = box_sums(img, filter_px)
        assert np.array_equal(box.mean(), ref)
        ys, xs = np.nonzero(rng.random(img.shape) < 0.1)
        assert np.array_equal(box.at(ys, xs), ref[ys, xs])
    frac = rng.normal(100.0, 5.0, (37, 53)).astype(np.float32)
    ref = cv2.boxFilter(frac, cv2.CV_32F, (filter_px, filter_px), normalize=True, borderType=cv2.BORDER_REFLECT)
    np.testing.assert_allclose(box_sums(frac, filter_px).mean(), ref, rtol=3e-7)
    assert box_sums(frac, 1).mean() is frac  # no smoothing: the image itself


@pytest.mark.jit  # the box-mean kernels called alone, on index arrays of their own
@pytest.mark.parametrize("filter_px", [3, 5])
def test_box_means_in_kernels_equal_the_box_filter(filter_px):
    """The box means computed in the kernels (sub-sample grid, rectangles, at and beyond the borders) are
    OpenCV's box filter's for integer pixels, and within an ulp of them otherwise."""
    import cv2

    from startrack.centroid.smooth import box_means_grid, box_means_in_boxes

    rng = np.random.default_rng(10 + filter_px)
    ints = rng.integers(0, 4096, (41, 57)).astype(np.float32)
    frac = rng.normal(100.0, 5.0, (41, 57)).astype(np.float32)
    iy, ix = np.array([0, 1, 7, 39, 40]), np.array([0, 2, 30, 55, 56])
    x_lo, y_lo, x_hi, y_hi = (
        np.array([-2, 20, 50]),
        np.array([-2, 10, 35]),
        np.array([5, 30, 60]),
        np.array([4, 15, 45]),
    )
    # uint8/uint16: OpenCV's own normalisation (float32 sum times the float32 reciprocal), equal but in the
    # columns its vector loop leaves to a scalar tail (rounded from float64 there): within an ulp
    u16, u8 = ints.astype(np.uint16), (ints // 16).astype(np.uint8)
    cases = ((ints, True, True), (u16, False, True), (u8, False, True), (frac, False, True), (frac, False, False))
    for img, exact, f32 in cases:
        ref = cv2.boxFilter(img, cv2.CV_32F, (filter_px, filter_px), normalize=True, borderType=cv2.BORDER_REFLECT)
        close = np.testing.assert_array_equal if exact else lambda a, b: np.testing.assert_allclose(a, b, rtol=3e-7)
        close(box_means_grid(img, filter_px, iy, ix, f32), ref[np.ix_(iy, ix)])
        box = box_means_in_boxes(img, filter_px, x_lo, y_lo, x_hi, y_hi, f32)
        for k in range(3):
            ys, xs = slice(max(y_lo[k], 0), y_hi[k]), slice(max(x_lo[k], 0), min(x_hi[k], 57))
            close(box.sum_adu[ys, xs], ref[ys, xs])


def test_compiled_background_paths_equal_their_numpy_references():
    """The residual cells and the map's point samples computed in compiled passes are bit for bit the numpy
    arithmetic they replace (background level interpolated on the sub-sample grid, bilinear samples)."""
    from startrack.centroid import background as bgm

    rng = np.random.default_rng(7)
    h, w = 300, 420
    ye, xe = bgm.cell_edges(h, 64), bgm.cell_edges(w, 64)
    key = (tuple(int(e) for e in ye), tuple(int(e) for e in xe), 16)
    iy, ix, m = bgm.sample_grid(ye, xe, 16)
    nc = (ye.size - 1, xe.size - 1)
    level = rng.normal(100.0, 7.0, nc).astype(np.float32)
    samples = rng.normal(100.0, 9.0, (iy.size, ix.size)).astype(np.float32)
    ref = bgm.to_cells(samples - bgm._grid_at_weights(level, bgm._level_weights(*key)), nc, m)
    out = np.empty_like(ref)
    bgm._residual_cells(samples, level, *bgm._kernel_level_weights(*key), m[0], m[1], out)
    np.testing.assert_array_equal(out, ref)
    bg = bgm.BackgroundMap(level_adu=level, noise_adu=level, y_edges_px=ye, x_edges_px=xe, shape=(h, w))
    x, y = rng.uniform(-3, w + 3, 500), rng.uniform(-3, h + 3, 500)
    g = level.astype(float)
    j0, fx = bgm._interp_index(x, xe)
    i0, fy = bgm._interp_index(y, ye)
    j1, i1 = np.minimum(j0 + 1, nc[1] - 1), np.minimum(i0 + 1, nc[0] - 1)
    want = (1 - fy) * ((1 - fx) * g[i0, j0] + fx * g[i0, j1]) + fy * ((1 - fx) * g[i1, j0] + fx * g[i1, j1])
    np.testing.assert_array_equal(bg.sample(level, x, y), want)
    np.testing.assert_array_equal(bg.sample(level, x.reshape(20, 25), y.reshape(20, 25)), want.reshape(20, 25))


def test_median3_kernel_equals_the_partition_of_the_nine_neighbours():
    """The compiled 3x3 median of a cell grid (edges repeated) is numpy's 5th of the 9 neighbours, NaN included."""
    from startrack.centroid.background import _median3, _median3_index

    rng = np.random.default_rng(5)
    for shape in [(3, 3), (2, 5), (5, 2), (12, 16), (1, 7)]:
        for t in range(20):
            g = (rng.integers(0, 4, shape) if t % 2 else rng.normal(0, 1, shape)).astype(np.float32)
            if t == 3:
                g.flat[rng.integers(g.size)] = np.nan
            ref = np.partition(g.ravel()[_median3_index(shape)], 4, axis=0)[4].reshape(shape)
            assert np.array_equal(_median3(g), ref, equal_nan=True)


def test_integer_probe_and_column_maxima_equal_numpy():
    """The compiled integer probe and column maxima of a frame equal their numpy definitions."""
    from startrack.centroid.smooth import column_max, integer_on_grid

    rng = np.random.default_rng(6)
    img = rng.integers(0, 4000, (70, 90)).astype(np.float32)
    assert integer_on_grid(img, 3, 4)
    img[30, 40] += 0.5
    assert integer_on_grid(img, 3, 4) == bool(np.all(img[::3, ::4] == np.round(img[::3, ::4])))
    assert not integer_on_grid(img, 1, 1)
    cmax, finite = column_max(img)
    assert finite and np.array_equal(cmax, img.max(axis=0))
    for bad in (np.nan, np.inf, -np.inf):
        g = img.copy()
        g[5, 7] = bad
        assert not column_max(g)[1]
    for dtype in (np.uint8, np.uint16):  # the kernel images of integer frames
        ints = (img % 256).astype(dtype)
        cmax, finite = column_max(ints)
        assert finite and cmax.dtype == dtype and np.array_equal(cmax, ints.max(axis=0))


def test_deblend_candidates_by_label_then_height_equal_the_per_label_argsort():
    """One stable sort of the deblend candidates gives each label's own argsort by decreasing height, ties
    included (labels with equal heights keep theirs)."""
    from startrack.centroid.detect import _by_label_then_height

    rng = np.random.default_rng(8)
    for _ in range(200):
        n = int(rng.integers(2, 300))
        clab = rng.integers(1, int(rng.integers(2, 50)), n)
        ch = np.round(rng.normal(10, 5, n), int(rng.integers(0, 3)))  # rounded: ties
        ci = np.nonzero(rng.random(n) < 0.8)[0]
        ci = ci[np.argsort(clab[ci], kind="stable")]
        if ci.size == 0:
            continue
        groups = np.split(ci, np.nonzero(np.diff(clab[ci]))[0] + 1)
        ref = np.concatenate([g[np.argsort(-ch[g])] for g in groups])
        assert np.array_equal(_by_label_then_height(ci, clab, ch), ref)


def test_components_reaching_saturation_compare_as_numpy_does():
    """The compiled saturation test marks the components numpy's ``img >= sat_thr`` marks (float32 images
    compared in float32, integer images in float64), also for a threshold float32 cannot hold."""
    from startrack.centroid.detect import _components, _reach_saturation

    rng = np.random.default_rng(9)
    t = 254.9997450000001  # float32(t) = 254.99974..., below t
    for img in (
        rng.choice(np.array([0.0, np.float32(t)], np.float32), (40, 50), p=[0.7, 0.3]),
        rng.choice(np.array([0, 65534, 65535], np.uint16), (40, 50), p=[0.7, 0.2, 0.1]),
    ):
        thr = t if img.dtype == np.float32 else 65534.5
        ys, xs = np.nonzero(img > 0)
        comps = _components(ys.astype(np.int32), xs.astype(np.int32), 1, 10**6)
        ref = np.zeros(comps.n_labels - 1, bool)
        ref[comps.pixel_label[img[comps.pixel_y_px, comps.pixel_x_px] >= thr] - 1] = True
        assert np.array_equal(_reach_saturation(img, comps, thr), ref)
        assert ref.any()
