"""Sparse detection kernels: threshold crossings as a pixel list, and their 8-connected components.

A star field's detection mask holds well under 1 % of the pixels; scanning the
smoothed image once for the crossings and labelling only those pixels (union-find
on the raster-ordered list) is several times cheaper than a full-frame mask,
connected-component pass and ``nonzero``. numba is used only for these two loops,
which numpy cannot express. Pixel convention of docs/architecture.md: ``image[y, x]``,
x the column, y the row; labels as OpenCV's: 1, 2, … in the raster order of each
component's first pixel, 0 the background.
"""

from __future__ import annotations

import numpy as np

from startrack.centroid.smooth import _reflect, box_mean_segment, kernel_divisor, kernel_image, sum_buffers
from startrack.compiled import njit


@njit(cache=True, nogil=True, inline="always")
def _append_counted(y, mean, thr, ys, xs, n, c):  # pragma: no cover - compiled
    """Append the ``c`` pixels of row ``y`` where ``mean > thr`` (both (W,) float32) to ``ys``, ``xs`` (their first
    ``n`` entries used; grown by doubling when full), scanning the row up to the last of them: ``(ys, xs, n)``
    after."""
    if n + c > ys.size:
        cap = ys.size
        while n + c > cap:
            cap *= 2
        ys2 = np.empty(cap, np.int32)
        xs2 = np.empty(cap, np.int32)
        ys2[:n] = ys[:n]
        xs2[:n] = xs[:n]
        ys = ys2
        xs = xs2
    end = n + c
    x = 0
    while n < end:
        if mean[x] > thr[x]:
            ys[n] = y
            xs[n] = x
            n += 1
        x += 1
    return ys, xs, n


@njit(cache=True, nogil=True, inline="always")
def _append_crossings(y, mean, thr, ys, xs, n):  # pragma: no cover - compiled
    """:func:`_append_counted` of the pixels of row ``y`` where ``mean > thr``, counted first (branch-free).
    Shared by the crossing kernels."""
    c = 0
    for x in range(mean.size):  # branch-free count (vectorised by the compiler)
        c += mean[x] > thr[x]
    if c == 0:
        return ys, xs, n
    return _append_counted(y, mean, thr, ys, xs, n, c)


@njit(cache=True, nogil=True)
def _crossings_kernel(filt, div, thr):  # pragma: no cover - compiled
    h, w = filt.shape
    mean = np.empty(w, np.float32)
    ys = np.empty(4096, np.int32)
    xs = np.empty(4096, np.int32)
    n = 0
    for y in range(h):
        for x in range(w):
            mean[x] = np.float32(filt[y, x] / div)
        ys, xs, n = _append_crossings(y, mean, thr[y], ys, xs, n)
    return ys[:n].copy(), xs[:n].copy()


def threshold_crossings(filt: np.ndarray, thr: np.ndarray, divisor: float = 1.0):
    """(y, x) int32 arrays, in raster order, of the pixels where ``filt / divisor > thr`` (both (H, W) float32;
    the quotient rounded to float32: ``filt`` may hold box sums, :class:`startrack.centroid.smooth.BoxSums`).

    One pass: a branch-free count per row, then a fill of that row if it has crossings.
    """
    return _crossings_kernel(
        np.ascontiguousarray(filt, np.float32), np.float32(divisor), np.ascontiguousarray(thr, np.float32)
    )


@njit(cache=True, nogil=True, inline="always")
def _threshold_row(y, rows, i0, i1, b0, b1, row_add, col_add, corner, out):  # pragma: no cover - compiled
    """Row ``y`` of the separable threshold map (see :class:`startrack.centroid.detect.ThresholdRows`)."""
    h = i0.size
    w = out.size
    r = corner.shape[0]
    r0 = rows[i0[y]]
    r1 = rows[i1[y]]
    c0 = b0[y]
    c1 = b1[y]
    ra = row_add[y]
    for x in range(w):
        out[x] = (r0[x] * c0 + r1[x] * c1 + ra) + col_add[x]
    dy = y if y < r else (h - 1 - y if y >= h - r else -1)
    if dy >= 0:
        for dx in range(r):
            out[dx] += corner[dy, dx]
            out[w - 1 - dx] += corner[dy, dx]


