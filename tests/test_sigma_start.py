"""The σ ladder's start from the stars' blobs (identify.sigma_start): trail lengths against rendered truth,
the ladder order, and the estimate never below the default."""

from __future__ import annotations

import inspect
import math

import numpy as np
import pytest

from startrack.centroid import extract_centroids
from startrack.centroid.result import CentroidFlag
from startrack.identify.sigma_start import (
    MIN_STARS,
    frame_sigma_arcsec,
    ladder_for_blobs,
    ladder_from,
    star_sigma_arcsec,
    trail_length_px,
)


def _pixel_gaussian_1d(edges, mu, s):
    """Integral of a unit Gaussian (mean ``mu``, σ ``s``) over the pixel intervals ``edges``."""
    erf = np.vectorize(math.erf)
    c = erf((edges - mu) / (s * math.sqrt(2.0)))
    return 0.5 * np.diff(c, axis=-1)


def _trail(shape, x0, y0, length_px, angle_rad, sigma_px, flux, n_steps=400):
    """A noise-free trail: ``flux`` spread evenly along a segment, each step a pixel-integrated Gaussian."""
    h, w = shape
    t = (np.arange(n_steps) + 0.5) / n_steps - 0.5
    xs = x0 + t * length_px * math.cos(angle_rad)
    ys = y0 + t * length_px * math.sin(angle_rad)
    ex, ey = np.arange(w + 1) - 0.5, np.arange(h + 1) - 0.5
    img = np.zeros(shape)
    for x, y in zip(xs, ys):
        img += np.outer(_pixel_gaussian_1d(ey, y, sigma_px), _pixel_gaussian_1d(ex, x, sigma_px))
    return img * (flux / n_steps)


def test_trail_length_inverts_the_line_profile_exactly():
    # flux / (peak 2πσ²) of a continuous line of length L blurred by σ, against its inversion
    s = 1.3
    L = np.array([0.0, 0.5, 2.0, 5.0, 12.0, 40.0, 150.0])
    u = L / s
    with np.errstate(invalid="ignore", divide="ignore"):
        g = np.where(u > 0, (u / np.sqrt(2 * np.pi)) / np.vectorize(math.erf)(u / (2 * np.sqrt(2))), 1.0)
    flux = 1000.0
    peak = flux / (g * 2 * np.pi * s * s)
    got = trail_length_px(np.full(L.size, flux), peak, s)
    np.testing.assert_allclose(got, L, rtol=2e-3, atol=0.05)


@pytest.mark.parametrize("length_px", [0.0, 6.0, 12.0, 20.0])
def test_trail_length_of_pixel_sampled_trails(length_px):
    # pixel sampling lowers the peak of a round star a little: within 2σ of zero; trails within 10 %
    s = 1.2
    img = _trail((48, 48), 23.3, 24.6, length_px, 0.7, s, 5000.0)
    got = float(trail_length_px([img.sum()], [img.max()], s)[0])
    if length_px == 0:
        assert 0 <= got < 2 * s
    else:
        assert got == pytest.approx(length_px, rel=0.1, abs=1.0)


def test_bad_inputs():
    with pytest.raises(ValueError):
        trail_length_px([1.0], [1.0], 0.0)
    got = trail_length_px([100.0, -1.0, np.nan, 100.0], [10.0, 5.0, 5.0, 0.0], 1.0)
    assert np.isfinite(got[0]) and np.all(np.isnan(got[1:]))
    with pytest.raises(ValueError):
        ladder_from((), 3.0)


def test_star_sigma_adds_the_trail_to_the_centroid_sigma():
    s, scale = 1.0, 10.0
    peak_round = 1000.0 / (2 * np.pi)
    # a round star: only the centroider's σ, √2 per axis → direction
    got = star_sigma_arcsec([1000.0], [peak_round], s, [0.3], scale)[0]
    assert got == pytest.approx(np.sqrt(2) * 0.3 * scale, rel=1e-6)
    # a long trail: L/√12 dominates
    L = trail_length_px([1000.0], [peak_round / 8.0], s)[0]
    got = star_sigma_arcsec([1000.0], [peak_round / 8.0], s, None, scale)[0]
    assert got == pytest.approx(L / np.sqrt(12) * scale, rel=1e-6)


