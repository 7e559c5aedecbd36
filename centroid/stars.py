"""Measurement of unsaturated stars: PSF width, windowed centroid, flux, SNR, shape tests, Gaussian refinement.

Stages 3–4 of :func:`startrack.centroid.extract_centroids` (see there for the
whole pipeline), vectorised over the stars of :class:`~startrack.centroid.detect.Detections`.
Centroids are offsets in px from each star's peak pixel; x the column, y the row.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from startrack.centroid.background import BackgroundMap
from startrack.centroid.detect import Detections
from startrack.centroid.gaussfit import fit_gaussians
from startrack.centroid.measure import (
    axis_sigmas,
    centre_crop,
    component_sums,
    cut_windows,
    peak_fraction,
    windowed_centroid,
    windowed_moments,
)

DEFAULT_PSF_SIGMA_PX = 1.0
"""The PSF σ (px) reported when no star's window measures one (:func:`_psf_of_windows`)."""
_PROBE_RADIUS_PX = 8  #: radius of the first windows (hot-pixel test, PSF estimate); the default window's maximum


@dataclass
class StarMeasurements:
    """Windowed measurements of the N unsaturated stars, and the tests that reject or flag them.

    Attributes
    ----------
    dx_px, dy_px : (N,) float64
        Centroid relative to the star's peak pixel (``Detections.peak_x_px``, ``peak_y_px``).
    flux_adu : (N,) float64
        Background-subtracted sum of the window (of the component for trails).
    snr : (N,) float64
        Signal-to-noise ratio (see :class:`startrack.centroid.CentroidResult`).
    peak_adu : (N,) float64
        Background-subtracted brightest raw pixel near the peak.
    peak_dx_px, peak_dy_px : (N,) int
        Offset of that brightest raw pixel from the peak pixel.
    psf_sigma_px : float
        Effective PSF σ used for the windows.
    radius_px : int
        Half-size r of the (2r+1)² windows.
    stamps : (N, 2r+1, 2r+1) float32
        Background-subtracted windows in ADU.
    unsaturated : (N, 2r+1, 2r+1) bool
        Window pixels inside the image and below saturation (weights of the Gaussian fit).
    hot, sharp, extended, faint : (N,) bool
        Rejection tests: hot pixel / cosmic-ray hit, narrower than the PSF, broader than the
        PSF and faint per pixel, too faint or diverged.
    elongated, trail, edge : (N,) bool
        Flags: major/minor width ratio above the limit; elongated single star centroided on its
        whole component; window crossing the image border.
    """

    dx_px: np.ndarray
    dy_px: np.ndarray
    flux_adu: np.ndarray
    snr: np.ndarray
    peak_adu: np.ndarray
    peak_dx_px: np.ndarray
    peak_dy_px: np.ndarray
    psf_sigma_px: float
    radius_px: int
    stamps: np.ndarray
    unsaturated: np.ndarray
    hot: np.ndarray
    sharp: np.ndarray
    extended: np.ndarray
    faint: np.ndarray
    elongated: np.ndarray
    trail: np.ndarray
    edge: np.ndarray

    @property
    def rejected(self) -> np.ndarray:
        """(N,) bool: stars that fail a rejection test."""
        return self.hot | self.sharp | self.faint | self.extended


def _psf_stars(peaks, cand, n_use: int = 8):
    """The stars (indices of ``cand``, brightest first) whose windows estimate the PSF: the ``n_use`` highest
    ``peaks`` (background-subtracted centre pixels, in the order of ``cand``), without those above 70 % of the
    highest when five or more others are left (near-saturated or clipped stars look wider than the PSF)."""
    if cand.size == 0:
        return cand
    lower = peaks < 0.7 * peaks.max()
    if np.count_nonzero(lower) >= 5:
        cand, peaks = cand[lower], peaks[lower]
    return cand[np.argsort(-peaks)][:n_use]


