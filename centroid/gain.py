"""The effective gain (e⁻/ADU) of a frame, measured from its brightest clean stars' own pixels.

:func:`estimate_gain_e_per_adu` cuts each star's (2r+1)² core (numpy) and hands the cores to one
compiled pass (:func:`_gain_bisection`): per star a linear least-squares fit of a pixel-integrated
Gaussian plus a constant, the leverage-corrected squared residuals of the pixels the star lights,
and the bisection of the inverse gain at which their ratio to the noise model has the χ²₁ median.
Pixel convention (docs/architecture.md): ``image[y, x]``, (0, 0) the centre of the top-left pixel.
"""

from __future__ import annotations

import math

import numpy as np

from startrack.compiled import njit

GAIN_STARS = 40  #: brightest clean stars whose pixels estimate the effective gain
GAIN_RADIUS_PX = 2  #: half-size of the (2r+1)² cores they contribute
CHI2_1_MEDIAN = 0.454936  #: median of the χ² distribution with 1 degree of freedom
#: the bisection's bracket of the inverse gain (ADU per e⁻, natural log) and its steps (to 0.1 %)
LOG_INVERSE_GAIN_RANGE = (math.log(1e-6), math.log(1e3))
BISECTION_STEPS = 15


def estimate_gain_e_per_adu(image, x_px, y_px, noise_adu, psf_sigma_px: float, use) -> float | None:
    """Effective gain (e⁻/ADU) from the scatter of the brightest clean stars' core pixels about a PSF model.

    Each star's (2r+1)² core (r = :data:`GAIN_RADIUS_PX`) is fitted by linear least squares with a
    pixel-integrated Gaussian of the intrinsic σ (√(``psf_sigma_px``² − 1/12)) plus a constant:
    amplitude, shifts in x and y, width change (1 %). Over all their pixels, the (mean-)leverage-corrected
    squared residuals r² are compared with the background variance ``noise_adu``² plus
    the model m: the inverse gain is where the pixels' r² / (σ_bg² + m/gain) has the χ²₁ median
    (pixels with m above the background noise; the median keeps neighbours, hot pixels and misfits
    out). A PSF that the Gaussian does not fit reads as extra shot noise (σ errs high). Returns None
    when too few stars (fewer than 5) or pixels (fewer than 25) take part, or no shot noise above
    the background is measured.

    Parameters
    ----------
    image : (H, W) array, ADU.
    x_px, y_px, noise_adu : (N,) float64
        Centroids (px) and background noise per pixel (ADU) of the stars.
    psf_sigma_px : float
        Effective (pixel-sampled) PSF σ, px.
    use : (N,) bool
        Stars that may be used (unsaturated, unblended, away from the border); the first
        :data:`GAIN_STARS` of them take part.
    """
    cores = star_cores(image, x_px, y_px, noise_adu, psf_sigma_px, use)
    if cores is None:
        return None
    found, lo, hi = _gain_bisection(*cores, CHI2_1_MEDIAN)
    if not found:
        return None
    return float(np.exp(-0.5 * (lo + hi)))


def star_cores(image, x_px, y_px, noise_adu, psf_sigma_px: float, use):
    """The cores :func:`estimate_gain_e_per_adu` fits: ``(stamps (n, w²), ux (n, w), uy (n, w), noise (n,),
    s)``, each star's (2r+1)² pixels (rows y, columns x), its columns' and rows' offsets from the centroid
    (px), its background noise (ADU) and the intrinsic PSF σ (px); None when fewer than 5 of the first
    :data:`GAIN_STARS` usable stars have their core inside the image."""
    x_px, y_px, noise_adu = (np.asarray(a, float) for a in (x_px, y_px, noise_adu))
    idx = np.flatnonzero(use)[:GAIN_STARS]
    r = GAIN_RADIUS_PX
    h, w = np.shape(image)[:2]
    xi, yi = np.rint(x_px[idx]).astype(int), np.rint(y_px[idx]).astype(int)
    inside = (xi >= r) & (xi < w - r) & (yi >= r) & (yi < h - r)
    idx, xi, yi = idx[inside], xi[inside], yi[inside]
    if idx.size < 5:
        return None
    o = np.arange(-r, r + 1)
    stamps = np.asarray(image)[(yi[:, None] + o)[:, :, None], (xi[:, None] + o)[:, None, :]].astype(float)
    s = float(np.sqrt(max(psf_sigma_px**2 - 1.0 / 12.0, 0.09)))
    ux = np.ascontiguousarray(xi[:, None] + o - x_px[idx, None], float)
    uy = np.ascontiguousarray(yi[:, None] + o - y_px[idx, None], float)
    return stamps.reshape(idx.size, -1), ux, uy, np.ascontiguousarray(noise_adu[idx]), s


@njit(cache=True, nogil=True)
def _erf(x):  # pragma: no cover - compiled
    """erf (Abramowitz & Stegun 7.1.26, |error| < 1.5e-7): the centroider's model since it was numpy's."""
    t = 1.0 / (1.0 + 0.3275911 * abs(x))
    poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))))
    v = 1.0 - poly * math.exp(-x * x)
    return v if x > 0 else (-v if x < 0 else 0.0)


@njit(cache=True, nogil=True)
def _profile(u, s, val, der):  # pragma: no cover - compiled
    """Pixel-integrated 1-D Gaussian of σ ``s`` at offsets ``u`` (px) into ``val``, its derivative in the
    centre into ``der`` (None: the values only)."""
    c = math.sqrt(2.0) * s
    d = math.sqrt(2.0 * math.pi) * s
    for j in range(u.size):
        a, b = (u[j] + 0.5) / c, (u[j] - 0.5) / c
        val[j] = 0.5 * (_erf(a) - _erf(b))
        if der is not None:
            der[j] = -(math.exp(-a * a) - math.exp(-b * b)) / d