def test_ladder_order():
    assert ladder_from((1.0, 5.0), 1.0) == (1.0, 5.0)
    assert ladder_from((1.0, 5.0), 4.9) == (1.0, 5.0)
    assert ladder_from((1.0, 5.0), 5.0) == (5.0, 1.0)
    assert ladder_from((1.0, 5.0), 80.0) == (5.0, 1.0)
    assert ladder_from((1.0, 3.0, 9.0), 4.0) == (3.0, 1.0, 9.0)
    assert ladder_from((2.0, 5.0), 1.0) == (2.0, 5.0)  # below every step: unchanged


def test_frame_sigma_never_below_the_default_and_ignores_unusable_stars():
    rng = np.random.default_rng(3)
    n = 30
    flux = rng.uniform(500, 5000, n)
    s = 1.1
    round_peak = flux / (2 * np.pi * s * s) * rng.uniform(1.0, 1.05, n)  # sampled peaks: q a little below 1
    assert frame_sigma_arcsec(20.0, 60.0, flux, round_peak, s, np.full(n, 0.01)) == 20.0
    trail_peak = round_peak / 6.0
    est = frame_sigma_arcsec(20.0, 60.0, flux, trail_peak, s)
    assert est > 5 * 20.0
    # saturated stars (peaks clipped, so they look trailed) are left out; too few usable: the default
    usable = np.zeros(n, bool)
    assert frame_sigma_arcsec(20.0, 60.0, flux, trail_peak, s, usable=usable) == 20.0
    usable[: MIN_STARS - 1] = True
    assert frame_sigma_arcsec(20.0, 60.0, flux, trail_peak, s, usable=usable) == 20.0
    usable[: MIN_STARS + 4] = True
    assert frame_sigma_arcsec(20.0, 60.0, flux, trail_peak, s, usable=usable) == pytest.approx(est, rel=0.3)
    # only the first max_stars count
    mixed = np.concatenate([round_peak[:10], trail_peak[10:]])
    assert frame_sigma_arcsec(20.0, 60.0, flux, mixed, s, max_stars=10) == 20.0


def _field(rng, trail_px):
    """A 256² frame of 16 stars (SNR ~15-80) on a grid with sky and read noise, each trailed by ``trail_px`` (px)."""
    shape = (256, 256)
    img = np.zeros(shape)
    stars = []
    for gy in range(4):
        for gx in range(4):
            x, y = 32 + 64 * gx + rng.uniform(-3, 3), 32 + 64 * gy + rng.uniform(-3, 3)
            f = rng.uniform(1500, 4000)
            stars.append((x, y))
            x0, y0 = int(x) - 24, int(y) - 24
            img[y0 : y0 + 48, x0 : x0 + 48] += _trail((48, 48), x - x0, y - y0, trail_px, 0.6, 1.2, f, n_steps=60)
    img = rng.poisson(img + 100.0) + rng.normal(0, 5.0, shape) + 100.0
    return img.astype(np.float32), np.array(stars)


def test_centroided_trails_start_the_ladder_widened_and_round_stars_do_not():
    # end to end on rendered truth: the centroider's flux and peak, with the PSF σ given (when every star
    # trails alike the centroider's own PSF estimate, a second moment, takes the trail in: module docstring)
    rng = np.random.default_rng(11)
    scale = 30.0
    default = 0.25 * scale
    for trail_px, want in [(0.0, (1.0, 5.0)), (12.0, (5.0, 1.0))]:
        img, _ = _field(rng, trail_px)
        c = extract_centroids(img, psf_sigma_px=1.2)
        assert len(c) >= 12
        # a windowed flux (trails longer than the window) and a noisy peak make L short, never long
        length = np.median(trail_length_px(c.flux, c.peak_adu, c.psf_sigma_px))
        assert (length < 2 * 1.2) if trail_px == 0 else (0.5 * trail_px < length < 1.1 * trail_px)
        usable = (c.flags & CentroidFlag.SATURATED) == 0
        got = ladder_for_blobs((1.0, 5.0), default, scale, c.flux, c.peak_adu, c.psf_sigma_px, c.sigma_px, usable)
        assert got == want, (trail_px, frame_sigma_arcsec(default, scale, c.flux, c.peak_adu, c.psf_sigma_px))


