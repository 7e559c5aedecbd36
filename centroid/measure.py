"""Per-star measurements on small windows: stamps, windowed centroids, moments.

Everything here is vectorised over stars: windows are (N, 2r+1, 2r+1)
stacks cut around integer pixel positions, with a validity mask for the
pixels that fall outside the image. Window coordinates are relative to the
window's centre pixel.
"""

from __future__ import annotations

import numpy as np

from startrack.compiled import njit


def cut_windows(image: np.ndarray, x_px: np.ndarray, y_px: np.ndarray, radius_px: int):
    """Cut (N, 2r+1, 2r+1) windows centred on integer pixels ``(x_px, y_px)``.

    Returns
    -------
    windows : (N, m, m) float32
        Pixel values; outside the image the nearest edge pixel is repeated.
    valid : (N, m, m) bool
        True for pixels inside the image.
    """
    return _cut_kernel(
        np.ascontiguousarray(image),
        np.asarray(x_px, np.int64).reshape(-1),
        np.asarray(y_px, np.int64).reshape(-1),
        int(radius_px),
    )


@njit(cache=True, nogil=True)
def _cut_kernel(image, xs, ys, r):  # pragma: no cover - compiled
    h, w = image.shape
    m = 2 * r + 1
    win = np.empty((xs.size, m, m), image.dtype)
    valid = np.empty((xs.size, m, m), np.bool_)
    for i in range(xs.size):
        x0, y0 = xs[i] - r, ys[i] - r
        if x0 >= 0 and y0 >= 0 and x0 + m <= w and y0 + m <= h:  # inside the image: plain copies
            for a in range(m):
                for b in range(m):
                    win[i, a, b] = image[y0 + a, x0 + b]
                    valid[i, a, b] = True
            continue
        for a in range(m):
            yy = ys[i] + a - r
            vy = 0 <= yy < h
            yc = min(max(yy, 0), h - 1)
            for b in range(m):
                xx = xs[i] + b - r
                win[i, a, b] = image[yc, min(max(xx, 0), w - 1)]
                valid[i, a, b] = vy and 0 <= xx < w
    return win, valid


def centre_crop(windows: np.ndarray, radius_px: int) -> np.ndarray:
    """The central (2r+1)² part of a stack of larger windows."""
    big = (windows.shape[-1] - 1) // 2
    if radius_px > big:
        raise ValueError(f"crop radius {radius_px} larger than the window radius {big}")
    s = slice(big - radius_px, big + radius_px + 1)
    return windows[..., s, s]


def peak_fraction(stamps: np.ndarray, valid: np.ndarray):
    """Sharpness of the brightest pixel near the window centre.

    Finds the brightest valid pixel in the central 3×3 and returns its value
    divided by the sum over the 3×3 around it (background-subtracted
    ``stamps``), with that pixel's offset. A hot pixel or cosmic-ray hit gives
    a fraction near 1; a pixel-integrated Gaussian of σ = 1 px gives at most
    0.2, of σ = 0.5 px about 0.47.

    Returns (fraction (N,), dx (N,) int, dy (N,) int).
    """
    n, m, _ = stamps.shape
    c = (m - 1) // 2
    if c < 2:
        raise ValueError("peak_fraction needs windows of radius >= 2")
    s = np.where(valid, stamps, -np.inf)
    core = s[:, c - 1 : c + 2, c - 1 : c + 2].reshape(n, 9)
    k = np.argmax(core, axis=1)
    dy, dx = k // 3 - 1, k % 3 - 1
    z = np.where(valid, stamps, 0.0)
    iy = (c + dy)[:, None] + np.arange(-1, 2)[None, :]
    ix = (c + dx)[:, None] + np.arange(-1, 2)[None, :]
    nine = z[np.arange(n)[:, None, None], iy[:, :, None], ix[:, None, :]]
    total = nine.sum(axis=(1, 2))
    peak = nine[:, 1, 1]
    frac = np.where(total > 0, peak / np.where(total > 0, total, 1.0), 1.0)
    return frac, dx, dy