def _psf_of_windows(wins, valid, big_r, default_px: float = DEFAULT_PSF_SIGMA_PX) -> float:
    """Effective (pixel-sampled) PSF σ in px from the (2·``big_r``+1)² windows of the stars of :func:`_psf_stars`.

    Gaussian-windowed second moments with a window of σ_w = 1.5 px (then of the
    estimate, if wider), deconvolved (M⁻¹ = C⁻¹ − 1/σ_w²), median over the stars.
    Returns ``default_px`` without stars; clipped to [0.5, 4] px.
    """
    if wins.shape[0] == 0:
        return default_px
    s_w, est = 1.5, float("nan")
    n = wins.shape[0]
    for _ in range(2):
        r = int(min(big_r, np.ceil(3.0 * s_w)))
        st, va = centre_crop(wins, r), centre_crop(valid, r)
        x, y, ok, _ = windowed_centroid(st, va, np.zeros(n), np.zeros(n), s_w, n_iter=10, tol_px=1e-3)
        cxx, cyy, _ = windowed_moments(st, va, x, y, s_w)
        width = np.sqrt(0.5 * (cxx + cyy))
        width = width[ok & np.isfinite(width)]
        if width.size == 0:
            break
        est = float(np.median(width))
        if est <= s_w:
            break
        s_w = est
    return float(np.clip(est, 0.5, 4.0)) if np.isfinite(est) else default_px


def _estimate_psf_sigma(img, px, py, bgl, usable) -> float:
    """Effective PSF σ in px from the brightest usable unsaturated stars whose probe window (radius
    ``_PROBE_RADIUS_PX``) lies inside the image (:func:`_psf_stars`, :func:`_psf_of_windows`); the probe
    windows are cut for those (at most 8) stars only."""
    h, w = img.shape
    big = _PROBE_RADIUS_PX
    cand = np.flatnonzero(usable & (px >= big) & (px < w - big) & (py >= big) & (py < h - big))
    sel = _psf_stars(img[py[cand], px[cand]] - bgl[cand], cand)
    wins, valid, _ = _windows(img, px[sel], py[sel], big, bgl[sel], None)
    return _psf_of_windows(wins, valid, big)


def _windows(img, px, py, radius_px: int, bgl, sat_thr: float | None):
    """Background-subtracted (N, 2r+1, 2r+1) windows, their in-image mask and in-image-and-unsaturated mask."""
    wins, valid = cut_windows(img, px, py, radius_px)
    wins = wins - bgl[:, None, None]
    valid_unsat = valid & (wins + bgl[:, None, None] < sat_thr) if sat_thr is not None and px.size else valid
    return wins, valid, valid_unsat


def _brightest_pixel(wins, valid):
    """(fraction of its 3×3 sum, dx, dy) of the brightest pixel in the central 3×3 of each window."""
    if wins.shape[0]:
        return peak_fraction(centre_crop(wins, 2), centre_crop(valid, 2))
    return np.zeros(0), np.zeros(0, int), np.zeros(0, int)


def _start_centroid(stamp, vstamp, pdx, pdy, r: int):
    """Start of the windowed centroid: the 3×3 centre of gravity around the brightest raw pixel."""
    n_idx = np.arange(stamp.shape[0])
    o3 = np.arange(-1, 2)
    iy = (r + pdy)[:, None] + o3[None, :]
    ix = (r + pdx)[:, None] + o3[None, :]
    nine = np.where(vstamp, stamp, 0.0)[n_idx[:, None, None], iy[:, :, None], ix[:, None, :]]
    nine = np.maximum(nine, 0.0)
    s9 = nine.sum(axis=(1, 2))
    s9s = np.where(s9 > 0, s9, 1.0)
    x0 = pdx + np.einsum("nyx,x->n", nine, o3.astype(float)) / s9s
    y0 = pdy + np.einsum("nyx,y->n", nine, o3.astype(float)) / s9s
    return x0, y0


def _shape_tests(
    snr,
    peak,
    nse,
    frac,
    smaj,
    smin,
    hot,
    psf: float,
    *,
    min_width_fraction: float,
    max_width_factor: float,
    elongation_limit: float,
):
    """(sharp, extended, elongated) from the minor/major σ (px) of bright (SNR ≥ 20) sources."""
    bright = snr >= 20
    sharp = bright & np.isfinite(smin) & (smin < min_width_fraction * psf) & ~hot
    # a moment inversion that is not positive definite at high SNR means a source narrower than the window model
    sharp |= bright & ~np.isfinite(smin) & (frac > 0.5) & ~hot
    # a bright source broader than the PSF along both axes (or too broad to measure in the window)
    # is not a star: background structure the coarse map does not follow (stray light, nebulosity)
    extended = (
        bright
        & ~hot
        & ~sharp
        & (peak < 10.0 * nse)
        & ((np.isfinite(smin) & (smin > max_width_factor * psf)) | (~np.isfinite(smin) & (frac <= 0.5)))
    )
    elong = bright & np.isfinite(smin) & (smaj > elongation_limit * np.maximum(smin, 1e-6))
    return sharp, extended, elong