@njit(cache=True, nogil=True)
def _crossings_rows_kernel(filt, div, rows, i0, i1, b0, b1, row_add, col_add, corner):  # pragma: no cover
    h, w = filt.shape
    thr = np.empty(w, np.float32)
    mean = np.empty(w, np.float32)
    ys = np.empty(4096, np.int32)
    xs = np.empty(4096, np.int32)
    n = 0
    for y in range(h):
        _threshold_row(y, rows, i0, i1, b0, b1, row_add, col_add, corner, thr)
        for x in range(w):
            mean[x] = np.float32(filt[y, x] / div)
        ys, xs, n = _append_crossings(y, mean, thr, ys, xs, n)
    return ys[:n].copy(), xs[:n].copy()


def threshold_crossings_rows(filt: np.ndarray, rows, i0, i1, b0, b1, row_add, col_add, corner, divisor: float = 1.0):
    """:func:`threshold_crossings` against a separable threshold map, built one row at a time.

    The arguments after ``filt`` are the fields of :class:`startrack.centroid.detect.ThresholdRows`.
    """
    f32 = np.float32
    return _crossings_rows_kernel(
        np.ascontiguousarray(filt, f32),
        f32(divisor),
        np.ascontiguousarray(rows, f32),
        np.asarray(i0, np.int64),
        np.asarray(i1, np.int64),
        np.asarray(b0, f32),
        np.asarray(b1, f32),
        np.asarray(row_add, f32),
        np.asarray(col_add, f32),
        np.ascontiguousarray(corner, f32),
    )


@njit(cache=True, nogil=True)
def _box_crossings_rows_kernel(
    img, r, div, col, acc, rows, i0, i1, b0, b1, row_add, col_add, corner
):  # pragma: no cover
    """:func:`_crossings_rows_kernel` on the box means of ``img`` computed row by row (never stored)."""
    h, w = img.shape
    thr = np.empty(w, np.float32)
    mean = np.empty(w, np.float32)
    ys = np.empty(4096, np.int32)
    xs = np.empty(4096, np.int32)
    n = 0
    for y in range(h):
        _threshold_row(y, rows, i0, i1, b0, b1, row_add, col_add, corner, thr)
        box_mean_segment(img, y, 0, w, r, div, col, acc, mean)
        ys, xs, n = _append_crossings(y, mean, thr, ys, xs, n)
    return ys[:n].copy(), xs[:n].copy()


@njit(cache=True, nogil=True)
def _box3_crossings_rows_kernel(img, div, col, rows, i0, i1, b0, b1, row_add, col_add, corner):  # pragma: no cover
    """:func:`_box_crossings_rows_kernel` for the 3×3 box (r = 1) with the row's column sums in one loop and its
    horizontal sum, mean, threshold and whether any pixel crosses in another: the same additions in the same
    order (columns top to bottom into ``col``, then left to right), the same quotient and threshold
    arithmetic, so the same crossings."""
    h, w = img.shape
    thr = np.empty(w, np.float32)
    mean = np.empty(w, np.float32)
    ys = np.empty(4096, np.int32)
    xs = np.empty(4096, np.int32)
    n = 0
    inv = -div  # div < 0: minus the reciprocal to multiply by (see smooth._div)
    for y in range(h):
        top = img[_reflect(y - 1, h)]
        mid = img[y]
        bot = img[_reflect(y + 1, h)]
        for x in range(w):  # smooth._sum3, inlined
            col[x + 1] = top[x]
            col[x + 1] += mid[x]
            col[x + 1] += bot[x]
        col[0] = col[1]  # BORDER_REFLECT: column -1 is column 0, column w is column w - 1
        col[w + 1] = col[w]
        r0 = rows[i0[y]]
        r1 = rows[i1[y]]
        c0 = b0[y]
        c1 = b1[y]
        ra = row_add[y]
        hit = False  # a flag, not a count: an int64 count keeps the loop to four lanes
        for x in range(w):
            s = col[x]
            s += col[x + 1]
            s += col[x + 2]
            m = np.float32(s / div) if div > 0 else np.float32(s * inv)
            t = (r0[x] * c0 + r1[x] * c1 + ra) + col_add[x]
            mean[x] = m
            thr[x] = t
            hit |= m > t
        border = y < 1 or y >= h - 1
        if border:  # the corner terms of the border rows (_threshold_row), added after the flag: re-tested
            thr[0] += corner[0, 0]
            thr[w - 1] += corner[0, 0]
        if border or hit:
            ys, xs, n = _append_crossings(y, mean, thr, ys, xs, n)
    return ys[:n].copy(), xs[:n].copy()


