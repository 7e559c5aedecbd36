"""Star centroid extraction: background → detection → rejection → sub-pixel centroids.

Pixel convention (DESIGN.md): ``image[y, x]``, x the column, y the row, and
(0, 0) is the centre of the top-left pixel.

Pipeline of :func:`extract_centroids`:

1. **Background and noise**: a coarse sigma-clipped median map (cells of
   ``cell_px``), interpolated bilinearly (:mod:`startrack.centroid.background`).
2. **Detection**: the image is smoothed with a ``filter_px`` box (close to a
   matched filter for a PSF of σ ≈ 1 px, and cheap); pixels above
   background + ``k_sigma``·σ of the smoothed image form 8-connected
   components (OpenCV); components smaller than ``min_area_px`` or larger than
   ``max_area_px`` are rejected. Each significant local maximum of a component
   (5×5 maximum, height at least ``merge_fraction`` of the component's highest)
   is a star; a component with several is flagged MERGED.
3. **Rejection** of single-pixel hot pixels and cosmic-ray hits: the brightest
   raw pixel holding more than ``max_peak_fraction`` of its 3×3 neighbourhood
   (a star of σ ≥ 0.5 px holds < 0.5), or a bright source narrower than
   ``min_width_fraction`` of the PSF along its minor axis (a track).
4. **Centroid**: Gaussian-windowed intensity-weighted centroid of the
   background-subtracted pixels in a (2r+1)² window (r = ⌈3σ_PSF⌉), iterated
   to convergence; optionally refined by a least-squares fit of a
   pixel-integrated Gaussian (``refine="gaussian"``). Saturated stars use the
   intensity-weighted centroid of their whole connected component.
5. **Flux and SNR** (see :class:`CentroidResult`), sorted brightest first,
   optionally cut to ``max_stars``.
"""
from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field

import numpy as np

from startrack.centroid.background import BackgroundMap, background_and_noise, cell_edges
from startrack.centroid.gaussfit import fit_gaussians
from startrack.centroid.measure import (axis_sigmas, centre_crop, cut_windows, peak_fraction,
                                        windowed_centroid, windowed_moments)


class CentroidFlag(enum.IntFlag):
    """Bit flags of a centroid (``CentroidResult.flags``)."""

    SATURATED = 1    #: a pixel reached the saturation level, or the star is flat-topped (clipped)
    MERGED = 2       #: its connected component holds more than one star (blend)
    ELONGATED = 4    #: major/minor width ratio above ``elongation_limit`` (blend, smear, trail)
    EDGE = 8         #: the measurement window crosses the image border
    FIT_FAILED = 16  #: ``refine="gaussian"`` failed; the windowed centroid is kept


class RejectReason(enum.IntEnum):
    """Why a detected candidate is not in the star list (``CentroidResult.rejected_reason``)."""

    SMALL = 1      #: component area < ``min_area_px``
    LARGE = 2      #: component area > ``max_area_px``
    HOT_PIXEL = 3  #: one pixel holds most of the light (hot pixel, cosmic-ray hit)
    SHARP = 4      #: narrower than the PSF along one axis (cosmic-ray track)
    FAINT = 5      #: SNR below ``min_snr``, non-positive flux or centroid diverged
    EXTENDED = 6   #: faint per pixel and broader than the PSF along both axes (background structure)


REFINE_MODES = ("none", "gaussian")


