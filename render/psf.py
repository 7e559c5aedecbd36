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

σ may differ per source (a PSF that widens across the field). An *elliptical*
Gaussian (ellipticity e = 1 - σ_minor/σ_major, σ = sqrt(σ_major σ_minor), major
axis at angle θ from +x towards +y) is not separable; it is integrated over each
pixel as: exactly in x (the conditional Gaussian of x given y, differences of
``erf``), and in y by Gauss-Legendre quadrature in the variable
u = Φ((y - y0)/σ_y) of the marginal (so each pixel row carries exactly the
marginal's flux). With e = 0 the separable formula above is used.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import erf, ndtr, ndtri

_SQRT2 = math.sqrt(2.0)
_CHUNK_BYTES = 64e6  # elliptical stamps are built a few sources at a time: about this much scratch memory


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
    sigma_px : float or (N,) float
        Gaussian standard deviation, px (one for all, or one per centre).

    Returns
    -------
    (N, n) float64
    """
    edges = np.asarray(first_px, float)[:, None] + (np.arange(n + 1) - 0.5)[None, :]
    if np.ndim(sigma_px) == 0:
        scale = _SQRT2 * float(sigma_px)
    else:
        scale = _SQRT2 * np.asarray(sigma_px, float).reshape(-1, 1)
    c = 0.5 * erf((edges - np.asarray(center_px, float)[:, None]) / scale)
    return np.diff(c, axis=1)


def elliptical_axes_px(sigma_px, ellipticity: float):
    """``(σ_major, σ_minor)`` px of a Gaussian of geometric-mean width ``sigma_px`` and ellipticity e.

    e = 1 - σ_minor/σ_major and sigma_px = sqrt(σ_major σ_minor), so σ_major = σ/sqrt(1-e),
    σ_minor = σ sqrt(1-e).
    """
    q = math.sqrt(1.0 - float(ellipticity))
    s = np.asarray(sigma_px, float)
    return s / q, s * q


def elliptical_covariance_px2(sigma_px, ellipticity: float, angle_deg: float):
    """Covariance terms ``(Σxx, Σxy, Σyy)`` px² of the elliptical Gaussian (major axis at ``angle_deg``
    from +x towards +y)."""
    a, b = elliptical_axes_px(sigma_px, ellipticity)
    t = math.radians(float(angle_deg))
    c, s = math.cos(t), math.sin(t)
    return a * a * c * c + b * b * s * s, (a * a - b * b) * c * s, a * a * s * s + b * b * c * c


def _elliptical_weights(x, y, x0, y0, n: int, sxx, sxy, syy, n_nodes: int) -> np.ndarray:
    """(N, n, n) pixel fractions [source, row, column] of elliptical Gaussians (module docstring)."""
    sy = np.sqrt(syy)[:, None]  # marginal σ of y
    sc = np.sqrt(np.maximum(sxx - sxy * sxy / syy, 1e-300))[:, None, None]  # σ of x given y
    slope = (sxy / syy)[:, None, None]
    t, w = np.polynomial.legendre.leggauss(n_nodes)
    row_edges = y0[:, None] + (np.arange(n + 1) - 0.5)[None, :]
    u_edges = ndtr((row_edges - y[:, None]) / sy)  # (N, n+1)
    ua, du = u_edges[:, :-1], np.diff(u_edges, axis=1)  # (N, n)
    u = ua[:, :, None] + du[:, :, None] * (0.5 * (t + 1.0))[None, None, :]  # (N, n, K)
    yk = sy[:, :, None] * ndtri(np.clip(u, 1e-300, 1.0 - 1e-16))  # y - y_source at the nodes
    mk = x[:, None, None] + slope * yk  # conditional mean of x
    col_edges = x0[:, None] + (np.arange(n + 1) - 0.5)[None, :]  # (N, n+1)
    c = 0.5 * erf((col_edges[:, None, None, :] - mk[..., None]) / (_SQRT2 * sc[..., None]))
    fx = np.diff(c, axis=-1)  # (N, n, K, n)
    return np.einsum("nrk,nrkc->nrc", du[:, :, None] * (0.5 * w)[None, None, :], fx)


def _window_pixels(f, weights, x0, y0, n, width_px, height_px):
    """Flat indices and values of (N, n, n) window weights, pixels off the imager dropped."""
    vals = f[:, None, None] * weights
    cols = x0[:, None] + np.arange(n)[None, :]
    rows = y0[:, None] + np.arange(n)[None, :]
    okc = (cols >= 0) & (cols < width_px)
    okr = (rows >= 0) & (rows < height_px)
    ok = okr[:, :, None] & okc[:, None, :]
    flat = rows[:, :, None] * int(width_px) + cols[:, None, :]
    return flat[ok], vals[ok]


def psf_stamps(
    x_px,
    y_px,
    flux,
    sigma_px,
    width_px: int,
    height_px: int,
    radius_px: int | None = None,
    ellipticity: float = 0.0,
    angle_deg: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Sparse pixel-integrated Gaussian stamps of point sources.

    Parameters
    ----------
    x_px, y_px : (N,) float
        Source positions, px.
    flux : (N,) float
        Total flux of each source (any unit, e.g. electrons).
    sigma_px : float or (N,) float
        PSF standard deviation, px, one for all sources or one each (the geometric mean
        sqrt(σ_major σ_minor) of an elliptical PSF).
    width_px, height_px : int
        Image size; pixels outside it are dropped (their flux is lost off the edge).
    radius_px : int, optional
        Window half size; default :func:`default_radius_px` of the largest σ_major.
    ellipticity : float
        e = 1 - σ_minor/σ_major in [0, 1); 0: circular.
    angle_deg : float
        Angle of the major axis from +x towards +y, deg.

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
    if not 0.0 <= float(ellipticity) < 1.0:
        raise ValueError(f"ellipticity must be in [0, 1), got {ellipticity!r}")
    if float(ellipticity) > 0.0:
        return _elliptical_stamps(x, y, f, sigma_px, width_px, height_px, radius_px, ellipticity, angle_deg)
    sig = sigma_px if np.ndim(sigma_px) == 0 else np.broadcast_to(np.asarray(sigma_px, float), x.shape).ravel()
    r = default_radius_px(np.max(sig)) if radius_px is None else int(radius_px)
    n = 2 * r + 1
    x0 = np.floor(x + 0.5).astype(np.int64) - r
    y0 = np.floor(y + 0.5).astype(np.int64) - r
    wx = pixel_fractions_1d(x, x0, n, sig)
    wy = pixel_fractions_1d(y, y0, n, sig)
    vals = (f[:, None, None] * wy[:, :, None]) * wx[:, None, :]
    cols = x0[:, None] + np.arange(n)[None, :]
    rows = y0[:, None] + np.arange(n)[None, :]
    okc = (cols >= 0) & (cols < width_px)
    okr = (rows >= 0) & (rows < height_px)
    ok = okr[:, :, None] & okc[:, None, :]
    flat = rows[:, :, None] * int(width_px) + cols[:, None, :]
    return flat[ok], vals[ok]


def _elliptical_stamps(x, y, f, sigma_px, width_px, height_px, radius_px, ellipticity, angle_deg):
    """:func:`psf_stamps` of elliptical Gaussians, built in chunks of about :data:`_CHUNK_BYTES` of scratch."""
    sig = np.broadcast_to(np.asarray(sigma_px, float), x.shape).ravel()
    sxx, sxy, syy = elliptical_covariance_px2(sig, ellipticity, angle_deg)
    major, minor = elliptical_axes_px(np.max(sig), ellipticity)
    r = default_radius_px(major) if radius_px is None else int(radius_px)
    n = 2 * r + 1
    # nodes per pixel row: enough that the narrowest conditional Gaussian (>= σ_minor) is resolved
    n_nodes = int(np.clip(math.ceil(3.0 / max(float(np.min(sig)) * math.sqrt(1.0 - ellipticity), 1e-3)), 8, 48))
    x0 = np.floor(x + 0.5).astype(np.int64) - r
    y0 = np.floor(y + 0.5).astype(np.int64) - r
    chunk = max(1, int(_CHUNK_BYTES // (3 * 8 * n * (n + 1) * n_nodes)))
    flats, vals = [], []
    for k in range(0, x.size, chunk):
        s = slice(k, k + chunk)
        w = _elliptical_weights(x[s], y[s], x0[s], y0[s], n, sxx[s], sxy[s], syy[s], n_nodes)
        fl, v = _window_pixels(f[s], w, x0[s], y0[s], n, width_px, height_px)
        flats.append(fl)
        vals.append(v)
    return np.concatenate(flats), np.concatenate(vals)


def accumulate(flat_index, value) -> tuple[np.ndarray, np.ndarray]:
    """Sum repeated contributions: unique flat indices (sorted) and their totals.

    Each total adds its contributions in their input order (``np.bincount``), whichever way the indices
    are found: by sorting them (few contributions) or, when they are many for the range they span (the
    sub-steps of trailed stars), by marking them on a dense array, without a sort.
    """
    flat = np.asarray(flat_index).ravel()
    if flat.size == 0:
        return np.zeros(0, np.int64), np.zeros(0)
    span = int(flat.max()) + 1
    if flat.size * 8 < span or flat.min() < 0:
        idx, inv = np.unique(flat, return_inverse=True)
        return idx, np.bincount(inv.ravel(), weights=value, minlength=idx.size)
    seen = np.zeros(span, bool)
    seen[flat] = True
    idx = np.flatnonzero(seen)
    return idx, np.bincount(flat, weights=value, minlength=span)[idx]


def render_psf(
    x_px,
    y_px,
    flux,
    sigma_px,
    width_px: int,
    height_px: int,
    radius_px: int | None = None,
    ellipticity: float = 0.0,
    angle_deg: float = 0.0,
) -> np.ndarray:
    """A dense (height, width) float64 image of the sources' pixel-integrated Gaussians (see :func:`psf_stamps`)."""
    img = np.zeros(int(width_px) * int(height_px))
    flat, val = psf_stamps(x_px, y_px, flux, sigma_px, width_px, height_px, radius_px, ellipticity, angle_deg)
    np.add.at(img, flat, val)
    return img.reshape(int(height_px), int(width_px))


__all__ = [
    "psf_stamps",
    "accumulate",
    "render_psf",
    "pixel_fractions_1d",
    "default_radius_px",
    "elliptical_axes_px",
    "elliptical_covariance_px2",
]
