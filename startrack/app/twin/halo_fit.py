"""The PSF's wings from the real stars' stacked profiles: a core Gaussian plus a broad halo Gaussian.

For each isolated identified star (the stars of :mod:`startrack.app.twin.concentration`), the light
inside radius r (px) of its centroid less the annulus background, over the light inside the aperture
radius R, is its encircled-energy profile ``e(r)`` at r = 1 … R (:func:`encircled_profiles`). The
stack (the median over stars of each ``e(r)``) is fitted (:func:`fit_halo`) by the profile of
pixel-integrated ``(1 − h) G(σ_core) + h G(σ_halo)`` measured alike (:func:`model_profile`; on trailed
frames trailed over the stars' median trail length, which ``[motion]`` renders, not the halo). A single Gaussian
(h = 0) is the stack's fit too; the halo is kept when it lowers the stack's squared residual by more than
:data:`MIN_GAIN` and holds at least :data:`MIN_FRACTION` of the light, else h = 0 is reported.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from startrack.app.twin.concentration import star_stamps

#: a halo must lower the stacked profile's sum of squared residuals by this factor over one Gaussian
MIN_GAIN = 2.0
#: and hold at least this share of the light
MIN_FRACTION = 0.03


def encircled_profiles(image, x_px, y_px, radius_px: int) -> np.ndarray:
    """(N, R) ``e(r)`` at r = 1 … R px of the stars at (x, y) (px): the background-subtracted light within r
    over that within R (the annulus R + 2 … R + 6 px gives the background); NaN rows off the image."""
    R = int(radius_px)
    n, rr, ann, stamps = star_stamps(image, x_px, y_px, R)
    masks = np.stack([rr <= r for r in range(1, R + 1)])  # (R, S, S)
    counts = masks.sum(axis=(1, 2))
    out = np.full((n, R), np.nan)
    for k, s in stamps:
        e = np.einsum("rij,ij->r", masks, s) - float(s[ann].mean()) * counts
        if e[-1] > 0:
            out[k] = e / e[-1]
    return out


_OFFSETS = (np.arange(3) + 0.5) / 3 - 0.5  # sub-pixel star positions the model averages over


def _encircled(stamp, radius_px: int) -> np.ndarray:
    """(..., R) light within r = 1 … R px of the stamp's centre pixel over that within R ((..., S, S) stamps)."""
    half = stamp.shape[-1] // 2
    yy, xx = np.mgrid[-half : half + 1, -half : half + 1]
    rr = np.hypot(xx, yy)
    e = np.stack([(stamp * (rr <= r)).sum(axis=(-2, -1)) for r in range(1, int(radius_px) + 1)], axis=-1)
    return e / e[..., -1:]


def model_profile(radius_px: int, s_core_px: float, fraction: float, s_halo_px: float, trail_px: float = 0.0):
    """(R,) ``e(r)`` (as :func:`encircled_profiles` measures it) of pixel-integrated ``(1 − h) G(s_core) + h
    G(s_halo)`` trailed over ``trail_px`` along x, averaged over 3×3 sub-pixel positions."""
    from startrack.render.psf import pixel_fractions_1d

    R = int(radius_px)
    half = R + 1
    steps = max(1, int(np.ceil(float(trail_px) / 0.3)))
    along = ((np.arange(steps) + 0.5) / steps - 0.5) * float(trail_px)
    cx = (_OFFSETS[:, None] + along[None, :]).ravel()  # (3·K,)
    first = np.full(cx.size, -half)
    first3 = np.full(3, -half)
    stamp = 0.0
    for s, w in ((s_core_px, 1.0 - fraction), (s_halo_px, fraction)):
        if w <= 0:
            continue
        wx = pixel_fractions_1d(cx, first, 2 * half + 1, s).reshape(3, steps, -1).mean(axis=1)  # (3, S)
        wy = pixel_fractions_1d(_OFFSETS, first3, 2 * half + 1, s)  # (3, S)
        stamp = stamp + w * (wy[:, None, :, None] * wx[None, :, None, :]).mean(axis=(0, 1))
    return _encircled(stamp, R)


@dataclass(frozen=True)
class HaloFit:
    """The stacked profile's fit: core σ (px, the PSF's own: pixel and trail taken out), halo share and σ (px)."""

    sigma_core_px: float
    fraction: float
    sigma_halo_px: float
    n_stars: int
    rss_one: float  # sum of squared residuals of one Gaussian
    rss_two: float  # and of core + halo
    kept: bool  # the halo passes MIN_GAIN and MIN_FRACTION


def _fit(e, R: int, trail_px: float, with_halo: bool):
    from scipy.optimize import least_squares

    if not with_halo:
        sol = least_squares(lambda p: model_profile(R, np.exp(p[0]), 0.0, 1.0, trail_px) - e, [0.0])
        return float(np.exp(sol.x[0])), 0.0, float("nan"), 2 * sol.cost

    def unpack(p):
        return np.exp(p[0]), 1 / (1 + np.exp(-p[1])), float(np.exp(p[0]) + np.exp(p[2]))

    best = None
    for h0 in (-1.5, 1.0):
        for w0 in (0.0, 1.0):
            sol = least_squares(lambda p: model_profile(R, *unpack(p), trail_px) - e, [np.log(0.8), h0, w0])
            if best is None or sol.cost < best.cost:
                best = sol
    sc, h, sh = unpack(best.x)
    return float(sc), float(h), sh, 2 * best.cost


def fit_halo(profiles, trail_px: float = 0.0) -> HaloFit | None:
    """Fit the stack of ``profiles`` ((N, R) :func:`encircled_profiles` of one aperture R); ``trail_px`` the
    stars' median trail length (px). None with fewer than 5 stars or R < 3."""
    p = np.asarray(profiles, float)
    p = p[np.all(np.isfinite(p), axis=1)] if p.ndim == 2 else np.zeros((0, 0))
    if p.shape[0] < 5 or p.shape[1] < 3:
        return None
    R = p.shape[1]
    e = np.median(p, axis=0)
    s1, _, _, rss1 = _fit(e, R, trail_px, False)
    sc, h, sh, rss2 = _fit(e, R, trail_px, True)
    kept = bool(rss2 * MIN_GAIN < rss1 and h >= MIN_FRACTION)
    if not kept:
        sc, h, sh = s1, 0.0, float("nan")
    return HaloFit(sc, h, sh, int(p.shape[0]), float(rss1), float(rss2), kept)


def stacked_halo(frames) -> HaloFit | None:
    """:func:`fit_halo` of the frames' stars at the most common aperture radius (their ``profile`` and
    ``concentration_radius_px``), with their trails' median length (:class:`~startrack.app.twin.trail.TrailFits`)."""
    got = [f for f in frames if getattr(f, "profile", None) is not None and np.size(f.profile)]
    if not got:
        return None
    radii = np.array([f.concentration_radius_px for f in got])
    R = int(np.bincount(radii).argmax())
    prof = np.concatenate([f.profile for f in got if f.concentration_radius_px == R])
    lengths = [f.trail.length_px[f.trail.ok] for f in got if f.trail is not None and f.trail.ok.any()]
    trail = float(np.median(np.concatenate(lengths))) if lengths else 0.0
    return fit_halo(prof, trail)


__all__ = ["encircled_profiles", "model_profile", "fit_halo", "stacked_halo", "HaloFit", "MIN_GAIN", "MIN_FRACTION"]
