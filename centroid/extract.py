"""Star centroid extraction: background → detection → rejection → sub-pixel centroids.

Pixel convention (docs/architecture.md): ``image[y, x]``, x the column, y the row, and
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

This module holds the public API, input validation and stage 1; stage 2 is in
:mod:`startrack.centroid.detect`, stages 3–4 in :mod:`startrack.centroid.stars`
(unsaturated stars) and :mod:`startrack.centroid.saturated`, and the result (flags,
rejections, centroid errors, sorting) in :mod:`startrack.centroid.result`.
"""

from __future__ import annotations

import time

import numpy as np

from startrack.centroid.background import BackgroundMap, background_and_noise, cell_edges, gather_grid, sample_grid
from startrack.centroid.detect import find_stars, label_box_components, label_components
from startrack.centroid.result import (  # noqa: F401 - re-exported (the result's public names; tests import _drop_duplicates here)
    SATURATED_SIGMA_FLOOR_PX,
    SIGMA_FLOOR_PX,
    CentroidFlag,
    CentroidResult,
    RejectReason,
    _append_saturated,
    _brightest_first,
    _drop_duplicates,
    _empty_result,
    _reject_by_area,
    _reject_unsaturated,
    _Rejections,
    _star_flags,
    _unsaturated_columns,
    centroid_sigma_px,
)
from startrack.centroid.saturated import measure_saturated
from startrack.centroid.smooth import box_means_grid, box_sums, column_max, integer_on_grid, scan_frame
from startrack.centroid.stars import measure_stars, refine_gaussian
from startrack.centroid.threshold import threshold_map, threshold_rows

REFINE_MODES = ("none", "gaussian")
_SAMPLES_PER_AXIS = 16  #: background samples per cell and axis (16 → 256 per cell)


_FULL_SCALES = {float(2**b - 1) for b in range(8, 17)} | {float((2**b - 1) * 2 ** (16 - b)) for b in range(8, 17)}


def _auto_saturation(img: np.ndarray, in_dtype, is_integer_valued: bool, col_max=None):
    """The saturation level of ``saturation_adu="auto"`` (see :func:`extract_centroids`).

    ``col_max``: the maxima of the columns of ``img`` when known (else computed here).
    """
    if in_dtype.kind == "b" or not is_integer_valued:
        return None
    if col_max is None:
        col_max = column_max(img)[0]
    vmax = float(col_max.max())
    n_at_max = None
    if in_dtype.kind in "ui":
        full = float(np.iinfo(in_dtype).max)
        if vmax < full and vmax in _FULL_SCALES:  # e.g. a 12-bit sensor in a 16-bit file
            n_at_max = _count_max(img, img.dtype.type(vmax), col_max)
            if n_at_max >= 2:
                return vmax
        return full
    if vmax in _FULL_SCALES:
        return vmax
    if n_at_max is None:
        n_at_max = _count_max(img, img.dtype.type(vmax), col_max)
    if n_at_max >= 3:  # a plateau at the maximum of integer data: clipping
        return vmax
    return None


def _replace_nonfinite(img: np.ndarray):
    """(a copy of the float32 ``img`` with its NaN/inf pixels replaced by the median of the finite ones, their
    number); the image itself when every pixel is bad."""
    fin = np.isfinite(img)
    n_bad = int(img.size - np.count_nonzero(fin))
    if n_bad == img.size:
        return img, n_bad
    img = img.copy()
    img[~fin] = np.median(img[fin])
    return img, n_bad


def _count_max(img, value, col_max) -> int:
    """Number of pixels of ``img`` equal to its maximum ``value``, scanning only the columns whose maximum
    (``col_max``) it is."""
    cols = np.flatnonzero(col_max == value)
    return int(np.count_nonzero(img[:, cols] == value))