@dataclass
class CentroidResult:
    """Stars found in one image, brightest (largest ``flux``) first.

    Attributes
    ----------
    x, y : (N,) float64
        Centroid in px: x the column, y the row, (0, 0) the centre of the top-left pixel.
    flux : (N,) float64
        Background-subtracted sum of the (2r+1)² window in ADU (the whole component,
        grown by r, for saturated stars: a lower bound).
    snr : (N,) float64
        Signal-to-noise ratio of the star's optimal (PSF-weighted) measurement:
        ``flux / sqrt(4·π·σ_PSF²·noise² + flux/gain)``, where σ_PSF is the effective
        (pixel-sampled) PSF width ``psf_sigma_px``, ``4πσ²`` the noise-equivalent area of a
        Gaussian PSF, ``noise`` the local background noise per pixel in ADU, and the shot
        term is present only when ``gain_e_per_adu`` is given (else background-limited).
    flags : (N,) int32
        :class:`CentroidFlag` bits.
    peak_adu : (N,) float64
        Highest background-subtracted pixel near the centroid.
    area_px : (N,) int
        Area of the star's connected component in the detection mask.
    background_adu, noise_adu : float
        Median background level and per-pixel 1σ noise over the image (ADU).
    background : BackgroundMap or None
        The coarse background/noise map (``background.upsample()`` for a full image).
    psf_sigma_px : float
        Effective PSF σ used for the windows (estimated from the image unless given).
    saturation_adu : float or None
        Saturation level used for the SATURATED flag.
    rejected_x, rejected_y : (M,) float64; rejected_reason : (M,) int
        Candidates that were detected but rejected, with a :class:`RejectReason`.
    timings_ms : dict
        Wall time of the stages (``background``, ``detect``, ``measure``, ``refine``, ``total``).
    shape : (int, int)
        (H, W) of the image.
    """

    x: np.ndarray
    y: np.ndarray
    flux: np.ndarray
    snr: np.ndarray
    flags: np.ndarray
    peak_adu: np.ndarray
    area_px: np.ndarray
    background_adu: float
    noise_adu: float
    background: BackgroundMap | None
    psf_sigma_px: float
    saturation_adu: float | None
    rejected_x: np.ndarray
    rejected_y: np.ndarray
    rejected_reason: np.ndarray
    timings_ms: dict = field(default_factory=dict)
    shape: tuple = (0, 0)

    def __len__(self) -> int:
        return int(self.x.size)

    @property
    def xy(self) -> np.ndarray:
        """(N, 2) centroids ``[x, y]`` in px."""
        return np.column_stack([self.x, self.y])

    def has_flag(self, flag) -> np.ndarray:
        """(N,) bool: stars with any of the bits of ``flag``."""
        return (self.flags & int(flag)) != 0

    def flag_names(self, i: int) -> list[str]:
        """Names of the flags of star ``i``."""
        return [f.name for f in CentroidFlag if self.flags[i] & f]

    def stars_as_dicts(self) -> list[dict]:
        """``[{x, y, flux, snr, flags}, ...]`` with plain Python numbers (for JSON)."""
        return [{"x": float(self.x[i]), "y": float(self.y[i]), "flux": float(self.flux[i]),
                 "snr": float(self.snr[i]), "flags": int(self.flags[i])} for i in range(len(self))]

    def subset(self, index) -> "CentroidResult":
        """A result with only the stars ``index`` (bool mask or integer indices), in that order."""
        kw = {k: getattr(self, k)[index] for k in ("x", "y", "flux", "snr", "flags", "peak_adu", "area_px")}
        return CentroidResult(**kw, background_adu=self.background_adu, noise_adu=self.noise_adu,
                              background=self.background, psf_sigma_px=self.psf_sigma_px,
                              saturation_adu=self.saturation_adu, rejected_x=self.rejected_x,
                              rejected_y=self.rejected_y, rejected_reason=self.rejected_reason,
                              timings_ms=dict(self.timings_ms), shape=self.shape)


def _empty_result(shape, bg=None, psf_sigma_px=float("nan"), saturation=None, rejected=None, timings=None,
                  level=float("nan"), noise=float("nan")) -> CentroidResult:
    f = np.zeros(0)
    rx, ry, rr = rejected if rejected is not None else (f, f, np.zeros(0, int))
    return CentroidResult(x=f, y=f.copy(), flux=f.copy(), snr=f.copy(), flags=np.zeros(0, np.int32),
                          peak_adu=f.copy(), area_px=np.zeros(0, int), background_adu=level, noise_adu=noise,
                          background=bg, psf_sigma_px=psf_sigma_px, saturation_adu=saturation,
                          rejected_x=rx, rejected_y=ry, rejected_reason=rr, timings_ms=timings or {},
                          shape=tuple(shape))


_FULL_SCALES = {float(2 ** b - 1) for b in range(8, 17)} | {float((2 ** b - 1) * 2 ** (16 - b)) for b in range(8, 17)}


def _auto_saturation(img: np.ndarray, in_dtype, is_integer_valued: bool):
    """The saturation level of ``saturation_adu="auto"`` (see :func:`extract_centroids`)."""
    if in_dtype.kind == "b" or not is_integer_valued:
        return None
    vmax = float(img.max())
    n_at_max = None
    if in_dtype.kind in "ui":
        full = float(np.iinfo(in_dtype).max)
        if vmax < full and vmax in _FULL_SCALES:  # e.g. a 12-bit sensor in a 16-bit file
            n_at_max = int(np.count_nonzero(img == vmax))
            if n_at_max >= 2:
                return vmax
        return full
    if vmax in _FULL_SCALES:
        return vmax
    if n_at_max is None:
        n_at_max = int(np.count_nonzero(img == vmax))
    if n_at_max >= 3:  # a plateau at the maximum of integer data: clipping
        return vmax
    return None


def _prepare(image):
    """Validate; returns (img, in_dtype, n_nonfinite).

    ``img`` is (H, W) uint8/uint16 (kept as is: OpenCV filters them directly) or
    float32 with non-finite pixels replaced by the median of the finite ones.
    """
    from startrack.imageio import to_grey

    a = np.asarray(image)
    in_dtype = a.dtype
    if a.size == 0:
        raise ValueError(f"image is empty (shape {a.shape})")
    if a.dtype.kind not in "buif":
        raise ValueError(f"expected a numeric image, got dtype {a.dtype}")
    if a.dtype.kind == "b":
        a = a.astype(np.uint8)
    if a.ndim == 3:
        a = to_grey(a)
    if a.ndim != 2:
        raise ValueError(f"expected a 2-D (H, W) image or (H, W, 3) colour image, got shape {a.shape}")
    if a.dtype in (np.uint8, np.uint16):
        return np.ascontiguousarray(a), in_dtype, 0
    img = np.ascontiguousarray(a, dtype=np.float32)
    if a.dtype.kind == "f":
        fin = np.isfinite(img)
        n_bad = int(img.size - np.count_nonzero(fin))
        if n_bad:
            if n_bad == img.size:
                return img, in_dtype, n_bad
            img = img.copy() if img is a else img
            img[~fin] = np.median(img[fin])
        return img, in_dtype, n_bad
    return img, in_dtype, 0


