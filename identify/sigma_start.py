"""The σ a frame's identification starts from, estimated from its stars' blobs (trails).

With the default σ (a quarter pixel at the plate scale) the solver tries a frame again with σ
widened by the factors of its ladder (docs/architecture.md, the σ ladder): trailed stars (motion
smear during the exposure) are centroided somewhere along their trail, pixels off, and pass only at a
widened σ, after a whole failed chain at the default one. Their blobs say so before any search: a
star's background-subtracted flux over its peak is the area it covers in units of the peak,
``2π σ_psf²`` for a round star and about ``√(2π) σ_psf L`` for a trail of length ``L``:

    flux / (peak · 2π σ_psf²) = g(L / σ_psf),   g(u) = (u / √(2π)) / erf(u / (2√2)),

the exact ratio of a line of length ``L`` blurred by a Gaussian of σ_psf (g(0) = 1, increasing).
A centroid anywhere along the trail errs by ``L/√12`` along it, ``L/√24`` per image axis averaged
over directions; with the centroider's own σ per axis, a star's direction σ (the chain's σ, √2 times
the per-axis one) is ``hypot(√2 · sigma_px, L/√12)``. The frame's estimate is the median over the
stars the chain uses (saturated and merged ones excluded: their peak is not the star's), never below
the default; the ladder then starts at its largest factor the estimate reaches, so frames of round
stars (flux/peak within the pixel sampling of ``2π σ_psf²``) keep the ladder as it is.

The windowed flux of a trail longer than the centroid window is cut by the window, so ``L`` (and the
σ) is underestimated there: the start can only be too low, never above what the stars show. The same
holds when the PSF σ given is too wide: the centroider's own estimate is a second moment of its brightest
stars, which takes in a trail short enough for its window (every star trailed alike); the frame then
keeps the ladder as configured. Saturated stars are left out by the caller (a clipped peak makes a
round star look trailed).

Measured on the real sets (docs/real-data.md; the frame's estimate over the default σ): feb16 8.6–16.4
(its stars trail ~14 px), granasat's trailed IMG_007985 13.0, every other real frame 1.0–2.5, the
simulated paper-camera frames 1.0–2.0; with the ladder (1, 5) only the trailed frames start at 5.
"""

from __future__ import annotations

import math

import numpy as np

from startrack.compiled import njit

#: u = L/σ_psf grid on which g(u) is tabulated and inverted (g is monotone; beyond the grid L is clipped)
_U_GRID = np.concatenate([np.linspace(0.0, 10.0, 201), np.geomspace(10.05, 400.0, 200)])
_G_GRID = np.array([1.0] + [(u / math.sqrt(2 * math.pi)) / math.erf(u / (2 * math.sqrt(2))) for u in _U_GRID[1:]])
#: fewest usable stars for an estimate (fewer: the ladder as configured)
MIN_STARS = 3


def trail_length_px(flux, peak_adu, psf_sigma_px: float) -> np.ndarray:
    """Trail length (px) of each star from its flux over its peak and the PSF σ (0 for a round star).

    Parameters
    ----------
    flux, peak_adu : (N,) array_like
        Background-subtracted flux (ADU, summed) and highest pixel (ADU) of each star.
    psf_sigma_px : float
        The PSF's Gaussian σ (px), across the trail.

    Returns
    -------
    (N,) float64
        ``L`` with ``flux / (peak · 2π σ²) = g(L/σ)`` (module docstring); 0 where the ratio is at
        most 1 (round or noisier), NaN where flux or peak is not positive and finite.
    """
    f = np.asarray(flux, float)
    p = np.asarray(peak_adu, float)
    s = float(psf_sigma_px)
    if not (np.isfinite(s) and s > 0):
        raise ValueError(f"psf_sigma_px must be > 0, got {psf_sigma_px!r}")
    ok = np.isfinite(f) & np.isfinite(p) & (f > 0) & (p > 0)
    q = np.where(ok, f / np.where(ok, p, 1.0) / (2 * np.pi * s * s), np.nan)
    u = np.interp(q, _G_GRID, _U_GRID)  # q <= 1 gives 0; beyond the grid its end
    return np.where(ok, u * s, np.nan)


def star_sigma_arcsec(flux, peak_adu, psf_sigma_px: float, sigma_px, pixel_scale_arcsec: float) -> np.ndarray:
    """Each star's 1σ direction error (arcsec, the range searches' σ): ``hypot(√2·sigma_px, L/√12)`` at the scale.

    ``sigma_px``: the centroider's 1σ per axis (px; None: 0); ``L`` from :func:`trail_length_px`.
    """
    length = trail_length_px(flux, peak_adu, psf_sigma_px)
    sp = np.zeros_like(length) if sigma_px is None else np.asarray(sigma_px, float)
    return np.hypot(np.sqrt(2.0) * sp, length / np.sqrt(12.0)) * float(pixel_scale_arcsec)


