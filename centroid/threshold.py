"""The detection threshold map: ``k_sigma`` times the noise of the smoothed image above its background.

Stage 2 of :func:`startrack.centroid.extract_centroids` (with :mod:`startrack.centroid.detect`): the map
as a full (H, W) array (:func:`threshold_map`) or in separable form evaluated one row at a time
(:func:`threshold_rows`, :class:`ThresholdRows`); near the image border the reflected box mean's
noise is larger, and the threshold with it. Pixel convention of docs/architecture.md: ``image[y, x]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from startrack.centroid.background import BackgroundMap


@lru_cache(maxsize=32)
def _border_noise_factor(n_px: int, filter_px: int) -> np.ndarray:
    """Noise of a reflected-border box mean relative to the interior, for the first ``r`` pixels of an axis.

    Cached per (n_px, filter_px); read-only.
    """
    r = filter_px // 2
    out = np.ones(min(r, n_px))
    for d in range(out.size):
        idx = np.arange(d - r, d + r + 1)
        idx = np.where(idx < 0, -idx - 1, idx)  # BORDER_REFLECT: fedcba|abcdef
        idx = np.minimum(idx, n_px - 1)
        counts = np.bincount(idx)
        out[d] = np.sqrt(np.sum(counts.astype(float) ** 2) / filter_px)
    out.setflags(write=False)
    return out


def _raise_border_threshold(thr, bg, noise_f, k_sigma, filter_px) -> None:
    """Raise the detection threshold near the border, where the box mean of reflected pixels is noisier.

    Reflection counts border pixels more than once, so the smoothed noise there is
    up to 1.7× (corner, 3×3 box) the interior's. ``thr`` is corrected in place, with
    the largest noise of the cells along each border (conservative, and cheap).
    """
    h, w = thr.shape
    fy = _border_noise_factor(h, filter_px)
    fx = _border_noise_factor(w, filter_px)
    kn = np.float32(k_sigma)
    top, bottom = kn * float(noise_f[0].max()), kn * float(noise_f[-1].max())
    left, right = kn * float(noise_f[:, 0].max()), kn * float(noise_f[:, -1].max())
    for d in range(fy.size):  # rows (corners get the product of both factors below)
        thr[d, :] += np.float32((fy[d] - 1.0) * top)
        thr[h - 1 - d, :] += np.float32((fy[d] - 1.0) * bottom)
    for d in range(fx.size):
        thr[:, d] += np.float32((fx[d] - 1.0) * left)
        thr[:, w - 1 - d] += np.float32((fx[d] - 1.0) * right)
    for dy in range(fy.size):
        for dx in range(fx.size):
            extra = np.float32((fy[dy] * fx[dx] - fy[dy] - fx[dx] + 1.0) * max(top, bottom, left, right))
            thr[dy, dx] += extra
            thr[dy, w - 1 - dx] += extra
            thr[h - 1 - dy, dx] += extra
            thr[h - 1 - dy, w - 1 - dx] += extra


def threshold_map(bg: BackgroundMap, noise_f: np.ndarray, k_sigma: float, filter_px: int) -> np.ndarray:
    """(H, W) float32 detection threshold in ADU: background + ``k_sigma``·σ of the smoothed image.

    Parameters
    ----------
    bg : BackgroundMap
        Background level (of the smoothed image) on the cell grid.
    noise_f : (ny, nx) float32
        1σ noise of the smoothed image per cell in ADU.
    k_sigma : float
        Threshold in σ of the smoothed image.
    filter_px : int
        Side of the box filter (1 = no smoothing, no border correction).
    """
    import cv2

    h, w = bg.shape
    # the threshold map is held constant beyond the outer cell centres (a plain resize: cheaper than
    # extrapolating; a crossing there that is no star fails the SNR test with the extrapolated level)
    thr_grid = bg.level_adu + np.float32(k_sigma) * noise_f
    thr = (
        cv2.resize(thr_grid, (w, h), interpolation=cv2.INTER_LINEAR)
        if thr_grid.size > 1
        else np.full((h, w), thr_grid.flat[0], np.float32)
    )
    if filter_px > 1:
        _raise_border_threshold(thr, bg, noise_f, k_sigma, filter_px)
    return thr


@dataclass
class ThresholdRows:
    """The threshold map of :func:`threshold_map` in separable form, evaluated one row at a time.

    Row y of the map is ``(rows[i0[y]]·b0[y] + rows[i1[y]]·b1[y] + row_add[y]) + col_add``, plus
    ``corner[dy, dx]`` in the r×r blocks at the four corners (float32 throughout).

    Attributes
    ----------
    rows : (ny, W) float32
        The cell grid's rows interpolated along x (OpenCV's horizontal resize pass), in ADU.
    i0, i1 : (H,) int64; b0, b1 : (H,) float32
        The two grid rows and their weights of each image row (OpenCV's vertical pass).
    row_add : (H,) float32; col_add : (W,) float32; corner : (r, r) float32
        The border raise of :func:`_raise_border_threshold` (zeros without smoothing).
    """

    rows: np.ndarray
    i0: np.ndarray
    i1: np.ndarray
    b0: np.ndarray
    b1: np.ndarray
    row_add: np.ndarray
    col_add: np.ndarray
    corner: np.ndarray


@lru_cache(maxsize=16)
def _vertical_weights(ny: int, h: int):
    """(i0, i1, b0, b1) of OpenCV's linear resize from ``ny`` to ``h`` rows, read off a resized identity.

    Cached per (ny, h): not to be modified (writable: they go to a compiled kernel, whose signature holds
    writable arrays).
    """
    import cv2

    if ny == 1:
        z = np.zeros(h, np.int64)
        return z, z, np.ones(h, np.float32), np.zeros(h, np.float32)
    e = cv2.resize(np.eye(ny, dtype=np.float32), (ny, h), interpolation=cv2.INTER_LINEAR)
    i0 = np.argmax(e != 0, axis=1).astype(np.int64)
    i1 = np.minimum(i0 + 1, ny - 1)
    rows = np.arange(h)
    b0 = e[rows, i0]
    b1 = np.where(i1 > i0, e[rows, i1], 0.0).astype(np.float32)
    return i0, i1, b0, b1


def _border_adds(h: int, w: int, noise_f, k_sigma: float, filter_px: int):
    """(row_add (h,), col_add (w,), corner (r, r)) float32 of :func:`_raise_border_threshold` (needs h, w >= 2r)."""
    r = filter_px // 2
    row_add, col_add, corner = np.zeros(h, np.float32), np.zeros(w, np.float32), np.zeros((r, r), np.float32)
    if r == 0:
        return row_add, col_add, corner
    fy = _border_noise_factor(h, filter_px)
    fx = _border_noise_factor(w, filter_px)
    kn = np.float32(k_sigma)
    top, bottom = kn * float(noise_f[0].max()), kn * float(noise_f[-1].max())
    left, right = kn * float(noise_f[:, 0].max()), kn * float(noise_f[:, -1].max())
    for d in range(r):
        row_add[d] = np.float32((fy[d] - 1.0) * top)
        row_add[h - 1 - d] = np.float32((fy[d] - 1.0) * bottom)
        col_add[d] = np.float32((fx[d] - 1.0) * left)
        col_add[w - 1 - d] = np.float32((fx[d] - 1.0) * right)
    for dy in range(r):
        for dx in range(r):
            corner[dy, dx] = np.float32((fy[dy] * fx[dx] - fy[dy] - fx[dx] + 1.0) * max(top, bottom, left, right))
    return row_add, col_add, corner


def threshold_rows(bg: BackgroundMap, noise_f: np.ndarray, k_sigma: float, filter_px: int) -> ThresholdRows | None:
    """:func:`threshold_map` in separable form (:class:`ThresholdRows`), or None for an image smaller than
    two filter radii along an axis (where the border corrections overlap: use the dense map)."""
    import cv2

    h, w = bg.shape
    r = filter_px // 2
    if h < 2 * r or w < 2 * r:
        return None
    thr_grid = bg.level_adu + np.float32(k_sigma) * noise_f
    ny = thr_grid.shape[0]
    rows = (
        cv2.resize(thr_grid, (w, ny), interpolation=cv2.INTER_LINEAR)
        if thr_grid.size > 1
        else np.full((1, w), thr_grid.flat[0], np.float32)
    )
    i0, i1, b0, b1 = _vertical_weights(ny, h)
    return ThresholdRows(
        np.ascontiguousarray(rows, np.float32), i0, i1, b0, b1, *_border_adds(h, w, noise_f, k_sigma, filter_px)
    )