def box_threshold_crossings_rows(
    img: np.ndarray, filter_px: int, rows, i0, i1, b0, b1, row_add, col_add, corner, exact_float32: bool = True
):
    """:func:`threshold_crossings_rows` of the ``filter_px`` box means of a float32 image, computed on the fly
    (:func:`startrack.centroid.smooth.box_mean_segment`: no smoothed image is written). ``exact_float32``:
    the pixels are integers (float32 sums are exact), else the sums are float64."""
    f32 = np.float32
    img, sign = kernel_image(img)
    col, acc = sum_buffers(img.shape[1], filter_px, exact_float32 or sign < 0)
    if filter_px == 3 and min(img.shape) >= 2:
        return _box3_crossings_rows_kernel(
            img,
            kernel_divisor(filter_px, sign),
            col,
            np.ascontiguousarray(rows, f32),
            np.asarray(i0, np.int64),
            np.asarray(i1, np.int64),
            np.asarray(b0, f32),
            np.asarray(b1, f32),
            np.asarray(row_add, f32),
            np.asarray(col_add, f32),
            np.ascontiguousarray(corner, f32),
        )
    return _box_crossings_rows_kernel(
        img,
        filter_px // 2,
        kernel_divisor(filter_px, sign),
        col,
        acc,
        np.ascontiguousarray(rows, f32),
        np.asarray(i0, np.int64),
        np.asarray(i1, np.int64),
        np.asarray(b0, f32),
        np.asarray(b1, f32),
        np.asarray(row_add, f32),
        np.asarray(col_add, f32),
        np.ascontiguousarray(corner, f32),
    )


@njit(cache=True, nogil=True)
def _find(parent, i):  # pragma: no cover - compiled
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@njit(cache=True, nogil=True)
def _union(parent, a, b):  # pragma: no cover - compiled
    ra = _find(parent, a)
    rb = _find(parent, b)
    if ra < rb:
        parent[rb] = ra
    elif rb < ra:
        parent[ra] = rb


@njit(cache=True, nogil=True)
def _label_kernel(ys, xs):  # pragma: no cover - compiled
    n = ys.size
    parent = np.arange(n)
    prev_lo = 0  # first pixel of the previous row
    prev_hi = 0  # one past its last pixel
    row_lo = 0
    p = 0
    for i in range(n):
        y = ys[i]
        x = xs[i]
        if i == 0 or y != ys[i - 1]:  # a new row
            if i > 0 and ys[i - 1] == y - 1:
                prev_lo, prev_hi = row_lo, i
            else:
                prev_lo, prev_hi = i, i
            row_lo = i
            p = prev_lo
        if i > row_lo and xs[i - 1] == x - 1:
            _union(parent, i, i - 1)
        while p < prev_hi and xs[p] < x - 1:
            p += 1
        q = p
        while q < prev_hi and xs[q] <= x + 1:
            _union(parent, i, q)
            q += 1
    # final labels 1.. in the order of each component's first (raster) pixel
    lab = np.zeros(n, np.int32)
    root_lab = np.zeros(n, np.int32)
    n_lab = 0
    for i in range(n):
        r = _find(parent, i)
        if root_lab[r] == 0:
            n_lab += 1
            root_lab[r] = n_lab
        lab[i] = root_lab[r]
    area = np.zeros(n_lab, np.int32)
    x0 = np.full(n_lab, 2**30, np.int32)
    y0 = np.full(n_lab, 2**30, np.int32)
    x1 = np.full(n_lab, -1, np.int32)
    y1 = np.full(n_lab, -1, np.int32)
    for i in range(n):
        k = lab[i] - 1
        area[k] += 1
        x0[k] = min(x0[k], xs[i])
        x1[k] = max(x1[k], xs[i])
        y0[k] = min(y0[k], ys[i])
        y1[k] = max(y1[k], ys[i])
    return lab, area, x0, y0, x1 - x0 + 1, y1 - y0 + 1


def label_pixels(ys: np.ndarray, xs: np.ndarray):
    """8-connected components of a raster-ordered pixel list.

    Parameters
    ----------
    ys, xs : (P,) int32
        Pixel rows and columns, sorted by row, then column (as :func:`threshold_crossings` gives them).

    Returns
    -------
    label : (P,) int32
        Component label of every pixel, 1 … n in the raster order of the components' first pixels.
    area_px, left_px, top_px, width_px, height_px : (n,) int32
        Pixels per component and bounding box (column, row of the top-left pixel; size).
    """
    return _label_kernel(np.ascontiguousarray(ys, np.int32), np.ascontiguousarray(xs, np.int32))


__all__ = ["threshold_crossings", "threshold_crossings_rows", "box_threshold_crossings_rows", "label_pixels"]
