"""Pixel-integrated Gaussian point spread function.

A point source at sub-pixel position (x, y) with total flux F deposits in
pixel (i, j) (column i, row j; pixel i spans [i - 1/2, i + 1/2]) the Gaussian
integrated over that pixel::

    F * Δx(i) * Δy(j),  Δx(i) = ½ [erf((i + ½ - x) / (√2 σ)) - erf((i - ½ - x) / (√2 σ))]

computed from differences of ``erf`` at the pixel edges (exact, not sampled at
pixel centres). Every source gets a small square window of half size
``radius_px`` (default ``ceil(5 σ)``, holding all but ~1e-6 of the flux); the
sources are handled all at once as (N, K, K) stamps.

Stamps are returned sparse (flat pixel indices and values) so that the sensor
model can treat the few touched pixels exactly and the rest of the frame fast.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import erf

_SQRT2 = math.sqrt(2.0)


def default_radius_px(sigma_px: float) -> int:
    """Window half size that keeps all but ~1e-6 of a Gaussian's flux (5 σ, at least 2 px)."""
    return max(2, int(math.ceil(5.0 * float(sigma_px))))


def pixel_fractions_1d(center_px, first_px, n: int, sigma_px: float) -> np.ndarray:
    """Fraction of a unit 1-D Gaussian in pixels ``first_px + 0 .. n-1`` for each centre.

    Parameters
    ----------
    center_px : (N,) float
        Source positions, px (pixel k spans [k - 1/2, k + 1/2]).
    first_px : (N,) int
        First pixel of each window.
    n : int
        Window length, px.
    sigma_px : float
        Gaussian standard deviation, px.

    Returns
    -------
    (N, n) float64
    """
    edges = np.asarray(first_px, float)[:, None] + (np.arange(n + 1) - 0.5)[None, :]
    c = 0.5 * erf((edges - np.asarray(center_px, float)[:, None]) / (_SQRT2 * float(sigma_px)))
    return np.diff(c, axis=1)


def psf_stamps(
    x_px, y_px, flux, sigma_px: float, width_px: int, height_px: int, radius_px: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Sparse pixel-integrated Gaussian stamps of point sources.

    Parameters
    ----------
    x_px, y_px : (N,) float
        Source positions, px.
    flux : (N,) float
        Total flux of each source (any unit, e.g. electrons).
    sigma_px : float
        PSF standard deviation, px.
    width_px, height_px : int
        Image size; pixels outside it are dropped (their flux is lost off the edge).
    radius_px : int, optional
        Window half size; default :func:`default_radius_px`.

    Returns
    -------
    flat_index : (M,) int64
        ``row * width_px + column`` of each contribution (may repeat).
    value : (M,) float64
        Flux deposited there.
    """
    x = np.asarray(x_px, float).ravel()
    y = np.asarray(y_px, float).ravel()
    f = np.broadcast_to(np.asarray(flux, float), x.shape).ravel()
    if x.size == 0:
        return np.zeros(0, np.int64), np.zeros(0)
    r = default_radius_px(sigma_px) if radius_px is None else int(radius_px)
    n = 2 * r + 1
    x0 = np.floor(x + 0.5).astype(np.int64) - r
    y0 = np.floor(y + 0.5).astype(np.int64) - r
    wx = pixel_fractions_1d(x, x0, n, sigma_px)
    wy = pixel_fractions_1d(y, y0, n, sigma_px)
    vals = (f[:, None, None] * wy[:, :, None]) * wx[:, None, :]
    cols = x0[:, None] + np.arange(n)[None, :]
    rows = y0[:, None] + np.arange(n)[None, :]
    okc = (cols >= 0) & (cols < width_px)
    okr = (rows >= 0) & (rows < height_px)
    ok = okr[:, :, None] & okc[:, None, :]
    flat = rows[:, :, None] * int(width_px) + cols[:, None, :]
    return flat[ok], vals[ok]


def accumulate(flat_index, value) -> tuple[np.ndarray, np.ndarray]:
    """Sum repeated contributions: unique flat indices (sorted) and their totals."""
    if len(flat_index) == 0:
        return np.zeros(0, np.int64), np.zeros(0)
    idx, inv = np.unique(flat_index, return_inverse=True)
    return idx, np.bincount(inv.ravel(), weights=value, minlength=idx.size)


def render_psf(
    x_px, y_px, flux, sigma_px: float, width_px: int, height_px: int, radius_px: int | None = None
) -> np.ndarray:
    """A dense (height, width) float64 image of the sources' pixel-integrated Gaussians."""
    img = np.zeros(int(width_px) * int(height_px))
    flat, val = psf_stamps(x_px, y_px, flux, sigma_px, width_px, height_px, radius_px)
    np.add.at(img, flat, val)
    return img.reshape(int(height_px), int(width_px))


__all__ = ["psf_stamps", "accumulate", "render_psf", "pixel_fractions_1d", "default_radius_px"]
