"""Hot pixels: single-pixel outliers above their neighbours, present at the same place in most frames.

In one frame a candidate is a pixel more than ``k_sigma`` noise σ above the median of its 8
neighbours and holding more than ``peak_fraction`` of the background-subtracted 3×3 sum (a star,
even an undersampled one, spreads its light over its neighbours; startrack.centroid rejects such
sources as HOT_PIXEL). A hot pixel is a candidate in at least ``min_fraction`` (80 %) of the frames
(stars move between frames at different attitudes; hot pixels stay). From one frame only extreme
candidates (:data:`SINGLE_FRAME_K_SIGMA`) are claimed. Pixel convention (docs/architecture.md): ``image[y, x]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

K_SIGMA = 8.0  #: candidate threshold (noise σ above the neighbours' median) with several frames
SINGLE_FRAME_K_SIGMA = 50.0  #: the threshold with one frame (nothing confirms a candidate)


def candidates(image, noise_adu: float, k_sigma: float = K_SIGMA, peak_fraction: float = 0.6):
    """Flat indices and excess (ADU above the neighbours' median) of a frame's single-pixel outliers."""
    from scipy.ndimage import maximum_filter, median_filter

    img = np.asarray(image, float)
    fp = np.ones((3, 3), bool)
    fp[1, 1] = False
    med = median_filter(img, footprint=fp, mode="nearest")
    excess = img - med
    thr = k_sigma * max(float(noise_adu), 1e-6)
    cand = excess > thr
    if not cand.any():
        return np.zeros(0, np.int64), np.zeros(0)
    neigh_max = maximum_filter(img, footprint=fp, mode="nearest")
    yy, xx = np.nonzero(cand)
    h, w = img.shape
    tot = np.zeros(yy.size)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            tot += np.clip(img[np.clip(yy + dy, 0, h - 1), np.clip(xx + dx, 0, w - 1)] - med[yy, xx], 0, None)
    frac = excess[yy, xx] / np.maximum(tot, 1e-9)
    single = (frac >= peak_fraction) & (img[yy, xx] > neigh_max[yy, xx])
    flat = (yy * w + xx)[single].astype(np.int64)
    return flat, excess[yy, xx][single]


@dataclass(frozen=True)
class HotPixelMap:
    """Hot pixels: ``x_px``, ``y_px`` (int), ``excess`` (median over frames, in the candidates' unit:
    ADU, or e/s when each frame's excess was scaled by gain / exposure), ``frames_seen`` (counts)."""

    x_px: np.ndarray
    y_px: np.ndarray
    excess: np.ndarray
    frames_seen: np.ndarray
    n_frames: int
    candidates_per_frame: np.ndarray


def hot_pixel_map(frame_candidates, width_px: int, min_fraction: float = 0.8) -> HotPixelMap:
    """Hot pixels from each frame's :func:`candidates` ``(flat index, excess ADU)``: those seen in at
    least ``min_fraction`` of the frames (with one frame: every candidate, which the caller found with
    an extreme threshold)."""
    frame_candidates = list(frame_candidates)
    n = len(frame_candidates)
    counts: dict[int, list] = {}
    for idx, exc in frame_candidates:
        for i, e in zip(np.asarray(idx).tolist(), np.asarray(exc).tolist()):
            counts.setdefault(i, []).append(e)
    need = max(1, int(np.ceil(min_fraction * n)))
    sel = sorted(i for i, v in counts.items() if len(v) >= need)
    sel_a = np.asarray(sel, np.int64)
    exc = np.array([np.median(counts[i]) for i in sel], float)
    seen = np.array([len(counts[i]) for i in sel], int)
    per_frame = np.array([np.asarray(idx).size for idx, _ in frame_candidates], int)
    return HotPixelMap(sel_a % width_px, sel_a // width_px, exc, seen, n, per_frame)


def write_hot_pixel_csv(path, hot: HotPixelMap, e_per_s: np.ndarray) -> None:
    """``x_px,y_px,e_per_s`` (header line, one pixel a line), written to a temporary name and renamed."""
    import os
    from pathlib import Path

    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    with open(tmp, "w") as fh:
        fh.write("x_px,y_px,e_per_s\n")
        for x, y, r in zip(hot.x_px, hot.y_px, np.asarray(e_per_s, float)):
            fh.write(f"{int(x)},{int(y)},{r:.6g}\n")
    os.replace(tmp, p)


__all__ = ["K_SIGMA", "SINGLE_FRAME_K_SIGMA", "candidates", "HotPixelMap", "hot_pixel_map", "write_hot_pixel_csv"]