def _centre_trails(img, det: Detections, trail, bgl, xw, yw, flux, snr, noise_term, gain_e_per_adu) -> None:
    """Centroid trails on their whole component; updates ``xw, yw, flux, snr`` in place.

    Along a trail (motion smear) the small window has no restoring force; the
    intensity-weighted centroid of the whole connected component is used instead (it
    holds one star unless MERGED).
    """
    n_lab, mlab, mx, my = det.components.n_labels, det.pixel_label, det.pixel_x_px, det.pixel_y_px
    px, py = det.peak_x_px, det.peak_y_px
    labs_t = det.peak_label[trail]
    is_t = np.zeros(n_lab, bool)
    is_t[labs_t] = True
    base_t = np.zeros(n_lab)
    base_t[labs_t] = bgl[trail]
    sw, swx, swy = component_sums(img, mx, my, mlab, is_t, base_t)  # one pass over the components' pixels
    cgx = swx / np.where(sw > 0, sw, 1.0)
    cgy = swy / np.where(sw > 0, sw, 1.0)
    ti = np.nonzero(trail)[0]
    xw[ti] = cgx[labs_t] - px[ti]
    yw[ti] = cgy[labs_t] - py[ti]
    # a trail longer than the window: its flux is at least what its component holds
    flux[ti] = np.maximum(flux[ti], sw[labs_t])
    snr[ti] = flux[ti] / np.sqrt(noise_term[ti] + (flux[ti] / gain_e_per_adu if gain_e_per_adu else 0.0))


