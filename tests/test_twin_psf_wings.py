"""The camera twin's fits of the PSF's wings and the faint end (issue 19): the stacked encircled-energy profile's
core + halo fit recovers a rendered halo and keeps none for one Gaussian; the faint-end fit recovers a knee and
slope from simulated forced photometry and keeps none for a linear response."""

import numpy as np
import pytest

from startrack.app.twin.halo_fit import encircled_profiles, fit_halo, model_profile
from startrack.render.psf import render_psf


def test_stacked_profile_fit_recovers_the_halo():
    rng = np.random.default_rng(0)
    h, sc, sh, R = 0.35, 0.9, 3.0, 12
    n = 30
    x = 20.0 + 33.0 * (np.arange(n) % 5) + rng.uniform(-0.5, 0.5, n)
    y = 20.0 + 33.0 * (np.arange(n) // 5) + rng.uniform(-0.5, 0.5, n)
    img = (1 - h) * render_psf(x, y, 5e4, sc, 200, 220) + h * render_psf(x, y, 5e4, sh, 200, 220)
    img = img + 10.0 + rng.normal(0, 1.0, img.shape)
    prof = encircled_profiles(img, x, y, R)
    ok = np.all(np.isfinite(prof), axis=1)
    assert ok.sum() >= 20
    fit = fit_halo(prof[ok])
    assert fit.kept
    assert fit.fraction == pytest.approx(h, abs=0.05)
    assert fit.sigma_halo_px == pytest.approx(sh, rel=0.1)
    assert fit.sigma_core_px == pytest.approx(sc, rel=0.15)
    # a single Gaussian's stack keeps no halo
    one = render_psf(x, y, 5e4, 1.3, 200, 220) + 10.0 + rng.normal(0, 1.0, img.shape)
    p1 = encircled_profiles(one, x, y, R)
    f1 = fit_halo(p1[np.all(np.isfinite(p1), axis=1)])
    assert f1.fraction == 0.0 or f1.fraction < 0.05
    assert np.allclose(model_profile(R, sc, h, sh)[-1], 1.0)


def test_faint_end_fit_recovers_knee_and_slope():
    from startrack.app.twin.faint_end import fit_faint_end

    rng = np.random.default_rng(1)
    F = 10 ** rng.uniform(1.5, 4.0, 3000)  # electrons
    knee, p = 300.0, 0.35
    twin = 0.2 * F  # a box share
    noise = 2.0
    real = 0.2 * F * (1 + knee / F) ** -p + rng.normal(0, noise, F.size)
    fit = fit_faint_end(F, real, twin + rng.normal(0, noise, F.size), np.full(F.size, noise))
    assert fit.kept
    assert fit.slope == pytest.approx(p, abs=0.1)
    assert fit.knee_e == pytest.approx(knee, rel=0.4)
    assert fit.scale == pytest.approx(1.0, abs=0.05)
    lin = fit_faint_end(F, twin + rng.normal(0, noise, F.size), twin, np.full(F.size, noise))
    assert not lin.kept


def _frame(psf_sigma, false_sigma, snr):
    from types import SimpleNamespace

    n = len(psf_sigma)
    psf = SimpleNamespace(sigma_px=np.asarray(psf_sigma, float), ok=np.ones(n, bool))
    return SimpleNamespace(psf=psf, false_sigma_px=np.asarray(false_sigma, float), star_snr=np.asarray(snr, float))


def test_compact_false_stars_and_flux_scatter_terms():
    from types import SimpleNamespace

    from startrack.app.twin.terms import false_star_sigma_term, flux_scatter_term

    rng = np.random.default_rng(2)
    stars = 1.6 + 0.1 * rng.standard_normal(40)
    compact = false_star_sigma_term([_frame(stars, 0.9 + 0.05 * rng.standard_normal(30), np.full(40, 50.0))])
    assert compact is not None and compact.value == pytest.approx(0.9, abs=0.05)
    assert false_star_sigma_term([_frame(stars, 1.5 + 0.1 * rng.standard_normal(30), np.full(40, 50.0))]) is None
    # two frames 1 mag apart (a folder mixing gains): only the scatter within each frame counts
    res = np.concatenate([0.5 * rng.standard_normal(400), 1.0 + 0.5 * rng.standard_normal(400)])
    fit = SimpleNamespace(rms_mag=0.7, n_stars=800, residual_mag=res)
    s400 = 1.6 + 0.1 * rng.standard_normal(400)
    frames = [_frame(s400, [], np.full(400, 1.0857 / 0.3)) for _ in range(2)]
    got = flux_scatter_term(frames, fit)
    assert got.value == pytest.approx(0.4, abs=0.05)  # sqrt(0.5² − 0.3²)
    small = SimpleNamespace(rms_mag=0.15, n_stars=800, residual_mag=0.15 * rng.standard_normal(800))
    assert flux_scatter_term([_frame(s400, [], np.full(400, 100.0)) for _ in range(2)], small) is None