def _prepare(image):
    """Validate; returns (img, in_dtype).

    ``img`` is (H, W) uint8/uint16 (kept as is: the kernels read them directly) or float32 (non-finite
    pixels are found and replaced afterwards, :func:`_scan_and_replace`).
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
        return np.ascontiguousarray(a), in_dtype
    return np.ascontiguousarray(a, dtype=np.float32), in_dtype


def _scan(img: np.ndarray, filter_px: int, cell_px: int, integer_valued: bool):
    """One sweep of the image: (column maxima, every pixel finite, the background sub-sample or None).

    The sub-sample (box means and pixels at :func:`sample_grid`, for :func:`_background`) is taken in the
    same sweep when the detection is fused (:func:`_fused_detection`), else it is None.
    """
    if not _fused_detection(img, filter_px):
        return (*column_max(img), None)
    h, w = img.shape
    iy, ix, _ = sample_grid(cell_edges(h, cell_px), cell_edges(w, cell_px), _SAMPLES_PER_AXIS)
    col_max, finite, box, raw = scan_frame(img, filter_px, iy, ix, integer_valued)
    return col_max, finite, [box, raw]


def _scan_and_replace(img: np.ndarray, filter_px: int, cell_px: int):
    """Stage 1's pass over the pixels: (img, n_nonfinite, integer_valued, noise floor, column maxima, samples).

    A float image with NaN/inf pixels gets them replaced (:func:`_replace_nonfinite`) and is scanned again
    (its column maxima and samples are those of the replaced image); when every pixel is bad, the column
    maxima and samples are None.
    """
    integer_valued, noise_floor_adu = _integer_valued_and_noise_floor(img)
    col_max, finite, samples = _scan(img, filter_px, cell_px, integer_valued)
    n_bad = 0
    if not finite:
        img, n_bad = _replace_nonfinite(img)
        if n_bad == img.size:
            return img, n_bad, integer_valued, noise_floor_adu, None, None
        integer_valued, noise_floor_adu = _integer_valued_and_noise_floor(img)
        col_max, _, samples = _scan(img, filter_px, cell_px, integer_valued)
    return img, n_bad, integer_valued, noise_floor_adu, col_max, samples


def _check_options(
    refine,
    k_sigma,
    filter_px,
    min_area_px,
    max_area_px,
    max_stars,
    psf_sigma_px,
    window_radius_px,
    gain_e_per_adu,
    cell_px,
) -> None:
    """Raise ValueError for the first invalid option of :func:`extract_centroids`."""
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


def _integer_valued_and_noise_floor(img: np.ndarray):
    """Whether ``img`` holds integers (probed on a sparse sub-grid), and the noise floor in ADU."""
    h, w = img.shape
    step = (max(1, h // 64), max(1, w // 64))
    integer_valued = img.dtype.kind in "ui" or integer_on_grid(img, *step)
    if integer_valued:
        noise_floor = 1.0 / np.sqrt(12.0)  # quantisation noise of integer ADU
    else:  # float data of any scale: a floor far below its own spread, only to avoid a zero noise
        probe = img[:: step[0], :: step[1]]
        noise_floor = 1e-7 * max(float(np.abs(np.median(probe))), float(np.ptp(probe))) + 1e-30
    return integer_valued, noise_floor


def _saturation_levels(img: np.ndarray, in_dtype, integer_valued: bool, saturation_adu, col_max=None):
    """(saturation level, threshold) in ADU, both None without a saturation level.

    Pixels at or above the threshold are saturated: half an ADU below the level for
    integer data, a relative 1e-6 below it for float data. ``col_max``: as in :func:`_auto_saturation`.
    """
    sat = _auto_saturation(img, in_dtype, integer_valued, col_max) if saturation_adu == "auto" else saturation_adu
    if sat is None:
        return None, None
    sat = float(sat)
    return sat, (sat - 0.5 if integer_valued else sat * (1 - 1e-6))


def _fused_detection(img: np.ndarray, filter_px: int) -> bool:
    """Whether the box means of ``img`` are computed inside the detection kernel (images smoothed by a box no
    larger than twice their sides) rather than as a smoothed image."""
    r = filter_px // 2
    return img.dtype in (np.float32, np.uint16, np.uint8) and r > 0 and min(img.shape) >= 2 * r


def _background(
    img: np.ndarray, filter_px: int, cell_px: int, noise_floor_adu: float, integer_valued: bool = True, samples=None
):
    """Stage 1: the smoothed image and the background map.

    Returns
    -------
    filt : BoxSums or None
        ``img`` smoothed with a ``filter_px`` box (reflected border), as box sums; None when the
        detection computes the box means itself (:func:`_fused_detection`).
    bg : BackgroundMap
        Level of the smoothed image and per-pixel noise of ``img`` per cell of about ``cell_px``, in ADU.
    noise_f : (ny, nx) float32
        Noise of the smoothed image per cell in ADU.

    ``integer_valued``: the pixels are integers (box sums in float32 are exact; else float64). ``samples``:
    the sub-sample of :func:`_scan` when it was taken (fused detection), else None.
    """
    import cv2

    h, w = img.shape
    ye, xe = cell_edges(h, cell_px), cell_edges(w, cell_px)
    iy, ix, _ = sample_grid(ye, xe, _SAMPLES_PER_AXIS)
    if samples is not None:
        filt = None
    elif _fused_detection(img, filter_px):
        filt, samples = None, [box_means_grid(img, filter_px, iy, ix, integer_valued), gather_grid(img, iy, ix)]
    else:
        filt = box_sums(img, filter_px, cv2)
        samples = [filt.scale(gather_grid(filt.sum_adu, iy, ix)), gather_grid(img, iy, ix)]
    level_f, (noise_f, noise_r) = background_and_noise(samples, ye, xe, _SAMPLES_PER_AXIS, sampled=True)
    noise_r = np.maximum(noise_r, np.float32(noise_floor_adu))
    noise_f = np.maximum(noise_f, np.float32(noise_floor_adu / filter_px))
    bg = BackgroundMap(level_adu=level_f, noise_adu=noise_r, y_edges_px=ye, x_edges_px=xe, shape=(h, w))
    return filt, bg, noise_f


def _detect_components(img, filt, bg, noise_f, k_sigma, filter_px, min_area_px, max_area_px, integer_valued):
    """Stage 2's threshold and components: (components, the smoothed image as :class:`BoxSums`)."""
    thr = threshold_rows(bg, noise_f, k_sigma, filter_px)  # separable: the full map is never built
    if filt is None:  # the box means inside the detection kernel (thr is separable then)
        return label_box_components(img, filter_px, thr, min_area_px, max_area_px, integer_valued)
    if thr is None:  # an image narrower than the box filter
        thr = threshold_map(bg, noise_f, k_sigma, filter_px)
    return label_components(filt, thr, min_area_px, max_area_px), filt


