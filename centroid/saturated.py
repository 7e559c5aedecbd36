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


def _track_centre(z, inside, ky: int, kx: int, xx, yy):
    """(x, y) of a cosmic-ray track, or None: the region above half the peak is a line, narrower than any star."""
    half = inside & (z >= 0.5 * z[ky, kx])
    if np.count_nonzero(half) >= 3:
        cov = np.cov(np.vstack([xx[half], yy[half]]).astype(float), bias=True)
        if np.sqrt(max(np.linalg.eigvalsh(cov)[0], 0.0)) < 0.4:
            return float(xx[half].mean()), float(yy[half].mean())
    return None


def _measure_component(img, comps: Components, lab: int, bg: BackgroundMap, psf: float, r: int,
                       gain_e_per_adu: float | None, max_peak_fraction: float):
    """(star, rejection) of saturated component ``lab``: at most one of them is not None.

    ``star`` is (x_px, y_px, flux_adu, snr, peak_adu, area_px, edge); ``rejection`` is
    (x_px, y_px, is_hot_pixel). Both are None for a component without positive flux.
    """
    h, w = img.shape
    i = lab - 1
    bx, by, bw, bh = comps.left_px[i], comps.top_px[i], comps.width_px[i], comps.height_px[i]
    x_lo, y_lo = max(bx - r, 0), max(by - r, 0)
    x_hi, y_hi = min(bx + bw + r, w), min(by + bh + r, h)
    sub = img[y_lo:y_hi, x_lo:x_hi]
    bgs = float(bg.sample(bg.level_adu, np.array([bx + 0.5 * bw]), np.array([by + 0.5 * bh]))[0])
    nss = float(bg.sample(bg.noise_adu, np.array([bx + 0.5 * bw]), np.array([by + 0.5 * bh]))[0])
    z = sub.astype(np.float32) - bgs
    inside = comps.labels[y_lo:y_hi, x_lo:x_hi] == lab
    # a saturated hot pixel: the brightest pixel outshines its 3×3 neighbourhood
    ky, kx = np.unravel_index(int(np.argmax(np.where(inside, z, -np.inf))), z.shape)
    nb = z[max(ky - 1, 0):ky + 2, max(kx - 1, 0):kx + 2]
    nb_sum = float(np.maximum(nb, 0.0).sum())
    if nb_sum > 0 and z[ky, kx] / nb_sum > max_peak_fraction:
        return None, (float(x_lo + kx), float(y_lo + ky), True)
    yy, xx = np.mgrid[y_lo:y_hi, x_lo:x_hi]
    track = _track_centre(z, inside, ky, kx, xx, yy)
    if track is not None:
        return None, (*track, False)
    wz = np.where(inside, np.maximum(z, 0.0), 0.0)
    tot = float(wz.sum())
    if not tot > 0:
        return None, None
    flux = max(float(z.sum()), tot)
    snr = flux / np.sqrt(4.0 * np.pi * psf * psf * nss * nss + (flux / gain_e_per_adu if gain_e_per_adu else 0.0))
    edge = bool(bx - r < 0 or by - r < 0 or bx + bw + r > w or by + bh + r > h)
    return (float((wz * xx).sum() / tot), float((wz * yy).sum() / tot), flux, snr, float(z.max()),
            int(comps.area_px[i]), edge), None


def measure_saturated(img: np.ndarray, comps: Components, labels, bg: BackgroundMap, *, psf_sigma_px: float,
                      radius_px: int, gain_e_per_adu: float | None, max_peak_fraction: float) -> SaturatedStars:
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
    stars, rejected = [], []
    for lab in labels:
        star, rejection = _measure_component(img, comps, lab, bg, psf_sigma_px, radius_px, gain_e_per_adu,
                                             max_peak_fraction)
        if star is not None:
            stars.append(star)
        elif rejection is not None:
            rejected.append(rejection)
    cols = [list(c) for c in zip(*stars)] if stars else [[]] * 7
    rcols = [list(c) for c in zip(*rejected)] if rejected else [[]] * 3
    return SaturatedStars(x_px=np.array(cols[0], float), y_px=np.array(cols[1], float),
                          flux_adu=np.array(cols[2], float), snr=np.array(cols[3], float),
                          peak_adu=np.array(cols[4], float), area_px=np.array(cols[5], int),
                          edge=np.array(cols[6], bool), rejected_x_px=np.array(rcols[0], float),
                          rejected_y_px=np.array(rcols[1], float), rejected_hot=np.array(rcols[2], bool))
