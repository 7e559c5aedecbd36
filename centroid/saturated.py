"""Saturated stars: one centroid per saturated connected component.

Part of stage 4 of :func:`startrack.centroid.extract_centroids`. A saturated
(or flat-topped) component holds one star; its centroid is the intensity-weighted
mean of the component's background-subtracted pixels, and its flux the sum over
the component's bounding box grown by the window radius (a lower bound: the
clipped core is missing). Saturated hot pixels and cosmic-ray tracks are told
apart first. Pixel convention of docs/architecture.md: x the column, y the row.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from startrack.centroid.background import BackgroundMap
from startrack.centroid.detect import Components
from startrack.compiled import njit


@dataclass
class SaturatedStars:
    """Stars of the saturated components, and the components rejected as hot pixels or tracks.

    Attributes
    ----------
    x_px, y_px : (K,) float64
        Centroids.
    flux_adu, snr, peak_adu : (K,) float64
        Background-subtracted flux (a lower bound), SNR and highest pixel in ADU.
    area_px : (K,) int
        Area of the star's component.
    edge : (K,) bool
        The grown bounding box crosses the image border.
    rejected_x_px, rejected_y_px : (M,) float64
        Positions of the rejected components, in the order of the labels.
    rejected_hot : (M,) bool
        True for a saturated hot pixel, False for a cosmic-ray track.
    """

    x_px: np.ndarray
    y_px: np.ndarray
    flux_adu: np.ndarray
    snr: np.ndarray
    peak_adu: np.ndarray
    area_px: np.ndarray
    edge: np.ndarray
    rejected_x_px: np.ndarray
    rejected_y_px: np.ndarray
    rejected_hot: np.ndarray


@njit(cache=True, nogil=True)
def _positive_sum_3x3(z, ky, kx):  # pragma: no cover - compiled
    """Sum of the positive values of ``z`` in the 3×3 around (ky, kx), clipped to the array."""
    ny, nx = z.shape
    total = 0.0
    for j in range(max(ky - 1, 0), min(ky + 2, ny)):
        for i in range(max(kx - 1, 0), min(kx + 2, nx)):
            total += max(z[j, i], 0.0)
    return total


@njit(cache=True, nogil=True)
def _component_kernel(img, cx, cy, x_lo, y_lo, x_hi, y_hi, bgs, max_peak_fraction, out):  # pragma: no cover
    """Measure one saturated component (pixels ``cx, cy``) on its grown box; fills ``out`` (kind, x, y, flux, peak).

    kind: 0 no positive flux, 1 star, 2 saturated hot pixel, 3 cosmic-ray track.
    """
    ny, nx = y_hi - y_lo, x_hi - x_lo
    inside = np.zeros((ny, nx), np.bool_)
    for k in range(cx.size):
        inside[cy[k] - y_lo, cx[k] - x_lo] = True
    z = np.empty((ny, nx), np.float32)
    ky, kx, best = -1, -1, -np.inf
    for j in range(ny):
        for i in range(nx):
            z[j, i] = np.float32(img[y_lo + j, x_lo + i]) - np.float32(bgs)
            if inside[j, i] and z[j, i] > best:
                best, ky, kx = z[j, i], j, i
    # a saturated hot pixel: the brightest pixel outshines its 3×3 neighbourhood
    nb_sum = _positive_sum_3x3(z, ky, kx)
    if nb_sum > 0 and z[ky, kx] / nb_sum > max_peak_fraction:
        out[0], out[1], out[2] = 2.0, x_lo + kx, y_lo + ky
        return
    # a cosmic-ray track: the region above half the peak is a line, narrower than any star
    half = 0.5 * z[ky, kx]
    n, sx, sy, sxx, syy, sxy = 0, 0.0, 0.0, 0.0, 0.0, 0.0
    tot, wx, wy, zsum, zmax = 0.0, 0.0, 0.0, 0.0, -np.inf
    for j in range(ny):
        for i in range(nx):
            v = z[j, i]
            zsum += v
            zmax = max(zmax, v)
            if not inside[j, i]:
                continue
            if v >= half:
                n += 1
                sx += i
                sy += j
                sxx += i * i
                syy += j * j
                sxy += i * j
            if v > 0:
                tot += v
                wx += v * (x_lo + i)
                wy += v * (y_lo + j)
    if n >= 3:
        mx, my = sx / n, sy / n
        cxx, cyy, cxy = sxx / n - mx * mx, syy / n - my * my, sxy / n - mx * my
        lam_min = 0.5 * (cxx + cyy) - np.sqrt(0.25 * (cxx - cyy) ** 2 + cxy * cxy)
        if np.sqrt(max(lam_min, 0.0)) < 0.4:
            out[0], out[1], out[2] = 3.0, x_lo + mx, y_lo + my
            return
    if not tot > 0:
        out[0] = 0.0
        return
    out[0], out[1], out[2], out[3], out[4] = 1.0, wx / tot, wy / tot, max(zsum, tot), zmax


@njit(cache=True, nogil=True)
def _components_kernel(img, px, py, start, x_lo, y_lo, x_hi, y_hi, bgs, max_peak_fraction):  # pragma: no cover
    """:func:`_component_kernel` for each component k, whose pixels are ``px, py[start[k]:start[k + 1]]``."""
    out = np.zeros((x_lo.size, 5))
    for k in range(x_lo.size):
        a, b = start[k], start[k + 1]
        _component_kernel(img, px[a:b], py[a:b], x_lo[k], y_lo[k], x_hi[k], y_hi[k], bgs[k], max_peak_fraction, out[k])
    return out


def measure_saturated(
    img: np.ndarray,
    comps: Components,
    labels,
    bg: BackgroundMap,
    *,
    psf_sigma_px: float,
    radius_px: int,
    gain_e_per_adu: float | None,
    max_peak_fraction: float,
) -> SaturatedStars:
    """Centroid, flux and SNR of the saturated components ``labels``, or their rejection.

    Parameters
    ----------
    img : (H, W) array
        The image in ADU.
    comps : Components
        Components of the detection mask.
    labels : (S,) int
        Labels of the saturated components to measure.
    bg : BackgroundMap
        Background level and per-pixel noise in ADU.
    psf_sigma_px : float
        Effective PSF σ (for the noise-equivalent area of the SNR).
    radius_px : int
        The bounding box of a component is grown by it for the flux sum.
    gain_e_per_adu : float or None
        Electrons per ADU, for the shot-noise term of the SNR.
    max_peak_fraction : float
        Hot-pixel test (as in :func:`startrack.centroid.extract_centroids`).
    """
    h, w = img.shape
    labs = np.asarray(labels, np.int64).reshape(-1)
    if labs.size == 0:  # what the general path gives for no components
        f, b = np.zeros(0), np.zeros(0, bool)
        return SaturatedStars(
            f, f.copy(), f.copy(), f.copy(), f.copy(), np.zeros(0, int), b, f.copy(), f.copy(), b.copy()
        )
    i = labs - 1
    bx, by = comps.left_px[i].astype(np.int64), comps.top_px[i].astype(np.int64)
    bw, bh = comps.width_px[i].astype(np.int64), comps.height_px[i].astype(np.int64)
    x_lo, y_lo = np.maximum(bx - radius_px, 0), np.maximum(by - radius_px, 0)
    x_hi, y_hi = np.minimum(bx + bw + radius_px, w), np.minimum(by + bh + radius_px, h)
    cx, cy = bx + 0.5 * bw, by + 0.5 * bh
    bgs = bg.sample(bg.level_adu, cx, cy).astype(float) if labs.size else np.zeros(0)
    nss = bg.sample(bg.noise_adu, cx, cy).astype(float) if labs.size else np.zeros(0)
    # the pixels of the components, grouped in the order of ``labs``
    rank = np.full(comps.n_labels, -1, np.int64)
    rank[labs] = np.arange(labs.size)
    pr = rank[comps.pixel_label]
    sel = np.nonzero(pr >= 0)[0]
    sel = sel[np.argsort(pr[sel], kind="stable")]
    start = np.concatenate([[0], np.cumsum(np.bincount(pr[sel], minlength=labs.size))])
    res = _components_kernel(
        np.ascontiguousarray(img),
        comps.pixel_x_px[sel].astype(np.int64),
        comps.pixel_y_px[sel].astype(np.int64),
        start,
        x_lo,
        y_lo,
        x_hi,
        y_hi,
        bgs,
        float(max_peak_fraction),
    )
    kind = res[:, 0].astype(int)
    st, rj = kind == 1, (kind == 2) | (kind == 3)
    flux = res[st, 3]
    shot = flux / gain_e_per_adu if gain_e_per_adu else 0.0
    snr = flux / np.sqrt(4.0 * np.pi * psf_sigma_px * psf_sigma_px * nss[st] ** 2 + shot)
    edge = (bx - radius_px < 0) | (by - radius_px < 0) | (bx + bw + radius_px > w) | (by + bh + radius_px > h)
    return SaturatedStars(
        x_px=res[st, 1],
        y_px=res[st, 2],
        flux_adu=flux,
        snr=snr,
        peak_adu=res[st, 4],
        area_px=comps.area_px[i[st]].astype(int),
        edge=edge[st],
        rejected_x_px=res[rj, 1],
        rejected_y_px=res[rj, 2],
        rejected_hot=kind[rj] == 2,
    )