def _border_noise_factor(n_px: int, filter_px: int) -> np.ndarray:
    """Noise of a reflected-border box mean relative to the interior, for the first ``r`` pixels of an axis."""
    r = filter_px // 2
    out = np.ones(min(r, n_px))
    for d in range(out.size):
        idx = np.arange(d - r, d + r + 1)
        idx = np.where(idx < 0, -idx - 1, idx)  # BORDER_REFLECT: fedcba|abcdef
        idx = np.minimum(idx, n_px - 1)
        counts = np.bincount(idx)
        out[d] = np.sqrt(np.sum(counts.astype(float) ** 2) / filter_px)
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


def _deblend_raw(img, mx, my, mlab, px, py, plab, bg, level, noise, n_lab, merge_fraction, k_sigma):
    """Add the stars of blends that the smoothed image merges into one maximum.

    Candidates are 3×3 maxima of the raw image inside the components (pixels
    ``mx, my`` with labels ``mlab``), at least ``merge_fraction`` of the
    component's highest and ``k_sigma``·noise above the background, 2 px or more
    from every star already found, and separated from the nearest one by a dip:
    the lowest pixel on the straight line between them is at least
    max(10 %, ``k_sigma``·noise) below the candidate. The monotonic wings of a
    single star never pass this test.
    """
    h, w = img.shape
    if mx.size == 0:
        return px, py, plab
    rv = img[my, mx]
    rmax = np.ones(rv.size, bool)
    xs_off = [np.minimum(np.maximum(mx + ddx, 0), w - 1) for ddx in (-1, 0, 1)]
    for ddy in (-1, 0, 1):
        yy = np.minimum(np.maximum(my + ddy, 0), h - 1)
        for k, ddx in enumerate((-1, 0, 1)):
            if ddy or ddx:
                rmax &= rv >= img[yy, xs_off[k]]
    cx, cy, clab = mx[rmax], my[rmax], mlab[rmax]
    if cx.size <= 1:
        return px, py, plab
    ch = img[cy, cx].astype(float) - bg.sample(level, cx, cy)
    cn = bg.sample(noise, cx, cy)
    top = np.zeros(n_lab)
    np.maximum.at(top, clab, ch)
    cand = (ch >= merge_fraction * top[clab]) & (ch >= k_sigma * cn)
    counts = np.bincount(clab[cand], minlength=n_lab)
    labs = np.nonzero(counts >= 2)[0]
    if labs.size == 0:
        return px, py, plab
    add_x, add_y, add_l = [], [], []
    for lab in labs:
        acc = [(int(x), int(y)) for x, y in zip(px[plab == lab], py[plab == lab])]
        if not acc:
            continue
        idx = np.nonzero(cand & (clab == lab))[0]
        idx = idx[np.argsort(-ch[idx])]
        for i in idx:
            x, y = int(cx[i]), int(cy[i])
            d2 = [(x - ax) ** 2 + (y - ay) ** 2 for ax, ay in acc]
            if min(d2) < 4:
                continue
            ax, ay = acc[int(np.argmin(d2))]
            n = int(np.ceil(2 * np.sqrt(min(d2)))) + 1
            lx = np.rint(np.linspace(x, ax, n)).astype(int)
            ly = np.rint(np.linspace(y, ay, n)).astype(int)
            saddle = float(img[ly, lx].min()) - float(bg.sample(level, x, y))
            if ch[i] - saddle >= max(0.1 * ch[i], k_sigma * cn[i]):
                acc.append((x, y))
                add_x.append(x)
                add_y.append(y)
                add_l.append(lab)
    if not add_x:
        return px, py, plab
    return (np.concatenate([px, np.array(add_x, px.dtype)]), np.concatenate([py, np.array(add_y, py.dtype)]),
            np.concatenate([plab, np.array(add_l, plab.dtype)]))


def _drop_duplicates(x, y, order, min_sep_px: float = 1.0):
    """``order`` (brightest first) without detections closer than ``min_sep_px`` to a brighter one."""
    if order.size < 2:
        return order
    if order.size <= 400:  # brute force is cheaper than building a tree for a few hundred points
        d2 = (x[:, None] - x[None, :]) ** 2 + (y[:, None] - y[None, :]) ** 2
        i, j = np.nonzero(np.triu(d2 < min_sep_px * min_sep_px, k=1))
        pairs = np.column_stack([i, j])
    else:
        from scipy.spatial import cKDTree

        pairs = cKDTree(np.column_stack([x, y])).query_pairs(min_sep_px, output_type="ndarray")
    if pairs.size == 0:
        return order
    rank = np.empty(order.size, int)
    rank[order] = np.arange(order.size)
    fainter = np.where(rank[pairs[:, 0]] > rank[pairs[:, 1]], pairs[:, 0], pairs[:, 1])
    return order[~np.isin(order, fainter)]


