"""Background and noise of real frames: star-free tiles, a robust plane, and photon transfer.

A frame's pixels away from every detection (:func:`star_mask`) are cut into square tiles; each tile
gives a robust level and variance (:func:`tile_statistics`: 3σ-clipped mean and variance, the
variance corrected for the clip). The levels give the background plane of the frame
(:func:`fit_plane`); the variances against the levels, over all tiles of all frames, give the photon
transfer curve ``var = a + b · mean`` (ADU², ADU), whose slope is ``1 / gain_e_per_adu`` and whose
intercept is ``read_noise_e² / gain² - bias_adu / gain`` (:func:`photon_transfer`). Bias and read
noise enter only through that intercept: any pair on it reproduces every level's variance.
Pixel convention (docs/architecture.md): ``image[y, x]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: variance of a unit Gaussian under iterated 3σ clipping, at its fixed point (the clip at 3 × the
#: clipped σ itself): s² = 1 - 2k φ(k)/(2Φ(k) - 1), k = 3s; the clipped variance is divided by it
CLIP3_VARIANCE = 0.969922


def star_mask(shape, x_px, y_px, radius_px: float) -> np.ndarray:
    """(H, W) bool: True within ``radius_px`` of any of the points (stars, rejected candidates)."""
    h, w = shape
    mask = np.zeros((h, w), bool)
    r = int(np.ceil(radius_px))
    x = np.round(np.asarray(x_px, float)).astype(int)
    y = np.round(np.asarray(y_px, float)).astype(int)
    keep = (x >= -r) & (x < w + r) & (y >= -r) & (y < h + r)
    x, y = x[keep], y[keep]
    dy, dx = np.mgrid[-r : r + 1, -r : r + 1]
    disk = dx * dx + dy * dy <= radius_px * radius_px
    for ox, oy in zip(dx[disk], dy[disk]):
        xx, yy = x + ox, y + oy
        ok = (xx >= 0) & (xx < w) & (yy >= 0) & (yy < h)
        mask[yy[ok], xx[ok]] = True
    return mask


@dataclass(frozen=True)
class TileStats:
    """Robust statistics of a frame's star-free tiles (all arrays (K,)).

    ``x_px``, ``y_px``: tile centres; ``mean_adu``: 3σ-clipped mean; ``var_adu2``: clipped variance
    / :data:`CLIP3_VARIANCE`; ``n``: pixels used; ``zero_fraction``: pixels at 0 ADU (a clipped,
    dark-subtracted background); ``full_fraction``: pixels at the file's full scale.
    """

    x_px: np.ndarray
    y_px: np.ndarray
    mean_adu: np.ndarray
    var_adu2: np.ndarray
    n: np.ndarray
    zero_fraction: np.ndarray


def _clipped(vals: np.ndarray, n_fitted: int = 1, n_iter: int = 10) -> tuple[float, float, int]:
    """Iterated 3σ-clipped mean and variance (``n_fitted`` terms already fitted to ``vals``: the
    variance's degrees of freedom), the variance corrected for the clip."""
    m, s = float(np.median(vals)), float(np.std(vals))
    keep = vals
    for _ in range(n_iter):
        keep = vals[np.abs(vals - m) <= 3.0 * max(s, 1e-9)]
        if keep.size < 8:
            break
        m_new = float(keep.mean())
        s_new = float(np.sqrt(np.sum((keep - m_new) ** 2) / max(keep.size - n_fitted, 1)))
        if abs(m_new - m) < 1e-7 * (1 + abs(m)) and abs(s_new - s) < 1e-7 * (1 + s):
            break
        m, s = m_new, s_new
    return m, s * s / CLIP3_VARIANCE, int(keep.size)


def tile_statistics(image, mask, tile_px: int = 32, min_free_fraction: float = 0.7) -> TileStats:
    """Clipped mean and variance of each ``tile_px`` square tile with ≥ ``min_free_fraction`` star-free pixels.

    The tile's own linear trend is removed before the variance (a gradient does not inflate it).
    """
    img = np.asarray(image, float)
    h, w = img.shape
    out = {k: [] for k in ("x", "y", "m", "v", "n", "z")}
    t = int(tile_px)
    yy, xx = np.mgrid[0:t, 0:t].astype(float)
    for y0 in range(0, h - t + 1, t):
        for x0 in range(0, w - t + 1, t):
            free = ~mask[y0 : y0 + t, x0 : x0 + t]
            if free.mean() < min_free_fraction:
                continue
            vals = img[y0 : y0 + t, x0 : x0 + t][free]
            a = np.column_stack([np.ones(vals.size), xx[free] - t / 2, yy[free] - t / 2])
            coef, *_ = np.linalg.lstsq(a, vals, rcond=None)
            resid = vals - a[:, 1:] @ coef[1:]
            m, v, n = _clipped(resid, n_fitted=3)
            out["x"].append(x0 + (t - 1) / 2)
            out["y"].append(y0 + (t - 1) / 2)
            out["m"].append(m)
            out["v"].append(v)
            out["n"].append(n)
            out["z"].append(float(np.mean(vals <= 0)))
    a = {k: np.asarray(v, float) for k, v in out.items()}
    return TileStats(a["x"], a["y"], a["m"], a["v"], a["n"].astype(int), a["z"])


def noise_correlation(image, mask, tile_px: int = 32, min_free_fraction: float = 0.95) -> float:
    """Median over star-free tiles of ``4 · var(2×2 binned means) / var(pixels)``: 1 for white noise.

    Above 1 the noise is correlated between neighbouring pixels (demosaiced colour, resampling,
    compression, smoothing), which raises the noise of a detection filter above what the per-pixel
    noise says; the twin's noise is white. NaN without such tiles.
    """
    img = np.asarray(image, float)
    h, w = img.shape
    t = int(tile_px) // 2 * 2
    ratios = []
    for y0 in range(0, h - t + 1, t):
        for x0 in range(0, w - t + 1, t):
            if (~mask[y0 : y0 + t, x0 : x0 + t]).mean() < min_free_fraction:
                continue
            a = img[y0 : y0 + t, x0 : x0 + t]
            a = a - a.mean(axis=0, keepdims=True) - a.mean(axis=1, keepdims=True) + a.mean()  # row/column trends
            v1 = float(a.var())
            b = a.reshape(t // 2, 2, t // 2, 2).mean(axis=(1, 3))
            if v1 > 0:
                ratios.append(4.0 * float(b.var()) / v1)
    # the row and column means removed take ((t-1)/t)² of the pixels' variance and ((t/2-1)/(t/2))² of the bins'
    dof = ((t - 1) / t) ** 2 / ((t / 2 - 1) / (t / 2)) ** 2
    return float(np.median(ratios) * dof) if ratios else float("nan")


def block_variances(image, mask, m: int = 3, tile_px: int = 30, min_free_fraction: float = 0.95):
    """Per star-free tile: ``(var(m×m block means), var(pixels))`` (ADU², two (K,) arrays).

    Each tile (side ``tile_px``, a multiple of ``m``; ≥ ``min_free_fraction`` of its pixels
    star-free) has its row and column means removed first (a gradient or banding does not count as
    correlation); :func:`startrack.app.twin.correlation.tile_model_ratio` is the renderer's model
    measured the same way.
    """
    img = np.asarray(image, float)
    h, w = img.shape
    m = int(m)
    t = int(tile_px) // m * m
    nb = t // m
    vb, vp = [], []
    for y0 in range(0, h - t + 1, t):
        for x0 in range(0, w - t + 1, t):
            if (~mask[y0 : y0 + t, x0 : x0 + t]).mean() < min_free_fraction:
                continue
            a = img[y0 : y0 + t, x0 : x0 + t]
            a = a - a.mean(axis=0, keepdims=True) - a.mean(axis=1, keepdims=True) + a.mean()
            v1 = float(a.var())
            if v1 > 0:
                vp.append(v1)
                vb.append(float(a.reshape(nb, m, nb, m).mean(axis=(1, 3)).var()))
    return np.asarray(vb, float), np.asarray(vp, float)


def median_block_ratio(image, mask, m: int = 3, tile_px: int = 30) -> tuple[float, float, int]:
    """``(R_m, its 1σ, tiles)``: ``R_m = m² · Σ var(block means) / Σ var(pixels)`` over the tiles of
    :func:`block_variances` (1 for white noise without the tiles' detrending), tiles whose own ratio
    is more than 5 robust σ from the median (a faint star left in) left out; σ from the tiles'
    scatter. (NaN, NaN, 0) without tiles.
    """
    vb, vp = block_variances(image, mask, m, tile_px)
    if vp.size == 0:
        return float("nan"), float("nan"), 0
    r = m * m * vb / vp
    med = float(np.median(r))
    sd = 1.4826 * float(np.median(np.abs(r - med)))
    keep = np.abs(r - med) <= 5.0 * sd + 1e-12
    ratio = m * m * float(vb[keep].sum() / vp[keep].sum())
    sigma = float(np.std(r[keep])) / np.sqrt(keep.sum()) if keep.sum() > 1 else float("nan")
    return ratio, sigma, int(keep.sum())


def detection_noise(image, mask, filter_px: int = 3, tile_px: int = 32, min_free_fraction: float = 0.7) -> float:
    """The noise the centroider's detection sees: ``(p84.13 - p15.87) / 2`` of the ``filter_px`` box-filtered
    image's star-free pixels, per tile, median over tiles (ADU; NaN without tiles).

    The centroider thresholds the box-filtered image at its own robust spread (startrack.centroid), so
    this, not the per-pixel noise, sets how faint a detected star is: on frames whose noise is
    correlated, clipped at 0 or quantised to few ADU the two are not in the white-noise ratio
    ``1/filter_px``.
    """
    from scipy.ndimage import uniform_filter

    img = np.asarray(image, float)
    filt = uniform_filter(img, size=int(filter_px), mode="reflect")
    h, w = img.shape
    t = int(tile_px)
    out = []
    for y0 in range(0, h - t + 1, t):
        for x0 in range(0, w - t + 1, t):
            free = ~mask[y0 : y0 + t, x0 : x0 + t]
            if free.mean() < min_free_fraction:
                continue
            lo, hi = np.percentile(filt[y0 : y0 + t, x0 : x0 + t][free], [15.87, 84.13])
            out.append(0.5 * (hi - lo))
    return float(np.median(out)) if out else float("nan")


@dataclass(frozen=True)
class Plane:
    """A background plane ``level + sx · (x/(W-1) - ½) + sy · (y/(H-1) - ½)`` (ADU) with 1σ of each term."""

    level_adu: float
    slope_x_adu: float
    slope_y_adu: float
    sigma: tuple  # (level, slope_x, slope_y)
    rms_adu: float


def fit_plane(tiles: TileStats, width_px: int, height_px: int) -> Plane:
    """Robust (iteratively 3σ-clipped) least-squares plane through the tiles' levels."""
    u = tiles.x_px / (width_px - 1) - 0.5
    v = tiles.y_px / (height_px - 1) - 0.5
    a = np.column_stack([np.ones(u.size), u, v])
    y = tiles.mean_adu
    keep = np.ones(u.size, bool)
    coef = np.array([np.median(y), 0.0, 0.0])
    for _ in range(5):
        if keep.sum() < 4:
            break
        coef, *_ = np.linalg.lstsq(a[keep], y[keep], rcond=None)
        r = y - a @ coef
        s = 1.4826 * np.median(np.abs(r[keep] - np.median(r[keep]))) + 1e-9
        new = np.abs(r) <= 3.0 * s
        if np.array_equal(new, keep):
            break
        keep = new
    r = (y - a @ coef)[keep]
    dof = max(int(keep.sum()) - 3, 1)
    s2 = float(r @ r) / dof
    try:
        cov = np.linalg.inv(a[keep].T @ a[keep]) * s2
        sig = tuple(float(x) for x in np.sqrt(np.diag(cov)))
    except np.linalg.LinAlgError:
        sig = (np.nan, np.nan, np.nan)
    return Plane(float(coef[0]), float(coef[1]), float(coef[2]), sig, float(np.sqrt(s2)))


@dataclass(frozen=True)
class PhotonTransfer:
    """``var = intercept + slope · mean`` over tiles (ADU², ADU) with the covariance of the two terms.

    ``mean_span_adu``: the range of tile means the fit saw (a narrow span leaves the slope
    undetermined); ``n_tiles``: tiles used (after clipping).
    """

    intercept_adu2: float
    slope_adu: float
    cov: np.ndarray
    mean_span_adu: float
    n_tiles: int

    @property
    def sigma_slope(self) -> float:
        return float(np.sqrt(self.cov[1, 1]))

    @property
    def sigma_intercept(self) -> float:
        return float(np.sqrt(self.cov[0, 0]))

    def variance_at(self, mean_adu) -> np.ndarray:
        return self.intercept_adu2 + self.slope_adu * np.asarray(mean_adu, float)


def photon_transfer(mean_adu, var_adu2, n) -> PhotonTransfer:
    """Weighted, clipped straight-line fit of tile variances against tile means.

    A variance estimated from ``n`` Gaussian pixels has relative 1σ ``√(2/(n-1))``: the weights;
    tiles more than 4σ from the line (faint stars, hot pixels left in) are dropped and the fit
    repeated; the covariance is scaled by the reduced χ² when it exceeds 1.
    """
    m = np.asarray(mean_adu, float)
    v = np.asarray(var_adu2, float)
    nn = np.maximum(np.asarray(n, float), 9.0)
    ok = np.isfinite(m) & np.isfinite(v) & (v > 0)
    if ok.sum() < 3:
        raise ValueError("photon transfer needs at least 3 star-free tiles")
    a = np.column_stack([np.ones(m.size), m])
    keep = ok.copy()
    coef = np.array([np.median(v[ok]), 0.0])
    cov = np.full((2, 2), np.nan)
    for _ in range(6):
        model = np.maximum(a @ coef, 1e-12)
        sig = model * np.sqrt(2.0 / (nn - 1.0))
        w = np.where(keep, 1.0 / sig**2, 0.0)
        aw = a * w[:, None]
        normal = a.T @ aw
        coef = np.linalg.lstsq(normal, aw.T @ v, rcond=None)[0]
        r = (v - a @ coef) / sig
        new = ok & (np.abs(r) <= 4.0)
        chi2 = float(np.sum(r[keep] ** 2)) / max(int(keep.sum()) - 2, 1)
        try:
            cov = np.linalg.inv(normal) * max(chi2, 1.0)
        except np.linalg.LinAlgError:
            cov = np.full((2, 2), np.inf)
        if np.array_equal(new, keep) or new.sum() < 3:
            break
        keep = new
    span = float(np.ptp(m[keep])) if keep.any() else 0.0
    return PhotonTransfer(float(coef[0]), float(coef[1]), cov, span, int(keep.sum()))


__all__ = [
    "noise_correlation",
    "block_variances",
    "detection_noise",
    "median_block_ratio",
    "star_mask",
    "TileStats",
    "tile_statistics",
    "Plane",
    "fit_plane",
    "PhotonTransfer",
    "photon_transfer",
]
