"""The stars' concentration: the share of a star's light that falls in the detection's 3×3 box.

The centroider detects a star where its 3×3 box mean crosses the threshold (startrack.centroid.detect),
so how deep a frame detects is set by the stars' flux *and* by how much of it a 3×3 box holds. For an
identified star at its centroid::

    c = (Σ 3×3 box − 9 b) / (Σ_{r ≤ R} − n_R b),    b = mean of the annulus R + 2 ≤ r ≤ R + 6

(pixels of the reader's image, ADU; R the aperture radius of the real frame, used alike on its twin).
A round Gaussian of σ ≫ 1 px has c ≈ 9 / (2π σ²); trails and wings lower it, clipping at 0 (which
cuts a faint star's wings from the aperture) raises it. The detection's signal itself, against the
star's catalogue magnitude, is the box magnitude ``−2.5 log10(Σ 3×3 box − 9 b) − Hp``: where the
centroider's own σ, the windowed second moments of the brightest stars, does not describe the stars
near the detection limit (trailed frames: feb16's bright stars are flat-topped blobs whose windowed
moments read σ 1.2 px, while its faint stars spread their light as ~10 px discs: c ≈ 0.15 against a
σ 1.1 px Gaussian's 0.55), the twin's PSF σ is moved until its stars' median box magnitude is the real
frames' (:func:`startrack.app.twin.matching.match_box_magnitude`).
"""

from __future__ import annotations

import numpy as np

#: the aperture radius is 3 × the stars' trailed size σ (px), within these bounds
APERTURE_MIN_PX = 6
APERTURE_MAX_PX = 15
#: stars with a detection closer than the annulus's outer edge + this (px) are not used
ISOLATION_MARGIN_PX = 2.0


def aperture_radius_px(sigma_px, length_px=None) -> int:
    """R: 3 × the median trailed size ``√(σ² + L²/12)`` (px) of the stars (``sigma_px``, ``length_px`` (N,)),
    rounded up and clipped to [APERTURE_MIN_PX, APERTURE_MAX_PX]."""
    s = np.asarray(sigma_px, float)
    L = np.zeros_like(s) if length_px is None else np.asarray(length_px, float)
    size = np.sqrt(s**2 + L**2 / 12.0)
    size = size[np.isfinite(size)]
    med = float(np.median(size)) if size.size else 1.0
    return int(np.clip(np.ceil(3.0 * med), APERTURE_MIN_PX, APERTURE_MAX_PX))


def isolated(x_px, y_px, all_x_px, all_y_px, radius_px: int) -> np.ndarray:
    """(N,) bool: no other detection (``all_x_px``, ``all_y_px``) within the annulus's outer edge + margin."""
    x, y = np.asarray(x_px, float), np.asarray(y_px, float)
    ax, ay = np.asarray(all_x_px, float), np.asarray(all_y_px, float)
    if x.size == 0 or ax.size == 0:
        return np.ones(x.size, bool)
    d = np.hypot(x[:, None] - ax[None, :], y[:, None] - ay[None, :])
    d[d < 0.5] = np.inf  # the star itself
    return d.min(axis=1) > radius_px + 6 + ISOLATION_MARGIN_PX


def star_stamps(image, x_px, y_px, radius_px: int):
    """``(n, rr, ann, stamps)``: the number of stars, the stamp's radii (px) about its centre pixel, the
    background annulus (R + 2 … R + 6 px) and the ``(k, stamp)`` of each star at (x, y) (px, rounded) whose
    annulus lies inside the image (colour images averaged to grey)."""
    img = np.asarray(image, float)
    if img.ndim == 3:
        img = img.mean(axis=2)
    h, w = img.shape
    R = int(radius_px)
    half = R + 6
    yy, xx = np.mgrid[-half : half + 1, -half : half + 1]
    rr = np.hypot(xx, yy)
    ann = (rr >= R + 2) & (rr <= R + 6)
    xi = np.round(np.asarray(x_px, float)).astype(np.int64)
    yi = np.round(np.asarray(y_px, float)).astype(np.int64)
    inside = (xi >= half) & (xi < w - half) & (yi >= half) & (yi < h - half)
    stamps = (
        (k, img[yi[k] - half : yi[k] + half + 1, xi[k] - half : xi[k] + half + 1]) for k in np.flatnonzero(inside)
    )
    return xi.size, rr, ann, stamps