def _estimate_psf_sigma(wins, valid, usable, big_r, n_use: int = 8, default_px: float = 1.0) -> float:
    """Effective (pixel-sampled) PSF σ in px from the brightest usable unsaturated stars.

    Gaussian-windowed second moments with a window of σ_w = 1.5 px (then of the
    estimate, if wider), deconvolved (M⁻¹ = C⁻¹ − 1/σ_w²), median over the stars.
    Stars whose peak exceeds 70 % of the brightest peak are skipped when there are
    enough others (near-saturated or clipped stars look wider than the PSF).
    Returns ``default_px`` without usable stars; clipped to [0.5, 4] px.
    """
    cand = np.nonzero(usable & valid.all(axis=(1, 2)))[0]
    if cand.size == 0:
        return default_px
    peaks = wins[cand, big_r, big_r]
    lower = cand[peaks < 0.7 * peaks.max()]
    if lower.size >= 5:
        cand = lower
    cand = cand[np.argsort(-wins[cand, big_r, big_r])][:n_use]
    s_w, est = 1.5, float("nan")
    for _ in range(2):
        r = int(min(big_r, np.ceil(3.0 * s_w)))
        st, va = centre_crop(wins[cand], r), centre_crop(valid[cand], r)
        x, y, ok, _ = windowed_centroid(st, va, np.zeros(cand.size), np.zeros(cand.size), s_w, n_iter=10,
                                        tol_px=1e-3)
        cxx, cyy, _ = windowed_moments(st, va, x, y, s_w)
        width = np.sqrt(0.5 * (cxx + cyy))
        width = width[ok & np.isfinite(width)]
        if width.size == 0:
            break
        est = float(np.median(width))
        if est <= s_w:
            break
        s_w = est
    return float(np.clip(est, 0.5, 4.0)) if np.isfinite(est) else default_px


