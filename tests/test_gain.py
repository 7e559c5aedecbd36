"""startrack.centroid.gain: the effective gain measured from the stars' own pixels.

Against truth (frames of the independent generator of ``test_centroid`` at known gains), against
an independent numpy implementation of the same estimator (least squares by ``np.linalg.solve``,
the χ²₁-median bisection by ``np.count_nonzero``), and the compiled pieces against numpy/math.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_centroid import flux_for_snr, grid_positions, synth_frame

from startrack.centroid import extract_centroids
from startrack.centroid.gain import (
    CHI2_1_MEDIAN,
    GAIN_RADIUS_PX,
    GAIN_STARS,
    _erf,
    _solve_in_place,
    estimate_gain_e_per_adu,
    star_cores,
)


def _frame(gain: float, seed: int = 3, shape=(256, 256), snr=(60.0, 400.0)):
    rng = np.random.default_rng(seed)
    xs, ys = grid_positions(rng, shape, 24)
    flux = flux_for_snr(rng.uniform(*snr, xs.size), 1.0, 100.0, 5.0)
    return synth_frame(rng, shape, xs, ys, flux, gain=gain)


def _inputs(img):
    c = extract_centroids(img)
    noise = c.background.sample(c.background.noise_adu, c.x, c.y)
    return img, c.x, c.y, noise, c.psf_sigma_px, (c.flags == 0) & (c.snr >= 20)


def _numpy_gain(image, x_px, y_px, noise_adu, psf_sigma_px, use):
    """The fits and the bisection in numpy, array by array, on the same cores (an independent implementation
    of the same definition, erf by the same Abramowitz & Stegun 7.1.26)."""

    def erf(x):
        t = 1.0 / (1.0 + 0.3275911 * np.abs(x))
        poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))))
        return np.sign(x) * (1.0 - poly * np.exp(-x * x))

    def profile(u, sig):
        a, b = (u + 0.5) / (np.sqrt(2) * sig), (u - 0.5) / (np.sqrt(2) * sig)
        return 0.5 * (erf(a) - erf(b)), -(np.exp(-a * a) - np.exp(-b * b)) / (np.sqrt(2 * np.pi) * sig)

    cores = star_cores(image, x_px, y_px, noise_adu, psf_sigma_px, use)
    if cores is None:
        return None
    d, ux, uy, noise, s = cores
    n = d.shape[0]
    (px, dpx), (py, dpy) = profile(ux, s), profile(uy, s)
    px1, py1 = profile(ux, 1.01 * s)[0], profile(uy, 1.01 * s)[0]
    outer = lambda a, b: (b[:, :, None] * a[:, None, :]).reshape(n, -1)  # noqa: E731 - rows y, columns x
    g = outer(px, py)
    design = np.stack([g, outer(dpx, py), outer(px, dpy), outer(px1, py1) - g, np.ones_like(g)], axis=2)
    coef = np.array([np.linalg.solve(a.T @ a, a.T @ y) for a, y in zip(design, d)])
    resid = d - np.einsum("nkp,np->nk", design, coef)
    model = np.maximum(g * coef[:, :1], 0.0)
    var0 = np.broadcast_to(noise[:, None] ** 2, model.shape)
    keep = model > np.sqrt(var0)
    if np.count_nonzero(keep) < 25:
        return None
    q, var0, m = resid[keep] ** 2 / (1 - 5 / design.shape[1]), var0[keep], model[keep]
    above = lambda a: np.count_nonzero(q / (var0 + a * m) > CHI2_1_MEDIAN) >= q.size - q.size // 2  # noqa: E731
    lo, hi = math.log(1e-6), math.log(1e3)
    if not above(math.exp(lo)):
        return None
    for _ in range(15):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if above(math.exp(mid)) else (lo, mid)
    return math.exp(-0.5 * (lo + hi))


@pytest.mark.parametrize("gain", [0.5, 2.0, 6.0])
def test_gain_recovered_on_frames_of_known_gain(gain):
    """The measured gain is the generator's within 15 % (e⁻/ADU from 0.5 to 6)."""
    got = estimate_gain_e_per_adu(*_inputs(_frame(gain)))
    assert got == pytest.approx(gain, rel=0.15)


@pytest.mark.parametrize("gain,seed", [(0.5, 1), (2.0, 2), (6.0, 4)])
def test_compiled_pass_matches_a_numpy_implementation(gain, seed):
    args = _inputs(_frame(gain, seed))
    ours, ref = estimate_gain_e_per_adu(*args), _numpy_gain(*args)
    assert ours is not None and ref is not None
    assert ours == pytest.approx(ref, rel=1e-9)


def test_too_few_stars_or_pixels_give_none():
    img, x, y, noise, psf, use = _inputs(_frame(2.0))
    few = np.zeros_like(use)
    few[np.flatnonzero(use)[:4]] = True
    assert estimate_gain_e_per_adu(img, x, y, noise, psf, few) is None  # 4 stars
    h, w = img.shape
    at_border = np.full(x.shape, 1.0)  # every core crosses the border: none take part
    assert estimate_gain_e_per_adu(img, at_border, at_border, noise, psf, use) is None
    assert estimate_gain_e_per_adu(img, x, y, noise * 1e6, psf, use) is None  # no pixel above the noise
    assert estimate_gain_e_per_adu(img, x[:0], y[:0], noise[:0], psf, use[:0]) is None


def test_erf_approximation_within_its_stated_error():
    xs = np.linspace(-4.0, 4.0, 801)
    ours = np.array([_erf(float(v)) for v in xs])
    assert np.max(np.abs(ours - np.array([math.erf(v) for v in xs]))) < 1.5e-7
    assert _erf(0.0) == 0.0 and all(_erf(-float(v)) == -_erf(float(v)) for v in xs)  # odd


def test_solve_in_place_matches_numpy_and_reports_singular():
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.normal(size=(5, 5))
        a[rng.integers(5)] *= 1e-3  # a badly scaled row: pivoting matters
        b = rng.normal(size=5)
        x = b.copy()
        assert _solve_in_place(a.copy(), x)
        np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=1e-9, atol=1e-12)
    singular = np.ones((5, 5))
    assert not _solve_in_place(singular, np.ones(5))


def test_star_cores_are_the_first_usable_stars_pixels():
    img, x, y, noise, psf, use = _inputs(_frame(2.0))
    stamps, ux, uy, nz, s = star_cores(img, x, y, noise, psf, use)
    first = np.flatnonzero(use)[:GAIN_STARS]
    r = GAIN_RADIUS_PX
    assert stamps.shape == (first.size, (2 * r + 1) ** 2)  # every core of this frame inside the image
    for k, i in enumerate(first[:5]):
        xi, yi = int(round(x[i])), int(round(y[i]))
        np.testing.assert_array_equal(stamps[k], img[yi - r : yi + r + 1, xi - r : xi + r + 1].ravel())
        np.testing.assert_allclose(ux[k], np.arange(xi - r, xi + r + 1) - x[i])
        np.testing.assert_allclose(uy[k], np.arange(yi - r, yi + r + 1) - y[i])
        assert nz[k] == noise[i]
    assert s == pytest.approx(np.sqrt(psf**2 - 1 / 12))