def box_and_aperture(image, x_px, y_px, radius_px: int) -> tuple[np.ndarray, np.ndarray]:
    """(N,) each: the 3×3 box's and the aperture's (r ≤ R) sums at (x, y) (px) less the annulus mean
    (module docstring), ADU; NaN where the annulus leaves the image."""
    n, rr, ann, stamps = star_stamps(image, x_px, y_px, radius_px)
    ap = rr <= int(radius_px)
    half = rr.shape[0] // 2
    box, flux = np.full(n, np.nan), np.full(n, np.nan)
    for k, s in stamps:
        b = float(s[ann].mean())
        flux[k] = float(s[ap].sum()) - b * int(ap.sum())
        box[k] = float(s[half - 1 : half + 2, half - 1 : half + 2].sum()) - 9.0 * b
    return box, flux


def star_concentration(image, x_px, y_px, radius_px: int) -> np.ndarray:
    """(N,) c of the module docstring at (x, y) (px); NaN where the annulus leaves the image or the flux ≤ 0."""
    box, flux = box_and_aperture(image, x_px, y_px, radius_px)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(flux > 0, box / flux, np.nan)


def box_magnitude(image, x_px, y_px, radius_px: int, hp_mag) -> np.ndarray:
    """(N,) ``-2.5 log10(3×3 box sum) − Hp``: the detection's signal against the catalogue magnitude (mag,
    NaN where the box sum ≤ 0 or off the image)."""
    box, _ = box_and_aperture(image, x_px, y_px, radius_px)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(box > 0, -2.5 * np.log10(box), np.nan) - np.asarray(hp_mag, float)


def truth_matched(cents, truth: dict, radius_px: float = 2.0, with_hip: bool = False):
    """``(matched, mag)`` (N,) each: centroids within ``radius_px`` of a rendered catalogue star (its trail's
    half length added on a trailed frame), not of a false star, and that star's catalogue magnitude (NaN
    where unmatched); ``truth`` a render's truth dict. With ``with_hip`` also its HIP (-1 where unmatched)."""
    stars = truth.get("stars") or []
    n = len(cents)
    if not stars or n == 0:
        none = (np.zeros(n, bool), np.full(n, np.nan))
        return (*none, np.full(n, -1, np.int64)) if with_hip else none
    sx = np.array([s["x"] for s in stars], float)
    sy = np.array([s["y"] for s in stars], float)
    mag = np.array([s["mag"] for s in stars], float)
    half = np.array([_half_trail_px(s) for s in stars])
    cx, cy = np.asarray(cents.x, float), np.asarray(cents.y, float)
    d = np.hypot(cx[:, None] - sx[None, :], cy[:, None] - sy[None, :]) - half[None, :]
    j = np.argmin(d, axis=1)
    ok = d[np.arange(n), j] <= radius_px
    if with_hip:
        hip = np.array([int(s["hip"]) for s in stars], np.int64)
        return ok, np.where(ok, mag[j], np.nan), np.where(ok, hip[j], -1)
    return ok, np.where(ok, mag[j], np.nan)


def _half_trail_px(star: dict) -> float:
    t = star.get("trail_px")
    if not t:
        return 0.0
    (x0, y0), (x1, y1) = t
    return 0.5 * float(np.hypot(x1 - x0, y1 - y0))


__all__ = [
    "APERTURE_MIN_PX",
    "APERTURE_MAX_PX",
    "aperture_radius_px",
    "isolated",
    "box_and_aperture",
    "star_concentration",
    "box_magnitude",
    "truth_matched",
]