def _wired():
    from startrack.app.solver import Solver

    return "ladder" in inspect.signature(Solver._solve).parameters


@pytest.mark.skipif(not _wired(), reason="identify.sigma_start is not wired into Solver._solve yet")
def test_solver_tries_the_estimated_step_first_and_counts_every_step(monkeypatch):
    import startrack.identify.chain as chain
    from startrack.app.solver import Solver
    from startrack.camera import Camera
    from startrack.identify.result import Identification

    tried = []

    def fake_chain(v, **kw):  # fails every step, with 7 hypotheses each
        tried.append(kw["sigma_arcsec"])
        return Identification.failed("fake", v.shape[0], "fake", info={"hypotheses_total": 7})

    monkeypatch.setattr(chain, "identify_chain", fake_chain)
    rng = np.random.default_rng(5)
    cam = Camera.pinhole(2000.0, 256, 256)
    solver = Solver(cam)
    for trail_px, first in [(0.0, 1.0), (12.0, 5.0)]:
        img, _ = _field(rng, trail_px)
        c = extract_centroids(img, psf_sigma_px=1.2)
        tried.clear()
        res = solver.identify_centroids(c.x, c.y, c.flux, centroids=c, sigma_px=c.sigma_px)
        assert not res.ok
        assert np.allclose(np.array(tried) / solver.sigma_arcsec, [first, 6.0 - first])
        assert res.identification.info["hypotheses_total"] == 14  # both steps count


def test_compiled_estimate_equals_the_numpy_one():
    """ladder_for_blobs's compiled estimate (identify.sigma_start._frame_sigma_kernel) is frame_sigma_arcsec's,
    over random blobs with non-finite, non-positive, saturated and missing values."""
    from startrack.identify.sigma_start import _G_GRID, _U_GRID, _frame_sigma_kernel, frame_sigma_arcsec

    rng = np.random.default_rng(5)
    for trial in range(300):
        n = int(rng.integers(0, 60))
        psf = float(rng.uniform(0.6, 3.0))
        peak = rng.uniform(50, 5000, n)
        flux = peak * 2 * np.pi * psf**2 * rng.uniform(0.5, 30.0, n)
        flux[rng.random(n) < 0.05] = np.nan
        peak[rng.random(n) < 0.05] = 0.0
        sig = None if trial % 3 == 0 else rng.uniform(0.01, 0.5, n)
        usable = None if trial % 2 else rng.random(n) > 0.2
        want = frame_sigma_arcsec(10.0, 20.0, flux, peak, psf, sig, usable, 30)
        got = _frame_sigma_kernel(
            flux,
            peak,
            psf,
            np.zeros(0) if sig is None else sig,
            np.zeros(0, bool) if usable is None else usable,
            30,
            10.0,
            20.0,
            _G_GRID,
            _U_GRID,
        )
        assert got == want  # the same formulas and median: the same float


def test_ladder_for_blobs_bad_input():
    with pytest.raises(ValueError, match="one value per star"):
        ladder_for_blobs((1.0, 5.0), 10.0, 20.0, np.ones(5), np.ones(4), 1.5)
    with pytest.raises(ValueError, match="one value per star"):
        ladder_for_blobs((1.0, 5.0), 10.0, 20.0, np.ones(5), np.ones(5), 1.5, usable=np.ones(3, bool))
    with pytest.raises(ValueError, match="psf_sigma_px"):
        ladder_for_blobs((1.0, 5.0), 10.0, 20.0, np.ones(5), np.ones(5), 0.0)