def extract_centroids(
    image,
    *,
    k_sigma: float = 5.0,
    min_area_px: int = 2,
    max_area_px: int = 3000,
    max_stars: int | None = None,
    refine: str = "none",
    psf_sigma_px: float | None = None,
    saturation_adu="auto",
    gain_e_per_adu: float | None = None,
    cell_px: int = 64,
    filter_px: int = 3,
    max_peak_fraction: float = 0.7,
    min_width_fraction: float = 0.45,
    merge_fraction: float = 0.1,
    elongation_limit: float = 1.6,
    max_width_factor: float = 2.5,
    min_snr: float = 3.0,
    window_radius_px: int | None = None,
) -> CentroidResult:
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
    t0 = time.perf_counter()
    _check_options(
        refine,
        k_sigma,
        filter_px,
        min_area_px,
        max_area_px,
        max_stars,
        psf_sigma_px,
        window_radius_px,
        gain_e_per_adu,
        cell_px,
    )
    img, in_dtype = _prepare(image)
    img, n_bad, integer_valued, noise_floor_adu, col_max, samples = _scan_and_replace(img, filter_px, cell_px)
    if n_bad == img.size:
        return _empty_result(img.shape, timings={"total": (time.perf_counter() - t0) * 1e3})

    # ---- 1. background and noise ---------------------------------------------------------
    sat, sat_thr = _saturation_levels(img, in_dtype, integer_valued, saturation_adu, col_max)
    filt, bg, noise_f = _background(img, filter_px, cell_px, noise_floor_adu, integer_valued, samples)
    level_med, noise_med = bg.median_level_adu, bg.median_noise_adu
    t1 = time.perf_counter()
    timings = {"background": (t1 - t0) * 1e3}

    # ---- 2. detection ------------------------------------------------------------------
    comps, filt = _detect_components(
        img, filt, bg, noise_f, k_sigma, filter_px, min_area_px, max_area_px, integer_valued
    )
    rejected = _Rejections()
    if comps.n_labels <= 1:
        timings["detect"] = (time.perf_counter() - t1) * 1e3
        timings["total"] = (time.perf_counter() - t0) * 1e3
        return _empty_result(
            img.shape, bg, psf_sigma_px or float("nan"), sat, rejected.arrays(), timings, level_med, noise_med
        )
    _reject_by_area(rejected, comps, min_area_px, max_area_px)
    det = find_stars(img, filt, comps, bg, sat_thr, merge_fraction=merge_fraction, k_sigma=k_sigma)
    t2 = time.perf_counter()
    timings["detect"] = (t2 - t1) * 1e3

    # ---- 3./4. measurement of unsaturated stars ------------------------------------------------
    stars = measure_stars(
        img,
        det,
        bg,
        sat_thr,
        psf_sigma_px=psf_sigma_px,
        window_radius_px=window_radius_px,
        gain_e_per_adu=gain_e_per_adu,
        max_peak_fraction=max_peak_fraction,
        min_width_fraction=min_width_fraction,
        max_width_factor=max_width_factor,
        elongation_limit=elongation_limit,
        min_snr=min_snr,
    )
    _reject_unsaturated(rejected, det, stars)
    good = ~stars.rejected
    flags = _star_flags(det, stars)
    t3 = time.perf_counter()

    # ---- optional Gaussian refinement ---------------------------------------------------------
    dx_px, dy_px = stars.dx_px, stars.dy_px
    if refine == "gaussian":
        dx_px, dy_px, failed = refine_gaussian(stars, good & ~stars.trail, det.merged)
        flags[failed] |= CentroidFlag.FIT_FAILED
    t4 = time.perf_counter()

    # ---- saturated stars (one centroid per saturated component), result ----------------------
    out = _unsaturated_columns(det, stars, dx_px, dy_px, flags, good)
    sat_stars = measure_saturated(
        img,
        comps,
        det.saturated_labels,
        bg,
        psf_sigma_px=stars.psf_sigma_px,
        radius_px=stars.radius_px,
        gain_e_per_adu=gain_e_per_adu,
        max_peak_fraction=max_peak_fraction,
    )
    rejected.add(
        sat_stars.rejected_x_px,
        sat_stars.rejected_y_px,
        np.where(sat_stars.rejected_hot, int(RejectReason.HOT_PIXEL), int(RejectReason.SHARP)),
    )
    out = _brightest_first(_append_saturated(out, sat_stars), max_stars)
    out["sigma_px"] = centroid_sigma_px(
        out["flux"],
        out["snr"],
        stars.psf_sigma_px,
        gain_e_per_adu,
        (out["flags"] & CentroidFlag.SATURATED) != 0,
        image=img,
        x_px=out["x"],
        y_px=out["y"],
        noise_adu=bg.sample(bg.noise_adu, out["x"], out["y"]),
        clean=(out["flags"] == 0) & (out["snr"] >= 20),
        edge=(out["flags"] & CentroidFlag.EDGE) != 0,
    )
    t5 = time.perf_counter()
    timings.update({"measure": (t3 - t2) * 1e3 + (t5 - t4) * 1e3, "refine": (t4 - t3) * 1e3, "total": (t5 - t0) * 1e3})
    rx, ry, rr = rejected.arrays()
    return CentroidResult(
        **out,
        background_adu=level_med,
        noise_adu=noise_med,
        background=bg,
        psf_sigma_px=float(stars.psf_sigma_px),
        saturation_adu=sat,
        rejected_x=rx,
        rejected_y=ry,
        rejected_reason=rr,
        timings_ms=timings,
        shape=img.shape,
    )


__all__ = ["extract_centroids", "CentroidResult", "CentroidFlag", "RejectReason", "REFINE_MODES"]