def frame_sigma_arcsec(
    default_sigma_arcsec: float,
    pixel_scale_arcsec: float,
    flux,
    peak_adu,
    psf_sigma_px: float,
    sigma_px=None,
    usable=None,
    max_stars: int = 30,
) -> float:
    """The frame's σ estimate (arcsec): the median star σ of the first ``max_stars`` usable stars, at least the default.

    ``usable``: (N,) bool, False for stars whose peak is not the star's (saturated, merged);
    None: all. With fewer than :data:`MIN_STARS` usable stars with a finite σ, the default.
    """
    n = int(max_stars)
    sp = None if sigma_px is None else np.asarray(sigma_px, float)[:n]
    sig = star_sigma_arcsec(np.asarray(flux)[:n], np.asarray(peak_adu)[:n], psf_sigma_px, sp, pixel_scale_arcsec)
    use = np.isfinite(sig)
    if usable is not None:
        use &= np.asarray(usable, bool)[:max_stars]
    if np.count_nonzero(use) < MIN_STARS:
        return float(default_sigma_arcsec)
    return float(max(default_sigma_arcsec, np.median(sig[use])))


@njit(cache=True, nogil=True)
def _frame_sigma_kernel(flux, peak, psf_sigma_px, sigma_px, usable, n, default_sigma_arcsec, scale, g_grid, u_grid):
    """:func:`frame_sigma_arcsec` in one compiled loop (the same formulas per star, then the median of the
    usable finite ones): ``sigma_px`` and ``usable`` may be empty (none given); ``g_grid``, ``u_grid`` the
    tabulated g(u) and u."""
    m = min(n, flux.shape[0])
    vals = np.empty(m)
    c = 0
    for i in range(m):
        f, p = flux[i], peak[i]
        if not (np.isfinite(f) and np.isfinite(p) and f > 0 and p > 0):
            continue  # no trail length: a NaN σ, never used
        if usable.size and not usable[i]:
            continue
        q = f / p / (2 * np.pi * psf_sigma_px * psf_sigma_px)
        length = np.interp(q, g_grid, u_grid) * psf_sigma_px
        sp = sigma_px[i] if sigma_px.size else 0.0
        sig = np.hypot(np.sqrt(2.0) * sp, length / np.sqrt(12.0)) * scale
        if np.isfinite(sig):
            vals[c] = sig
            c += 1
    if c < MIN_STARS:
        return default_sigma_arcsec
    return max(default_sigma_arcsec, np.median(vals[:c]))


def ladder_from(ladder, factor: float) -> tuple:
    """The ladder started at its largest factor not above ``factor`` (the others after it, in order).

    ``factor``: the frame's σ estimate over the default σ. Every factor stays in the ladder (a frame
    that fails at the start is tried at the others), so the answers a ladder step gave remain
    reachable; ``factor`` below every step keeps the ladder unchanged.
    """
    steps = tuple(float(x) for x in ladder)
    if not steps:
        raise ValueError("the ladder needs at least one factor")
    reached = [s for s in steps if s <= factor]
    if not reached:
        return steps
    start = max(reached)
    i = steps.index(start)
    return (start, *steps[:i], *steps[i + 1 :])


def ladder_for_blobs(
    ladder,
    default_sigma_arcsec: float,
    pixel_scale_arcsec: float,
    flux,
    peak_adu,
    psf_sigma_px: float,
    sigma_px=None,
    usable=None,
    max_stars: int = 30,
) -> tuple:
    """The σ ladder (factors of the default σ) a frame is tried with, started from its blobs' estimate.

    :func:`frame_sigma_arcsec` over ``default_sigma_arcsec`` gives the factor (compiled:
    :func:`_frame_sigma_kernel`), :func:`ladder_from` the order: frames of round stars get ``ladder``
    unchanged, trailed ones start at the widened step.
    """
    s = float(psf_sigma_px)
    if not (np.isfinite(s) and s > 0):
        raise ValueError(f"psf_sigma_px must be > 0, got {psf_sigma_px!r}")
    f = np.ascontiguousarray(flux, dtype=float).ravel()
    p = np.ascontiguousarray(peak_adu, dtype=float).ravel()
    sp = np.zeros(0) if sigma_px is None else np.ascontiguousarray(sigma_px, dtype=float).ravel()
    use = np.zeros(0, np.bool_) if usable is None else np.ascontiguousarray(usable, dtype=np.bool_).ravel()
    if p.size != f.size or (sigma_px is not None and sp.size != f.size) or (usable is not None and use.size != f.size):
        raise ValueError("flux, peak_adu, sigma_px and usable must have one value per star")
    scale = float(pixel_scale_arcsec)
    est = _frame_sigma_kernel(f, p, s, sp, use, int(max_stars), float(default_sigma_arcsec), scale, _G_GRID, _U_GRID)
    return ladder_from(ladder, float(est) / float(default_sigma_arcsec))


__all__ = ["MIN_STARS", "frame_sigma_arcsec", "ladder_for_blobs", "ladder_from", "star_sigma_arcsec", "trail_length_px"]
