"""The detection image: the image smoothed with a square box, held as box sums and their divisor.

Stage 1 of :func:`startrack.centroid.extract_centroids` smooths the image with a ``filter_px``
box (reflected border, OpenCV's ``BORDER_REFLECT``). The box *mean* in ADU at a pixel is
``float32(sum / divisor)``; it is computed only where it is used (the detection kernel, the
background's sub-sample, the local maxima of the components), which saves a full-image
division pass. Pixel convention of docs/architecture.md: ``image[y, x]``, x the column, y the row.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from startrack.compiled import njit


@dataclass(frozen=True)
class BoxSums:
    """The smoothed image as box sums.

    Attributes
    ----------
    sum_adu : (H, W) float32
        Box sums of the image (ADU), or box means when ``divisor`` is 1.
    divisor : numpy.float32
        The box mean is ``sum_adu / divisor`` rounded to float32 (the correctly rounded quotient).
    """

    sum_adu: np.ndarray
    divisor: np.float32

    @property
    def shape(self) -> tuple:
        return self.sum_adu.shape

    def at(self, y_px, x_px) -> np.ndarray:
        """Box means (float32, ADU) at integer pixels ``(y_px, x_px)``."""
        return self.sum_adu[y_px, x_px] / self.divisor

    def scale(self, values: np.ndarray) -> np.ndarray:
        """Box sums ``values`` (float32, e.g. gathered from ``sum_adu``) as means, in place."""
        if self.divisor != 1:
            np.divide(values, self.divisor, out=values)
        return values

    def mean(self) -> np.ndarray:
        """The (H, W) float32 box-mean image (a full-image pass: for tests and inspection)."""
        return self.scale(self.sum_adu.copy()) if self.divisor != 1 else self.sum_adu


def box_sums(img: np.ndarray, filter_px: int, cv2=None) -> BoxSums:
    """The ``filter_px`` box smoothing of ``img`` (reflected border) as :class:`BoxSums`.

    float32 images are summed with a separable filter of ones (OpenCV's box filter of float32
    accumulates in float64, 2-3x slower); for integer-valued pixels the sums are exact, so the
    means are the correctly rounded ones, those of the box filter. Integer images (uint8, uint16)
    go through OpenCV's integer box filter, normalised (divisor 1). ``filter_px`` 1: the image itself.
    """
    if cv2 is None:
        import cv2
    one = np.float32(1.0)
    if filter_px <= 1:
        return BoxSums(img.astype(np.float32, copy=False), one)
    if img.dtype != np.float32:
        mean = cv2.boxFilter(img, cv2.CV_32F, (filter_px, filter_px), normalize=True, borderType=cv2.BORDER_REFLECT)
        return BoxSums(mean, one)
    ones = np.ones(filter_px, np.float32)
    sums = cv2.sepFilter2D(img, cv2.CV_32F, ones, ones, borderType=cv2.BORDER_REFLECT)
    return BoxSums(sums, np.float32(filter_px * filter_px))


# ---- the box means computed in the kernels (float32 images): one arithmetic for every use ------------------
# The sum of a pixel's box is accumulated the rows of the box first (top to bottom), then the columns (left
# to right); the mean is the sum / divisor, rounded to float32 (correctly rounded). Sums are float32 for
# integer-valued pixels (exact below 2^24 / area: the means are those of OpenCV's box filter) and float64
# for other values (OpenCV's float32 box filter accumulates in float64 too: the same means but for
# rounding ties).


@njit(cache=True, nogil=True)
def _reflect(i, n):  # pragma: no cover - compiled
    """``cv2.BORDER_REFLECT`` index (fedcba|abcdef) for -n <= i < 2n."""
    if i < 0:
        return -i - 1
    if i >= n:
        return 2 * n - 1 - i
    return i


@njit(cache=True, nogil=True)
def _sum3(a, b, c, out, n):  # pragma: no cover - compiled
    """``out[k] = (a[k] + b[k]) + c[k]`` in the precision of ``out``."""
    for k in range(n):
        out[k] = a[k]
        out[k] += b[k]
        out[k] += c[k]


@njit(cache=True, nogil=True)
def _add(a, out, n):  # pragma: no cover - compiled
    for k in range(n):
        out[k] += a[k]


@njit(cache=True, nogil=True)
def _div(acc, div, out, n):  # pragma: no cover - compiled
    """``out = acc / div``; a negative ``div`` is minus the reciprocal to multiply by (``out = acc · (−div)``,
    OpenCV's normalisation of integer images: float32 sum times the float32 reciprocal of the area)."""
    if div < 0:
        inv = -div
        for k in range(n):
            out[k] = acc[k] * inv
    else:
        for k in range(n):
            out[k] = acc[k] / div


@njit(cache=True, nogil=True)
def _edge_column(img, y, r, x, col, k):  # pragma: no cover - compiled
    """``col[k]``: the sum of column ``x`` over rows y - r .. y + r (reflected), top to bottom."""
    h = img.shape[0]
    col[k] = img[_reflect(y - r, h), x]
    for d in range(1, 2 * r + 1):
        col[k] += img[_reflect(y - r + d, h), x]


@njit(cache=True, nogil=True)
def box_mean_segment(img, y, x0, x1, r, div, col, acc, out):  # pragma: no cover - compiled
    """``out[:x1 - x0]`` = the (2r+1)² box means of row ``y`` at columns ``x0 <= x < x1`` (float32).

    ``img`` (H, W) float32, uint16 or uint8; ``col`` and ``acc`` buffers of at least x1 - x0 + 2r in the
    precision of the sums (float32, exact for integer pixels, or float64); ``div`` the box area (float32),
    or minus its float32 reciprocal (:func:`_div`). The column sums
    inside the image are vector loops over rows; the (at most 2r) columns beyond the border are
    reflected, with the same order of additions.
    """
    h, w = img.shape
    n = x1 - x0 + 2 * r
    a = x0 - r
    lo, hi = max(a, 0), min(a + n, w)
    k0, m_in = lo - a, hi - lo
    c = col[k0:]
    if r == 1:
        _sum3(img[_reflect(y - 1, h)][lo:hi], img[y][lo:hi], img[_reflect(y + 1, h)][lo:hi], c, m_in)
    else:
        c[:m_in] = img[_reflect(y - r, h)][lo:hi]
        for d in range(1, 2 * r + 1):
            _add(img[_reflect(y - r + d, h)][lo:hi], c, m_in)
    for k in range(k0):  # the columns beyond the left border, then beyond the right one
        _edge_column(img, y, r, _reflect(a + k, w), col, k)
    for k in range(k0 + m_in, n):
        _edge_column(img, y, r, _reflect(a + k, w), col, k)
    m = x1 - x0
    if r == 1:
        _sum3(col[0:], col[1:], col[2:], acc, m)
    else:
        acc[:m] = col[:m]
        for j in range(1, 2 * r + 1):
            _add(col[j:], acc, m)
    _div(acc, div, out, m)


@njit(cache=True, nogil=True)
def _box_means_grid(img, r, div, iy, ix, col, acc):  # pragma: no cover - compiled
    """(len(iy), len(ix)) float32 box means at the pixels ``np.ix_(iy, ix)`` (one row pass per sampled row)."""
    h, w = img.shape
    out = np.empty((iy.size, ix.size), np.float32)
    row = np.empty(w, np.float32)
    for i in range(iy.size):
        box_mean_segment(img, iy[i], 0, w, r, div, col, acc, row)
        for j in range(ix.size):
            out[i, j] = row[ix[j]]
    return out


#: spans on a row closer than this (px) are computed as one segment (a segment costs about as much as
#: the box means of ~50 px computed in passing)
_SPAN_GAP_PX = 16


@njit(cache=True, nogil=True)
def _row_spans(h, x_lo, y_lo, x_hi, y_hi):  # pragma: no cover - compiled
    """The rectangles' spans bucketed by row, in the order of their left ends: ``(start, end, lo, hi)``, row
    y's spans ``[lo[i], hi[i])`` for ``start[y] <= i < end[y]``."""
    start = np.zeros(h + 1, np.int64)
    for k in range(x_lo.size):
        if x_hi[k] > x_lo[k]:
            for y in range(y_lo[k], y_hi[k]):
                start[y + 1] += 1
    for y in range(h):
        start[y + 1] += start[y]
    pos = start[:-1].copy()
    lo = np.empty(start[h], np.int64)
    hi = np.empty(start[h], np.int64)
    for k in np.argsort(x_lo, kind="mergesort"):
        if x_hi[k] > x_lo[k]:
            for y in range(y_lo[k], y_hi[k]):
                lo[pos[y]] = x_lo[k]
                hi[pos[y]] = x_hi[k]
                pos[y] += 1
    return start, pos, lo, hi


@njit(cache=True, nogil=True)
def _fill_box_means(img, r, div, out, x_lo, y_lo, x_hi, y_hi, col, acc):  # pragma: no cover - compiled
    """Write the box means into ``out`` (H, W) float32 inside the rectangles ``[y_lo, y_hi) × [x_lo, x_hi)``.

    Row by row over the union of the rectangles' spans on that row (a mean does not depend on the segment it
    is computed in): the spans are bucketed by row in the order of their left ends (one sort of the
    rectangles), then merged left to right, across gaps below ``_SPAN_GAP_PX``. A 3×3 segment (r = 1) is
    :func:`box_mean_segment`'s arithmetic written out in the loop, without array views or a helper's call:
    each array a view makes or a helper (even an inlined one) receives counts a reference, an atomic add,
    per segment, which took half of this function's time on granasat's frames (~1000 rectangles). The same
    additions in the same order (the columns top to bottom into ``col``, then left to right; the column
    beyond a border is the border's, ``BORDER_REFLECT``) and the same quotient (:func:`_div`).
    """
    h, w = img.shape
    start, pos, lo, hi = _row_spans(h, x_lo, y_lo, x_hi, y_hi)
    for y in range(h):
        i, end = start[y], pos[y]
        while i < end:
            a, b = lo[i], hi[i]
            i += 1
            while i < end and lo[i] <= b + _SPAN_GAP_PX:
                b = max(b, hi[i])
                i += 1
            if r == 1:  # box_mean_segment's arithmetic for the 3×3 box, written out here (see the docstring)
                yt, yb = _reflect(y - 1, h), _reflect(y + 1, h)
                n = b - a + 2
                c_lo, c_hi = max(a - 1, 0), min(b + 1, w)
                k0 = c_lo - (a - 1)
                for x in range(c_lo, c_hi):
                    k = x - c_lo + k0
                    col[k] = img[yt, x]
                    col[k] += img[y, x]
                    col[k] += img[yb, x]
                if a == 0:
                    col[0] = col[1]
                if b == w:
                    col[n - 1] = col[n - 2]
                if div < 0:
                    inv = -div
                    for k in range(b - a):
                        s = col[k]
                        s += col[k + 1]
                        s += col[k + 2]
                        out[y, a + k] = s * inv
                else:
                    for k in range(b - a):
                        s = col[k]
                        s += col[k + 1]
                        s += col[k + 2]
                        out[y, a + k] = s / div
            else:
                box_mean_segment(img, y, a, b, r, div, col, acc, out[y, a:])


@njit(cache=True, nogil=True, inline="always")
def _column_max_rows(row, cmax, z, w):  # pragma: no cover - compiled
    """``cmax = np.maximum(cmax, row)`` and ``z += row - row`` elementwise (vector loops: no reduction order).

    The maxima by ``np.maximum`` (NaN propagates): a loop of compares and selects, which keeps the maximum
    where the pixel is NaN, compiles to scalar code on float32 (~0.55 ms a 1024² frame, ~0.1 ms so).
    """
    np.maximum(cmax, row, cmax)
    for x in range(w):
        v = row[x]
        z[x] += v - v


@njit(cache=True, nogil=True)
def _column_max_kernel(img):  # pragma: no cover - compiled
    h, w = img.shape
    cmax = img[0].copy()
    z = np.zeros(w, img.dtype)
    for y in range(h):
        _column_max_rows(img[y], cmax, z, w)
    finite = True
    for x in range(w):
        finite &= z[x] == 0
    return cmax, finite


def column_max(img: np.ndarray):
    """(the maxima of the columns of a C-contiguous (H, W) image, whether every pixel is finite), one pass.

    The maxima are exact for finite images (a column holding NaN has NaN for its maximum; any NaN or
    infinite pixel shows in ``finite``): the image's maximum is theirs, and the pixels equal to it lie in
    the columns that reach it.
    """
    return _column_max_kernel(img)


@njit(cache=True, nogil=True)
def _integer_grid_kernel(img, sy, sx):  # pragma: no cover - compiled
    h, w = img.shape
    for y in range(0, h, sy):
        row = img[y]
        for x in range(0, w, sx):
            v = row[x]
            if v != np.rint(v):
                return False
    return True


def integer_on_grid(img: np.ndarray, step_y: int, step_x: int) -> bool:
    """Whether every pixel ``img[::step_y, ::step_x]`` of a C-contiguous float image is an integer (or infinite),
    as ``np.all(probe == np.round(probe))``; stops at the first that is not."""
    return bool(_integer_grid_kernel(img, int(step_y), int(step_x)))


@njit(cache=True, nogil=True, inline="always")
def _box3_at(img, y, ix, div, col, out, raw):  # pragma: no cover - compiled
    """``out[j]`` = the 3×3 box mean of row ``y`` at column ``ix[j]`` (the arithmetic of
    :func:`_fill_box_means`' 3×3 segments, the columns summed over the whole row, the means only at ``ix``),
    ``raw[j]`` = the pixel there."""
    h, w = img.shape
    top = img[_reflect(y - 1, h)]
    mid = img[y]
    bot = img[_reflect(y + 1, h)]
    for x in range(w):
        col[x + 1] = top[x]
        col[x + 1] += mid[x]
        col[x + 1] += bot[x]
    col[0] = col[1]
    col[w + 1] = col[w]
    inv = -div
    for j in range(ix.size):
        k = ix[j]
        s = col[k]
        s += col[k + 1]
        s += col[k + 2]
        out[j] = s * inv if div < 0 else s / div
        raw[j] = mid[k]


@njit(cache=True, nogil=True)
def _scan_kernel(img, r, div, iy, ix, col, acc):  # pragma: no cover - compiled
    """:func:`_column_max_kernel`, :func:`_box_means_grid` and the raw pixels at ``np.ix_(iy, ix)`` in one
    sweep of the rows (``iy`` ascending): each row is read from memory once."""
    h, w = img.shape
    cmax = img[0].copy()
    z = np.zeros(w, img.dtype)
    box = np.empty((iy.size, ix.size), np.float32)
    raw = np.empty((iy.size, ix.size), np.float32)
    row = np.empty(w, np.float32)
    i = 0
    for y in range(h):
        _column_max_rows(img[y], cmax, z, w)
        while i < iy.size and iy[i] == y:
            if r == 1:
                _box3_at(img, y, ix, div, col, box[i], raw[i])
            else:
                box_mean_segment(img, y, 0, w, r, div, col, acc, row)
                for j in range(ix.size):
                    box[i, j] = row[ix[j]]
                    raw[i, j] = img[y, ix[j]]
            i += 1
    finite = True
    for x in range(w):
        finite &= z[x] == 0
    return cmax, finite, box, raw


def scan_frame(img: np.ndarray, filter_px: int, iy: np.ndarray, ix: np.ndarray, exact_float32: bool = True):
    """One sweep of a C-contiguous (H, W) image: :func:`column_max` and the background sub-sample.

    Returns (column maxima, every pixel finite, box means (float32, ADU) at ``np.ix_(iy, ix)`` as
    :func:`box_means_grid`, the pixels there as float32). ``iy`` ascending, ``filter_px`` > 1 and
    ``img`` float32, uint16 or uint8 (:func:`startrack.centroid.extract._fused_detection`).
    """
    img, sign = kernel_image(img)
    col, acc = sum_buffers(img.shape[1], filter_px, exact_float32 or sign < 0)
    i64 = np.int64
    div = kernel_divisor(filter_px, sign)
    return _scan_kernel(img, filter_px // 2, div, np.asarray(iy, i64), np.asarray(ix, i64), col, acc)


def sum_buffers(width_px: int, filter_px: int, exact_float32: bool):
    """The two accumulator buffers of :func:`box_mean_segment` for rows of ``width_px``: float32 when
    ``exact_float32`` (integer-valued pixels: exact sums), else float64."""
    dt = np.float32 if exact_float32 else np.float64
    n = width_px + 2 * (filter_px // 2)
    return np.empty(n, dt), np.empty(n, dt)


def kernel_image(img: np.ndarray):
    """(image, divisor sign) for the kernels: uint8/uint16 images as they are (their means as OpenCV's box
    filter of integer images: sum times the float32 reciprocal, sign -1; OpenCV rounds the columns its
    vector loop leaves to a scalar tail from float64 instead, within an ulp), others as float32 (correctly
    rounded quotient, sign 1)."""
    if img.dtype in (np.uint8, np.uint16):
        return np.ascontiguousarray(img), -1
    return np.ascontiguousarray(img, np.float32), 1


def kernel_divisor(filter_px: int, sign: int) -> np.float32:
    """The ``div`` argument of :func:`box_mean_segment` (see :func:`kernel_image`)."""
    area = filter_px * filter_px
    return np.float32(area) if sign > 0 else -np.float32(1.0 / area)


def box_means_grid(img: np.ndarray, filter_px: int, iy: np.ndarray, ix: np.ndarray, exact_float32: bool = True):
    """Box means (float32, ADU) of an image at the pixels ``np.ix_(iy, ix)`` (a background sub-sample).

    ``exact_float32``: the pixels are integers (sums in float32 are exact), else the sums are float64.
    """
    img, sign = kernel_image(img)
    col, acc = sum_buffers(img.shape[1], filter_px, exact_float32 or sign < 0)
    i64 = np.int64
    div = kernel_divisor(filter_px, sign)
    return _box_means_grid(img, filter_px // 2, div, np.asarray(iy, i64), np.asarray(ix, i64), col, acc)


def box_means_in_boxes(img: np.ndarray, filter_px: int, x_lo, y_lo, x_hi, y_hi, exact_float32: bool = True) -> BoxSums:
    """The box means of an image as :class:`BoxSums` (divisor 1) holding them only inside the
    rectangles ``[y_lo, y_hi) × [x_lo, x_hi)`` (px, clipped to the image; elsewhere undefined).
    ``exact_float32``: as in :func:`box_means_grid`."""
    h, w = img.shape
    out = np.empty((h, w), np.float32)  # pages never written are never touched
    i64 = np.int64
    img, sign = kernel_image(img)
    col, acc = sum_buffers(w, filter_px, exact_float32 or sign < 0)
    _fill_box_means(
        img,
        filter_px // 2,
        kernel_divisor(filter_px, sign),
        out,
        np.clip(np.asarray(x_lo, i64), 0, w),
        np.clip(np.asarray(y_lo, i64), 0, h),
        np.clip(np.asarray(x_hi, i64), 0, w),
        np.clip(np.asarray(y_hi, i64), 0, h),
        col,
        acc,
    )
    return BoxSums(out, np.float32(1.0))


__all__ = [
    "BoxSums",
    "box_sums",
    "column_max",
    "integer_on_grid",
    "scan_frame",
    "box_means_grid",
    "box_means_in_boxes",
    "kernel_image",
    "kernel_divisor",
]