@njit(cache=True, nogil=True)
def _solve_in_place(a, b):  # pragma: no cover - compiled
    """Solve ``a x = b`` (P × P) by Gaussian elimination with partial pivoting; ``b`` becomes x.
    Returns False (a and b spoilt) when ``a`` is singular."""
    p = b.size
    for c in range(p):
        piv = c
        for i in range(c + 1, p):
            if abs(a[i, c]) > abs(a[piv, c]):
                piv = i
        if a[piv, c] == 0.0:
            return False
        if piv != c:
            for j in range(p):
                a[c, j], a[piv, j] = a[piv, j], a[c, j]
            b[c], b[piv] = b[piv], b[c]
        for i in range(c + 1, p):
            f = a[i, c] / a[c, c]
            for j in range(c, p):
                a[i, j] -= f * a[c, j]
            b[i] -= f * b[c]
    for c in range(p - 1, -1, -1):
        acc = b[c]
        for j in range(c + 1, p):
            acc -= a[c, j] * b[j]
        b[c] = acc / a[c, c]
    return True


@njit(cache=True, nogil=True)
def _core_pixels(stamps, ux, uy, noise, s):  # pragma: no cover - compiled
    """Per star (rows of ``stamps`` (n, w²), offsets ``ux``, ``uy`` (n, w) of its columns and rows from
    the centroid): the fit of amplitude, x and y shifts, width change and constant, then of the pixels
    whose model exceeds the background noise the leverage-corrected squared residual q, the background
    variance and the model. Returns ``(q, var0, m)`` of those pixels (a star whose normal matrix is
    singular gives none)."""
    n, k = stamps.shape
    w = ux.shape[1]
    q = np.empty(n * k)
    var0 = np.empty(n * k)
    m = np.empty(n * k)
    px, py, px1, py1 = np.empty(w), np.empty(w), np.empty(w), np.empty(w)
    dpx, dpy = np.empty(w), np.empty(w)
    design = np.empty((k, 5))
    normal = np.empty((5, 5))
    coef = np.empty(5)
    leverage = 1.0 - 5.0 / k
    count = 0
    for i in range(n):
        _profile(ux[i], s, px, dpx)
        _profile(uy[i], s, py, dpy)
        _profile(ux[i], 1.01 * s, px1, None)  # the widened copy's values only
        _profile(uy[i], 1.01 * s, py1, None)
        for r in range(w):  # pixel r * w + c: row offset uy[r], column offset ux[c]
            for c in range(w):
                row = r * w + c
                g = px[c] * py[r]
                design[row, 0] = g
                design[row, 1] = dpx[c] * py[r]
                design[row, 2] = px[c] * dpy[r]
                design[row, 3] = px1[c] * py1[r] - g
                design[row, 4] = 1.0
        for a in range(5):
            for b in range(5):
                acc = 0.0
                for row in range(k):
                    acc += design[row, a] * design[row, b]
                normal[a, b] = acc
            acc = 0.0
            for row in range(k):
                acc += design[row, a] * stamps[i, row]
            coef[a] = acc
        if not _solve_in_place(normal, coef):
            continue
        v0 = noise[i] * noise[i]
        for row in range(k):
            fit = 0.0
            for a in range(5):
                fit += design[row, a] * coef[a]
            model = max(design[row, 0] * coef[0], 0.0)
            if model > math.sqrt(v0):  # where the star's light is at least the background noise
                resid = stamps[i, row] - fit
                q[count] = resid * resid / leverage
                var0[count] = v0
                m[count] = model
                count += 1
    return q[:count], var0[:count], m[:count]


@njit(cache=True, nogil=True)
def _median_ratio_above(q, var0, m, a, c, half):  # pragma: no cover - compiled
    """Whether the median (element ``half`` in order) of q / (var0 + a·m) exceeds ``c``: it does when more
    than ``q.size - half - 1`` ratios do (a count, not a partition)."""
    above = 0
    for j in range(q.size):
        above += q[j] / (var0[j] + a * m[j]) > c
    return above >= q.size - half


@njit(cache=True, nogil=True)
def _gain_bisection(stamps, ux, uy, noise, s, c):  # pragma: no cover - compiled
    """``(found, lo, hi)``: the bracket (natural log of the inverse gain, ADU per e⁻) at which the core
    pixels' (:func:`_core_pixels`) median ratio r² / (σ_bg² + a·m) crosses ``c`` (the χ²₁ median);
    ``found`` False when fewer than 25 pixels take part or none shows shot noise at the bracket's low end
    (the inverse gain is robust against neighbours, hot pixels and the odd misfit star)."""
    q, var0, m = _core_pixels(stamps, ux, uy, noise, s)
    lo, hi = LOG_INVERSE_GAIN_RANGE
    if q.size < 25:
        return False, lo, hi
    half = q.size // 2
    if not _median_ratio_above(q, var0, m, math.exp(lo), c, half):
        return False, lo, hi
    for _ in range(BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        if _median_ratio_above(q, var0, m, math.exp(mid), c, half):
            lo = mid
        else:
            hi = mid
    return True, lo, hi


__all__ = ["estimate_gain_e_per_adu", "star_cores", "GAIN_STARS", "GAIN_RADIUS_PX", "CHI2_1_MEDIAN"]