def extract_centroids(image, *, k_sigma: float = 5.0, min_area_px: int = 2, max_area_px: int = 3000,
                      max_stars: int | None = None, refine: str = "none", psf_sigma_px: float | None = None,
                      saturation_adu="auto", gain_e_per_adu: float | None = None, cell_px: int = 64,
                      filter_px: int = 3, max_peak_fraction: float = 0.7, min_width_fraction: float = 0.45,
                      merge_fraction: float = 0.1, elongation_limit: float = 1.6, max_width_factor: float = 2.5,
                      min_snr: float = 3.0,
                      window_radius_px: int | None = None) -> CentroidResult:
    """Find stars in an image and measure sub-pixel centroids, flux and SNR.

    Parameters
    ----------
    image : (H, W) array (or (H, W, 3) colour, averaged to grey)
        Pixel values in ADU, any numeric type. NaN/inf pixels are replaced by the
        image median (they never become stars).
    k_sigma : float
        Detection threshold in σ of the smoothed image above the local background.
    min_area_px, max_area_px : int
        Accepted area of a detection's connected component (px, in the detection mask).
    max_stars : int or None
        Keep only the brightest ``max_stars``.
    refine : {"none", "gaussian"}
        ``"gaussian"`` refines unsaturated centroids with a pixel-integrated Gaussian fit.
    psf_sigma_px : float or None
        Effective (pixel-sampled) PSF σ in px, ≥ 0.3; estimated from the brightest unsaturated
        stars if None.
    saturation_adu : float, None or "auto"
        Pixels at or above it are saturated. ``"auto"``: the integer type's maximum for
        integer images (or a smaller n-bit full scale, e.g. 4095, that ≥ 2 pixels reach); for
        float images holding integers, their maximum if it is an n-bit full scale (255, 4095,
        65535, 65520...) or shared by ≥ 3 pixels; else None (no flag).
    gain_e_per_adu : float or None
        Electrons per ADU, for the shot-noise term of the SNR.
    cell_px : int
        Background cell size in px.
    filter_px : int
        Side of the box filter used for detection (odd; 1 = no smoothing).
    max_peak_fraction : float
        Hot-pixel test: reject if the brightest pixel holds more than this fraction of its 3×3 sum.
    min_width_fraction : float
        Cosmic-ray track test: reject a source of SNR ≥ 20 whose minor-axis σ is below this
        fraction of ``psf_sigma_px``.
    merge_fraction : float
        A secondary maximum of a component counts as a star if its height is at least this
        fraction of the highest.
    elongation_limit : float
        Flag ELONGATED above this major/minor σ ratio (stars with SNR ≥ 20 only).
    max_width_factor : float
        Reject a source of SNR ≥ 20 whose minor-axis σ exceeds this multiple of the PSF σ
        (a smooth bump of background light, not a star; trails stay: their minor axis is the PSF's).
    min_snr : float
        Reject detections whose measured SNR is below this (a threshold crossing without flux).
    window_radius_px : int or None
        Half-size r of the centroid window; default ⌈3·psf_sigma_px⌉ clipped to [2, 8].

    Returns
    -------
    CentroidResult
        Stars sorted by decreasing flux. An image without stars (constant, all
        saturated, all NaN, tiny) gives an empty result.

    Raises
    ------
    ValueError
        For an empty or non-2-D image, or an invalid option value.
    """
    import cv2

    t0 = time.perf_counter()
    if refine not in REFINE_MODES:
        raise ValueError(f"refine must be one of {REFINE_MODES}, got {refine!r}")
    if not (np.isfinite(k_sigma) and k_sigma > 0):
        raise ValueError(f"k_sigma must be > 0, got {k_sigma}")
    if filter_px < 1 or filter_px % 2 == 0:
        raise ValueError(f"filter_px must be an odd integer >= 1, got {filter_px}")
    if min_area_px < 1 or max_area_px < min_area_px:
        raise ValueError(f"need 1 <= min_area_px <= max_area_px, got {min_area_px}, {max_area_px}")
    if max_stars is not None and max_stars < 0:
        raise ValueError(f"max_stars must be >= 0, got {max_stars}")
    if psf_sigma_px is not None and not (0.3 <= psf_sigma_px <= 20):
        raise ValueError(f"psf_sigma_px must be in [0.3, 20] px (effective, pixel-sampled), got {psf_sigma_px}")
    if window_radius_px is not None and not (2 <= window_radius_px <= 32):
        raise ValueError(f"window_radius_px must be in [2, 32], got {window_radius_px}")
    if gain_e_per_adu is not None and not gain_e_per_adu > 0:
        raise ValueError(f"gain_e_per_adu must be > 0, got {gain_e_per_adu}")
    if cell_px < 4:
        raise ValueError(f"cell_px must be >= 4, got {cell_px}")

    img, in_dtype, n_bad = _prepare(image)
    h, w = img.shape
    if n_bad == img.size:
        return _empty_result(img.shape, timings={"total": (time.perf_counter() - t0) * 1e3})

    # ---- 1. background and noise ---------------------------------------------------------
    step = (max(1, h // 64), max(1, w // 64))
    probe = img[::step[0], ::step[1]]
    integer_valued = img.dtype.kind in "ui" or bool(np.all(probe == np.round(probe)))
    if integer_valued:
        noise_floor = 1.0 / np.sqrt(12.0)  # quantisation noise of integer ADU
    else:  # float data of any scale: a floor far below its own spread, only to avoid a zero noise
        noise_floor = 1e-7 * max(float(np.abs(np.median(probe))), float(np.ptp(probe))) + 1e-30
    sat = _auto_saturation(img, in_dtype, integer_valued) if saturation_adu == "auto" else saturation_adu
    sat = None if sat is None else float(sat)

    filt = cv2.boxFilter(img, cv2.CV_32F, (filter_px, filter_px), normalize=True,
                         borderType=cv2.BORDER_REFLECT) if filter_px > 1 else img.astype(np.float32, copy=False)
    ye, xe = cell_edges(h, cell_px), cell_edges(w, cell_px)
    level_f, (noise_f, noise_r) = background_and_noise([filt, img], ye, xe, samples_per_axis=16)
    noise_r = np.maximum(noise_r, np.float32(noise_floor))
    noise_f = np.maximum(noise_f, np.float32(noise_floor / filter_px))
    bg = BackgroundMap(level_adu=level_f, noise_adu=noise_r, y_edges_px=ye, x_edges_px=xe, shape=(h, w))
    level_med, noise_med = bg.median_level_adu, bg.median_noise_adu
    t1 = time.perf_counter()

    # ---- 2. detection ------------------------------------------------------------------
    # the threshold map is held constant beyond the outer cell centres (a plain resize: cheaper than
    # extrapolating; a crossing there that is no star fails the SNR test with the extrapolated level)
    thr_grid = level_f + np.float32(k_sigma) * noise_f
    thr = (cv2.resize(thr_grid, (w, h), interpolation=cv2.INTER_LINEAR) if thr_grid.size > 1
           else np.full((h, w), thr_grid.flat[0], np.float32))
    if filter_px > 1:
        _raise_border_threshold(thr, bg, noise_f, k_sigma, filter_px)
    mask = cv2.compare(filt, thr, cv2.CMP_GT)
    # GRANA (block-based) with 32-bit labels is ~3x faster here than the default algorithm with stats
    n_lab, labels, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(mask, 8, cv2.CV_32S, cv2.CCL_GRANA)
    rej_x, rej_y, rej_r = [], [], []
    timings = {"background": (t1 - t0) * 1e3}

    def finish_empty(psf=float("nan")):
        timings["total"] = (time.perf_counter() - t0) * 1e3
        rx = np.concatenate(rej_x) if rej_x else np.zeros(0)
        ry = np.concatenate(rej_y) if rej_y else np.zeros(0)
        rr = np.concatenate(rej_r).astype(int) if rej_r else np.zeros(0, int)
        return _empty_result((h, w), bg, psf, sat, (rx, ry, rr), timings, level_med, noise_med)

    if n_lab <= 1:
        timings["detect"] = (time.perf_counter() - t1) * 1e3
        return finish_empty(psf_sigma_px or float("nan"))
    st = stats[1:]
    area = st[:, cv2.CC_STAT_AREA]
    bx, by = st[:, cv2.CC_STAT_LEFT], st[:, cv2.CC_STAT_TOP]
    bw, bh = st[:, cv2.CC_STAT_WIDTH], st[:, cv2.CC_STAT_HEIGHT]
    for cond, reason in ((area < min_area_px, RejectReason.SMALL), (area > max_area_px, RejectReason.LARGE)):
        if np.any(cond):
            rej_x.append(bx[cond] + 0.5 * (bw[cond] - 1))
            rej_y.append(by[cond] + 0.5 * (bh[cond] - 1))
            rej_r.append(np.full(int(cond.sum()), int(reason)))
    comp_ok = (area >= min_area_px) & (area <= max_area_px)

    comp_sat = np.zeros(n_lab - 1, bool)
    sat_thr = None
    if sat is not None:
        sat_thr = sat - 0.5 if integer_valued else sat * (1 - 1e-6)
        if float(img.max()) >= sat_thr:
            sy, sx = np.nonzero(img >= sat_thr)
            lab_s = labels[sy, sx]
            lab_s = lab_s[lab_s > 0]
            comp_sat[np.unique(lab_s) - 1] = True

    # pixels of the accepted components
    nz = cv2.findNonZero(mask)[:, 0, :]
    mx, my = nz[:, 0], nz[:, 1]
    mlab = labels[my, mx]
    keep = comp_ok[mlab - 1]
    mx, my, mlab = mx[keep], my[keep], mlab[keep]

    # flat-topped components (clipped below the nominal saturation level, e.g. dark-subtracted 8-bit
    # frames) are saturated in effect: five or more pixels within 10 % of the component's peak
    cand = comp_ok & ~comp_sat & (area >= 12)
    if np.any(cand):
        sel_px = cand[mlab - 1]
        cl, cxp, cyp = mlab[sel_px], mx[sel_px], my[sel_px]
        rvals = img[cyp, cxp].astype(np.float32)
        top = np.full(n_lab, -np.inf, np.float32)
        np.maximum.at(top, cl, rvals)
        ci = np.nonzero(cand)[0]
        base = np.zeros(n_lab, np.float32)
        base[ci + 1] = bg.sample(level_f, bx[ci] + 0.5 * bw[ci], by[ci] + 0.5 * bh[ci])
        near_top = rvals - base[cl] >= 0.9 * (top[cl] - base[cl])
        n_top = np.bincount(cl[near_top], minlength=n_lab)
        comp_sat[ci] |= (n_top[ci + 1] >= 5) & (top[ci + 1] > base[ci + 1])

    # local maxima (5×5) of the smoothed image inside accepted, unsaturated components
    keep = ~comp_sat[mlab - 1]
    mx, my, mlab = mx[keep], my[keep], mlab[keep]
    v = filt[my, mx]
    is_max = np.ones(v.size, bool)
    xs_off = [np.minimum(np.maximum(mx + ddx, 0), w - 1) for ddx in range(-2, 3)]
    for ddy in range(-2, 3):
        yy = np.minimum(np.maximum(my + ddy, 0), h - 1)
        for k, ddx in enumerate(range(-2, 3)):
            if ddy or ddx:
                is_max &= v >= filt[yy, xs_off[k]]
    px, py, plab = mx[is_max], my[is_max], mlab[is_max]
    height = filt[py, px] - bg.sample(level_f, px, py)
    order = np.lexsort((-height, plab))
    py, px, plab, height = py[order], px[order], plab[order], height[order]
    first = np.ones(plab.size, bool)
    first[1:] = plab[1:] != plab[:-1]
    sel = first.copy()
    multi = np.nonzero(~first)[0]
    if multi.size:
        for lab in np.unique(plab[multi]):
            idx = np.nonzero(plab == lab)[0]
            top = height[idx[0]]
            acc = [idx[0]]
            for i in idx[1:]:
                if height[i] < merge_fraction * top:
                    break
                d2 = (px[acc] - px[i]) ** 2 + (py[acc] - py[i]) ** 2
                if np.all(d2 >= 6.25):
                    acc.append(i)
            sel[acc] = True
    py, px, plab = py[sel], px[sel], plab[sel]
    px, py, plab = _deblend_raw(img, mx, my, mlab, px, py, plab, bg, level_f, noise_r, n_lab, merge_fraction,
                                k_sigma)
    merged = np.bincount(plab, minlength=n_lab)[plab] > 1
    sat_labs = np.nonzero(comp_sat & comp_ok)[0] + 1
    t2 = time.perf_counter()
    timings["detect"] = (t2 - t1) * 1e3

    # ---- 3./4. measurement of unsaturated stars ------------------------------------------------
    n = px.size
    big_r = 8
    wins, valid = cut_windows(img, px, py, big_r)
    bgl = bg.sample(level_f, px, py).astype(np.float32)
    nse = bg.sample(noise_r, px, py)
    wins = wins - bgl[:, None, None]
    if sat_thr is not None and n:
        valid_unsat = valid & (wins + bgl[:, None, None] < sat_thr)
    else:
        valid_unsat = valid
    if n:
        frac, pdx, pdy = peak_fraction(centre_crop(wins, 2), centre_crop(valid, 2))
    else:
        frac, pdx, pdy = np.zeros(0), np.zeros(0, int), np.zeros(0, int)
    hot = frac > max_peak_fraction

    if psf_sigma_px is None:
        psf = _estimate_psf_sigma(wins, valid, ~hot & ~merged, big_r)
    else:
        psf = float(psf_sigma_px)
    r = int(window_radius_px) if window_radius_px is not None else int(np.clip(np.ceil(3.0 * psf), 2, big_r))
    if r > big_r:
        wins, valid = cut_windows(img, px, py, r)
        wins = wins - bgl[:, None, None]
        valid_unsat = valid & (wins + bgl[:, None, None] < sat_thr) if sat_thr is not None and n else valid
        big_r = r
    stamp = centre_crop(wins, r)
    vstamp = centre_crop(valid, r)

    # start: the 3×3 centre of gravity around the brightest raw pixel
    n_idx = np.arange(n)
    o3 = np.arange(-1, 2)
    c = r
    iy = (c + pdy)[:, None] + o3[None, :]
    ix = (c + pdx)[:, None] + o3[None, :]
    nine = np.where(vstamp, stamp, 0.0)[n_idx[:, None, None], iy[:, :, None], ix[:, None, :]]
    nine = np.maximum(nine, 0.0)
    s9 = nine.sum(axis=(1, 2))
    s9s = np.where(s9 > 0, s9, 1.0)
    x0 = pdx + np.einsum("nyx,x->n", nine, o3.astype(float)) / s9s
    y0 = pdy + np.einsum("nyx,y->n", nine, o3.astype(float)) / s9s
    # window σ: the PSF's, but not below 0.5 px (narrower windows see one pixel and lock onto it)
    s_win = max(psf, 0.5)
    xw, yw, okw, _ = windowed_centroid(stamp, vstamp, x0, y0, s_win, n_iter=12, tol_px=2e-4)
    # in a blend the window slides towards the brighter neighbour: keep the local 3×3 centroid instead
    drift = merged & (np.hypot(xw - x0, yw - y0) > 0.6)
    xw, yw = np.where(drift, x0, xw), np.where(drift, y0, yw)

    flux = np.where(vstamp, stamp, 0.0).sum(axis=(1, 2)).astype(float)
    cxx, cyy, cxy = windowed_moments(stamp, vstamp, xw, yw, s_win)
    smaj, smin = axis_sigmas(cxx, cyy, cxy)
    noise_term = 4.0 * np.pi * psf * psf * nse * nse
    shot = np.maximum(flux, 0.0) / gain_e_per_adu if gain_e_per_adu else 0.0
    snr = flux / np.sqrt(noise_term + shot)
    bright = snr >= 20
    peak = stamp[n_idx, c + pdy, c + pdx].astype(float) if n else np.zeros(0)
    sharp = bright & np.isfinite(smin) & (smin < min_width_fraction * psf) & ~hot
    # a moment inversion that is not positive definite at high SNR means a source narrower than the window model
    sharp |= bright & ~np.isfinite(smin) & (frac > 0.5) & ~hot
    # a bright source broader than the PSF along both axes (or too broad to measure in the window)
    # is not a star: background structure the coarse map does not follow (stray light, nebulosity)
    extended = bright & ~hot & ~sharp & (peak < 10.0 * nse) & (
        (np.isfinite(smin) & (smin > max_width_factor * psf)) | (~np.isfinite(smin) & (frac <= 0.5)))
    elong = bright & np.isfinite(smin) & (smaj > elongation_limit * np.maximum(smin, 1e-6))
    faint = ~okw | ~(flux > 0) | ~(snr >= min_snr)
    # along a trail (motion smear) the small window has no restoring force: use the intensity-weighted
    # centroid of the whole connected component instead (it holds one star unless MERGED)
    trail = elong & ~merged & ~faint
    if n and np.any(trail):
        labs_t = plab[trail]
        in_t = np.isin(mlab, labs_t)
        tl, tx, ty = mlab[in_t], mx[in_t], my[in_t]
        base_t = np.zeros(n_lab)
        base_t[labs_t] = bgl[trail]
        wv = np.maximum(img[ty, tx].astype(float) - base_t[tl], 0.0)
        sw = np.bincount(tl, weights=wv, minlength=n_lab)
        cgx = np.bincount(tl, weights=wv * tx, minlength=n_lab) / np.where(sw > 0, sw, 1.0)
        cgy = np.bincount(tl, weights=wv * ty, minlength=n_lab) / np.where(sw > 0, sw, 1.0)
        ti = np.nonzero(trail)[0]
        xw[ti] = cgx[labs_t] - px[ti]
        yw[ti] = cgy[labs_t] - py[ti]
        # a trail longer than the window: its flux is at least what its component holds
        flux[ti] = np.maximum(flux[ti], sw[labs_t])
        snr[ti] = flux[ti] / np.sqrt(noise_term[ti] + (flux[ti] / gain_e_per_adu if gain_e_per_adu else 0.0))

    for cond, reason in ((hot, RejectReason.HOT_PIXEL), (sharp & ~hot, RejectReason.SHARP),
                         (extended, RejectReason.EXTENDED), (faint & ~hot & ~sharp & ~extended, RejectReason.FAINT)):
        if np.any(cond):
            rej_x.append((px + pdx)[cond].astype(float))
            rej_y.append((py + pdy)[cond].astype(float))
            rej_r.append(np.full(int(cond.sum()), int(reason)))
    good = ~(hot | sharp | faint | extended)
    flags = np.zeros(n, np.int32)
    flags[merged] |= CentroidFlag.MERGED
    flags[elong] |= CentroidFlag.ELONGATED
    flags[~vstamp.all(axis=(1, 2))] |= CentroidFlag.EDGE
    t3 = time.perf_counter()

    # ---- optional Gaussian refinement ---------------------------------------------------------
    xr, yr = xw.copy(), yw.copy()
    if n and refine == "gaussian" and np.any(good & ~trail):
        gi = np.nonzero(good & ~trail)[0]
        sig0 = np.sqrt(max(psf * psf - 1.0 / 12.0, 0.09))
        p0 = np.column_stack([xw[gi], yw[gi], np.maximum(flux[gi], 1.0), np.full(gi.size, sig0),
                              np.zeros(gi.size)])
        wts = centre_crop(valid_unsat, r)[gi].astype(float)
        p, okf = fit_gaussians(stamp[gi], wts, p0)
        okf &= (np.hypot(p[:, 0] - xw[gi], p[:, 1] - yw[gi]) < np.where(merged[gi], 0.6, 1.5))
        xr[gi[okf]] = p[okf, 0]
        yr[gi[okf]] = p[okf, 1]
        flags[gi[~okf]] |= CentroidFlag.FIT_FAILED
    t4 = time.perf_counter()

    gx = (px + xr)[good]
    gy = (py + yr)[good]
    out = dict(x=gx.astype(float), y=gy.astype(float), flux=flux[good], snr=snr[good], flags=flags[good],
               peak_adu=peak[good], area_px=area[plab[good] - 1].astype(int))

    # ---- saturated stars: one centroid per saturated component -----------------------------------
    if sat_labs.size:
        sx_l, sy_l, sf, ss, sfl, spk, sar = [], [], [], [], [], [], []
        for lab in sat_labs:
            i = lab - 1
            x_lo, y_lo = max(bx[i] - r, 0), max(by[i] - r, 0)
            x_hi, y_hi = min(bx[i] + bw[i] + r, w), min(by[i] + bh[i] + r, h)
            sub = img[y_lo:y_hi, x_lo:x_hi]
            bgs = float(bg.sample(level_f, np.array([bx[i] + 0.5 * bw[i]]), np.array([by[i] + 0.5 * bh[i]]))[0])
            nss = float(bg.sample(noise_r, np.array([bx[i] + 0.5 * bw[i]]), np.array([by[i] + 0.5 * bh[i]]))[0])
            z = sub.astype(np.float32) - bgs
            inside = labels[y_lo:y_hi, x_lo:x_hi] == lab
            # a saturated hot pixel: the brightest pixel outshines its 3×3 neighbourhood
            ky, kx = np.unravel_index(int(np.argmax(np.where(inside, z, -np.inf))), z.shape)
            nb = z[max(ky - 1, 0):ky + 2, max(kx - 1, 0):kx + 2]
            nb_sum = float(np.maximum(nb, 0.0).sum())
            if nb_sum > 0 and z[ky, kx] / nb_sum > max_peak_fraction:
                rej_x.append(np.array([float(x_lo + kx)]))
                rej_y.append(np.array([float(y_lo + ky)]))
                rej_r.append(np.array([int(RejectReason.HOT_PIXEL)]))
                continue
            yy, xx = np.mgrid[y_lo:y_hi, x_lo:x_hi]
            # a cosmic-ray track: the region above half the peak is a line, narrower than any star
            half = inside & (z >= 0.5 * z[ky, kx])
            if np.count_nonzero(half) >= 3:
                cov = np.cov(np.vstack([xx[half], yy[half]]).astype(float), bias=True)
                if np.sqrt(max(np.linalg.eigvalsh(cov)[0], 0.0)) < 0.4:
                    rej_x.append(np.array([float(xx[half].mean())]))
                    rej_y.append(np.array([float(yy[half].mean())]))
                    rej_r.append(np.array([int(RejectReason.SHARP)]))
                    continue
            wz = np.where(inside, np.maximum(z, 0.0), 0.0)
            tot = float(wz.sum())
            if not tot > 0:
                continue
            f_all = float(z.sum())
            sx_l.append(float((wz * xx).sum() / tot))
            sy_l.append(float((wz * yy).sum() / tot))
            sf.append(max(f_all, tot))
            ss.append(sf[-1] / np.sqrt(4.0 * np.pi * psf * psf * nss * nss
                                       + (sf[-1] / gain_e_per_adu if gain_e_per_adu else 0.0)))
            fl = int(CentroidFlag.SATURATED)
            if bx[i] - r < 0 or by[i] - r < 0 or bx[i] + bw[i] + r > w or by[i] + bh[i] + r > h:
                fl |= int(CentroidFlag.EDGE)
            sfl.append(fl)
            spk.append(float(z.max()))
            sar.append(int(area[i]))
        if sx_l:
            add = dict(x=np.array(sx_l), y=np.array(sy_l), flux=np.array(sf), snr=np.array(ss),
                       flags=np.array(sfl, np.int32), peak_adu=np.array(spk), area_px=np.array(sar, int))
            out = {k: np.concatenate([out[k], add[k]]) for k in out}

    order = np.argsort(-out["flux"], kind="stable")
    order = _drop_duplicates(out["x"], out["y"], order)
    if max_stars is not None:
        order = order[:max_stars]
    out = {k: v[order] for k, v in out.items()}
    t5 = time.perf_counter()
    timings.update({"measure": (t3 - t2) * 1e3 + (t5 - t4) * 1e3, "refine": (t4 - t3) * 1e3,
                    "total": (t5 - t0) * 1e3})
    rx = np.concatenate(rej_x) if rej_x else np.zeros(0)
    ry = np.concatenate(rej_y) if rej_y else np.zeros(0)
    rr = np.concatenate(rej_r).astype(int) if rej_r else np.zeros(0, int)
    return CentroidResult(**out, background_adu=level_med, noise_adu=noise_med, background=bg,
                          psf_sigma_px=float(psf), saturation_adu=sat, rejected_x=rx, rejected_y=ry,
                          rejected_reason=rr, timings_ms=timings, shape=(h, w))


__all__ = ["extract_centroids", "CentroidResult", "CentroidFlag", "RejectReason", "REFINE_MODES"]