def windowed_centroid(
    stamps: np.ndarray,
    valid: np.ndarray,
    start_x: np.ndarray,
    start_y: np.ndarray,
    sigma_px: float,
    n_iter: int = 15,
    tol_px: float = 1e-4,
):
    """Iterated Gaussian-windowed centroid (as SExtractor's XWIN/YWIN).

    The centre is the point where the first moment of ``w·I`` vanishes, ``w`` a
    circular Gaussian of ``sigma_px`` centred on the estimate; for a
    Gaussian PSF of the same width the estimate reaches the Cramér–Rao bound
    and a constant background residual does not bias it. ``stamps`` are
    background-subtracted; coordinates relative to the window centre. Each
    step is ``2·Σ w·I·(x − x̂) / Σ w·I`` (exact for a Gaussian PSF matching the
    window), clipped to ±1 px; a star stops when its step is below ``tol_px``.

    Returns (x (N,), y (N,), ok (N,) bool, sum_wI (N,)).
    """
    n, m, _ = stamps.shape
    z = np.ascontiguousarray(np.where(valid, stamps, 0.0), dtype=np.float64)
    x = np.array(start_x, np.float64, copy=True)
    y = np.array(start_y, np.float64, copy=True)
    ok = np.ones(n, np.bool_)
    swi = np.zeros(n)
    c = (m - 1) // 2
    _windowed_centroid_kernel(
        z, x, y, ok, swi, 0.5 / (sigma_px * sigma_px), max(c - 1.0, 0.5), int(n_iter), float(tol_px)
    )
    return x, y, ok, swi


@njit(cache=True, nogil=True)
def _windowed_centroid_kernel(z, x, y, ok, swi, inv2s2, lim, n_iter, tol):  # pragma: no cover - compiled
    n, m, _ = z.shape
    c = (m - 1) // 2
    wx = np.empty(m)
    wy = np.empty(m)
    for i in range(n):
        for _ in range(n_iter):
            for k in range(m):
                d = k - c - x[i]
                wx[k] = np.exp(-d * d * inv2s2)
                d = k - c - y[i]
                wy[k] = np.exp(-d * d * inv2s2)
            s = 0.0
            sx = 0.0
            sy = 0.0
            for r in range(m):
                dy = r - c - y[i]
                for q in range(m):
                    v = z[i, r, q] * wy[r] * wx[q]
                    s += v
                    sx += v * (q - c - x[i])
                    sy += v * dy
            swi[i] = s
            if not s > 0:
                ok[i] = False
                break
            stx = min(max(2.0 * sx / s, -1.0), 1.0)
            sty = min(max(2.0 * sy / s, -1.0), 1.0)
            x[i] = min(max(x[i] + stx, -lim), lim)
            y[i] = min(max(y[i] + sty, -lim), lim)
            if abs(stx) < tol and abs(sty) < tol:
                break
        if abs(x[i]) >= lim or abs(y[i]) >= lim:
            ok[i] = False


def windowed_moments(stamps: np.ndarray, valid: np.ndarray, x: np.ndarray, y: np.ndarray, sigma_px: float):
    """Intrinsic second moments (Cxx, Cyy, Cxy) in px² from Gaussian-windowed moments.

    With a Gaussian window of covariance s²·I, a Gaussian source of covariance C
    gives windowed moments M with M⁻¹ = C⁻¹ + I/s²; this inverts that relation.
    Where the inversion is not positive definite (noise), NaN is returned.
    """
    s2 = sigma_px * sigma_px
    mxx, myy, mxy = _windowed_second_moments(
        np.ascontiguousarray(stamps),
        np.ascontiguousarray(valid),
        np.asarray(x, np.float64),
        np.asarray(y, np.float64),
        0.5 / s2,
    )
    # invert M, subtract I/s², invert again
    det = mxx * myy - mxy * mxy
    with np.errstate(invalid="ignore", divide="ignore"):
        ixx = myy / det - 1.0 / s2
        iyy = mxx / det - 1.0 / s2
        ixy = -mxy / det
        det2 = ixx * iyy - ixy * ixy
        pd = (det > 0) & (mxx > 0) & (ixx > 0) & (iyy > 0) & (det2 > 0)
        cxx = np.where(pd, iyy / det2, np.nan)
        cyy = np.where(pd, ixx / det2, np.nan)
        cxy = np.where(pd, -ixy / det2, np.nan)
    return cxx, cyy, cxy