def measure_stars(
    img: np.ndarray,
    det: Detections,
    bg: BackgroundMap,
    sat_thr: float | None,
    *,
    psf_sigma_px: float | None,
    window_radius_px: int | None,
    gain_e_per_adu: float | None,
    max_peak_fraction: float,
    min_width_fraction: float,
    max_width_factor: float,
    elongation_limit: float,
    min_snr: float,
) -> StarMeasurements:
    """Centroid, flux, SNR and rejection tests of the unsaturated stars of ``det``.

    Gaussian-windowed centroid (window σ = max(PSF σ, 0.5 px)) in (2r+1)² windows,
    started from the 3×3 centre of gravity around the brightest raw pixel.

    Parameters
    ----------
    img : (H, W) array
        The image in ADU.
    det : Detections
        The stars' peak pixels and components.
    bg : BackgroundMap
        Background level and per-pixel noise in ADU.
    sat_thr : float or None
        Pixels at or above it (ADU) are saturated (left out of the Gaussian fit).
    psf_sigma_px, window_radius_px, gain_e_per_adu : float, int or None
        As in :func:`startrack.centroid.extract_centroids`.
    max_peak_fraction, min_width_fraction, max_width_factor, elongation_limit, min_snr : float
        As in :func:`startrack.centroid.extract_centroids`.
    """
    px, py, merged = det.peak_x_px, det.peak_y_px, det.merged
    n = px.size
    bgl = bg.sample(bg.level_adu, px, py).astype(np.float32)
    nse = bg.sample(bg.noise_adu, px, py)
    r = None if window_radius_px is None else int(window_radius_px)
    if r is None and psf_sigma_px is not None:
        r = int(np.clip(np.ceil(3.0 * float(psf_sigma_px)), 2, _PROBE_RADIUS_PX))
    # windows of radius r once known, else (the PSF estimated) 5×5 ones first for the hot-pixel test
    core, vcore, valid_unsat = _windows(img, px, py, 2 if r is None else max(r, 2), bgl, sat_thr)
    frac, pdx, pdy = _brightest_pixel(core, vcore)
    hot = frac > max_peak_fraction

    psf = _estimate_psf_sigma(img, px, py, bgl, ~hot & ~merged) if psf_sigma_px is None else float(psf_sigma_px)
    if r is None:
        r = int(np.clip(np.ceil(3.0 * psf), 2, _PROBE_RADIUS_PX))
        if r != 2:
            core, vcore, valid_unsat = _windows(img, px, py, r, bgl, sat_thr)
    stamp, vstamp = core, vcore

    x0, y0 = _start_centroid(stamp, vstamp, pdx, pdy, r)
    # window σ: the PSF's, but not below 0.5 px (narrower windows see one pixel and lock onto it)
    s_win = max(psf, 0.5)
    xw, yw, okw, _ = windowed_centroid(stamp, vstamp, x0, y0, s_win, n_iter=12, tol_px=2e-4)
    # in a blend the window slides towards the brighter neighbour: keep the local 3×3 centroid instead
    drift = merged & (np.hypot(xw - x0, yw - y0) > 0.6)
    xw, yw = np.where(drift, x0, xw), np.where(drift, y0, yw)

    flux = np.where(vstamp, stamp, 0.0).sum(axis=(1, 2)).astype(float)
    cxx, cyy, cxy = windowed_moments(stamp, vstamp, xw, yw, s_win)
    smaj, smin = axis_sigmas(cxx, cyy, cxy)
    noise_term = 4.0 * np.pi * psf * psf * nse * nse
    shot = np.maximum(flux, 0.0) / gain_e_per_adu if gain_e_per_adu else 0.0
    snr = flux / np.sqrt(noise_term + shot)
    peak = stamp[np.arange(n), r + pdy, r + pdx].astype(float) if n else np.zeros(0)
    sharp, extended, elong = _shape_tests(
        snr,
        peak,
        nse,
        frac,
        smaj,
        smin,
        hot,
        psf,
        min_width_fraction=min_width_fraction,
        max_width_factor=max_width_factor,
        elongation_limit=elongation_limit,
    )
    faint = ~okw | ~(flux > 0) | ~(snr >= min_snr)
    trail = elong & ~merged & ~faint
    if n and np.any(trail):
        _centre_trails(img, det, trail, bgl, xw, yw, flux, snr, noise_term, gain_e_per_adu)
    return StarMeasurements(
        dx_px=xw,
        dy_px=yw,
        flux_adu=flux,
        snr=snr,
        peak_adu=peak,
        peak_dx_px=pdx,
        peak_dy_px=pdy,
        psf_sigma_px=psf,
        radius_px=r,
        stamps=stamp,
        unsaturated=valid_unsat,
        hot=hot,
        sharp=sharp,
        extended=extended,
        faint=faint,
        elongated=elong,
        trail=trail,
        edge=~vstamp.all(axis=(1, 2)),
    )


def refine_gaussian(stars: StarMeasurements, fit: np.ndarray, merged: np.ndarray):
    """Refine the centroids of the stars ``fit`` with a pixel-integrated Gaussian fit.

    A fit that fails or moves more than 1.5 px (0.6 px in a blend) from the windowed
    centroid keeps the windowed one.

    Returns
    -------
    dx_px, dy_px : (N,) float64
        Centroids relative to the peak pixels (copies of ``stars.dx_px, dy_px`` where not refined).
    failed : (N,) bool
        Stars whose fit failed.
    """
    xw, yw, flux = stars.dx_px, stars.dy_px, stars.flux_adu
    xr, yr = xw.copy(), yw.copy()
    failed = np.zeros(xw.size, bool)
    if not np.any(fit):
        return xr, yr, failed
    gi = np.nonzero(fit)[0]
    psf = stars.psf_sigma_px
    sig0 = np.sqrt(max(psf * psf - 1.0 / 12.0, 0.09))
    p0 = np.column_stack([xw[gi], yw[gi], np.maximum(flux[gi], 1.0), np.full(gi.size, sig0), np.zeros(gi.size)])
    wts = stars.unsaturated[gi].astype(float)
    p, okf = fit_gaussians(stars.stamps[gi], wts, p0)
    okf &= np.hypot(p[:, 0] - xw[gi], p[:, 1] - yw[gi]) < np.where(merged[gi], 0.6, 1.5)
    xr[gi[okf]] = p[okf, 0]
    yr[gi[okf]] = p[okf, 1]
    failed[gi[~okf]] = True
    return xr, yr, failed