@njit(cache=True, nogil=True)
def _windowed_second_moments(stamps, valid, x, y, inv2s2):  # pragma: no cover - compiled
    """Gaussian-windowed second moments (Mxx, Myy, Mxy) about (x, y); NaN where the windowed sum is not > 0."""
    n, m, _ = stamps.shape
    c = (m - 1) // 2
    mxx = np.empty(n)
    myy = np.empty(n)
    mxy = np.empty(n)
    wx = np.empty(m)
    wy = np.empty(m)
    for i in range(n):
        for k in range(m):
            d = k - c - x[i]
            wx[k] = np.exp(-d * d * inv2s2)
            d = k - c - y[i]
            wy[k] = np.exp(-d * d * inv2s2)
        s = 0.0
        sxx = 0.0
        syy = 0.0
        sxy = 0.0
        for r in range(m):
            dy = r - c - y[i]
            for q in range(m):
                if valid[i, r, q]:
                    v = float(stamps[i, r, q]) * wy[r] * wx[q]
                    dx = q - c - x[i]
                    s += v
                    sxx += v * dx * dx
                    syy += v * dy * dy
                    sxy += v * dy * dx
        if s > 0:
            mxx[i], myy[i], mxy[i] = sxx / s, syy / s, sxy / s
        else:
            mxx[i], myy[i], mxy[i] = np.nan, np.nan, np.nan
    return mxx, myy, mxy


@njit(cache=True, nogil=True)
def _component_sums_kernel(img, xs, ys, labels, use, base, n_lab):  # pragma: no cover - compiled
    sw = np.zeros(n_lab)
    sx = np.zeros(n_lab)
    sy = np.zeros(n_lab)
    for i in range(labels.size):
        lab = labels[i]
        if use[lab]:
            v = float(img[ys[i], xs[i]]) - base[lab]
            if not (v >= 0.0 or v != v):  # np.maximum(v, 0.0)
                v = 0.0
            sw[lab] += v
            sx[lab] += v * xs[i]
            sy[lab] += v * ys[i]
    return sw, sx, sy


def component_sums(img: np.ndarray, xs, ys, labels, use: np.ndarray, base: np.ndarray):
    """Per label (of ``use`` (n_lab,) bool): Σw, Σw·x, Σw·y over the pixels ``(xs, ys)`` of that label, with
    w = max(pixel − ``base[label]``, 0) in float64: ``np.bincount(labels, weights=...)`` in pixel order."""
    i32 = np.int32
    return _component_sums_kernel(
        np.ascontiguousarray(img),
        np.asarray(xs, i32),
        np.asarray(ys, i32),
        np.asarray(labels, i32),
        np.ascontiguousarray(use, np.bool_),
        np.ascontiguousarray(base, np.float64),
        int(use.size),
    )


def axis_sigmas(cxx, cyy, cxy):
    """Major and minor 1σ widths (px) of covariances (Cxx, Cyy, Cxy)."""
    tr = 0.5 * (cxx + cyy)
    d = np.sqrt(np.maximum(0.25 * (cxx - cyy) ** 2 + cxy * cxy, 0.0))
    return np.sqrt(np.maximum(tr + d, 0.0)), np.sqrt(np.maximum(tr - d, 0.0))


__all__ = [
    "component_sums",
    "cut_windows",
    "centre_crop",
    "peak_fraction",
    "windowed_centroid",
    "windowed_moments",
    "axis_sigmas",
]
