"""Star detection: connected components of the threshold mask, saturated components, one peak per star.

The threshold map itself is :mod:`startrack.centroid.threshold`.

Stage 2 of :func:`startrack.centroid.extract_centroids` (see there for the
whole pipeline). Pixel convention of docs/architecture.md: ``image[y, x]``, x the column,
y the row. Component labels follow OpenCV: 0 is the background, component
``l ≥ 1`` is row ``l − 1`` of the per-component arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from startrack.centroid.background import BackgroundMap
from startrack.centroid.smooth import BoxSums, box_means_in_boxes
from startrack.centroid.sparse import (
    box_threshold_crossings_rows,
    label_pixels,
    threshold_crossings,
    threshold_crossings_rows,
)
from startrack.centroid.threshold import ThresholdRows
from startrack.compiled import njit


@dataclass
class Components:
    """8-connected components of the detection mask.

    Attributes
    ----------
    n_labels : int
        Number of labels including the background (0).
    area_px : (n_labels − 1,) int32
        Pixels per component.
    left_px, top_px, width_px, height_px : (n_labels − 1,) int32
        Bounding box of each component (column, row of its top-left pixel; size).
    accepted : (n_labels − 1,) bool
        Area within [``min_area_px``, ``max_area_px``].
    pixel_x_px, pixel_y_px, pixel_label : (P,) int32
        Every pixel of the mask (raster order) with its label.
    """

    n_labels: int
    area_px: np.ndarray
    left_px: np.ndarray
    top_px: np.ndarray
    width_px: np.ndarray
    height_px: np.ndarray
    accepted: np.ndarray
    pixel_x_px: np.ndarray
    pixel_y_px: np.ndarray
    pixel_label: np.ndarray


@dataclass
class Detections:
    """Stars found in the components: one peak pixel per unsaturated star, saturated components apart.

    Attributes
    ----------
    components : Components
        The components of the detection mask.
    saturated : (n_labels − 1,) bool
        Components holding a saturated pixel, or flat-topped (clipped).
    pixel_x_px, pixel_y_px, pixel_label : (P,) int32
        Pixels of the accepted, unsaturated components, with their labels.
    peak_x_px, peak_y_px, peak_label : (N,) int32
        Peak pixel of each unsaturated star and the label of its component.
    merged : (N,) bool
        The star's component holds more than one star.
    saturated_labels : (S,) int
        Labels of the accepted saturated components (one star each).
    """

    components: Components
    saturated: np.ndarray
    pixel_x_px: np.ndarray
    pixel_y_px: np.ndarray
    pixel_label: np.ndarray
    peak_x_px: np.ndarray
    peak_y_px: np.ndarray
    peak_label: np.ndarray
    merged: np.ndarray
    saturated_labels: np.ndarray


def label_components(filt, thr, min_area_px: int, max_area_px: int) -> Components:
    """8-connected components of the pixels with ``filt > thr`` (the detection mask).

    ``filt`` is the smoothed image: (H, W) float32, or its box sums (:class:`BoxSums`, compared as
    means). ``thr`` is the (H, W) float32 threshold map or its separable form (:class:`ThresholdRows`,
    never expanded to a full image). A component is accepted if its area is within
    [``min_area_px``, ``max_area_px``]. The crossings are found and labelled as a sparse pixel
    list (:mod:`startrack.centroid.sparse`), several times cheaper than a full-frame mask and
    connected-component pass (no label image).
    """
    sums, div = (filt.sum_adu, filt.divisor) if isinstance(filt, BoxSums) else (filt, 1.0)
    if isinstance(thr, ThresholdRows):
        ys, xs = threshold_crossings_rows(
            sums, thr.rows, thr.i0, thr.i1, thr.b0, thr.b1, thr.row_add, thr.col_add, thr.corner, divisor=div
        )
    else:
        ys, xs = threshold_crossings(sums, thr, divisor=div)
    return _components(ys, xs, min_area_px, max_area_px)


def label_box_components(
    img: np.ndarray,
    filter_px: int,
    thr: ThresholdRows,
    min_area_px: int,
    max_area_px: int,
    exact_float32: bool = True,
):
    """:func:`label_components` of the ``filter_px`` box means of a float32 image, computed on the fly.

    Returns the components and the box means (:class:`BoxSums`) inside the bounding boxes of the accepted
    components grown by 2 px (what :func:`find_stars` reads: 5×5 maxima); the rest of the smoothed image is
    never computed. ``exact_float32``: the pixels are integers (float32 sums are exact; else float64).
    """
    ys, xs = box_threshold_crossings_rows(
        img, filter_px, thr.rows, thr.i0, thr.i1, thr.b0, thr.b1, thr.row_add, thr.col_add, thr.corner, exact_float32
    )
    comps = _components(ys, xs, min_area_px, max_area_px)
    a = comps.accepted
    x0, y0 = comps.left_px[a].astype(np.int64) - 2, comps.top_px[a].astype(np.int64) - 2
    x1, y1 = x0 + comps.width_px[a] + 4, y0 + comps.height_px[a] + 4
    return comps, box_means_in_boxes(img, filter_px, x0, y0, x1, y1, exact_float32)


def _components(ys, xs, min_area_px: int, max_area_px: int) -> Components:
    """:class:`Components` of the raster-ordered crossing pixels ``ys, xs``."""
    lab, area, left, top, width, height = label_pixels(ys, xs)
    return Components(
        n_labels=int(area.size) + 1,
        area_px=area,
        left_px=left,
        top_px=top,
        width_px=width,
        height_px=height,
        accepted=(area >= min_area_px) & (area <= max_area_px),
        pixel_x_px=xs,
        pixel_y_px=ys,
        pixel_label=lab,
    )


def _reach_saturation(img: np.ndarray, comps: Components, sat_thr: float | None) -> np.ndarray:
    """(n_labels − 1,) bool: components holding a pixel at or above ``sat_thr`` (ADU)."""
    comp_sat = np.zeros(comps.n_labels - 1, bool)
    if sat_thr is not None and comps.pixel_label.size:
        # numpy compares a float32 image with a Python float in float32, an integer image in float64
        thr = np.float32(sat_thr) if img.dtype == np.float32 else np.float64(sat_thr)
        _mark_reaching(np.ascontiguousarray(img), comps.pixel_x_px, comps.pixel_y_px, comps.pixel_label, thr, comp_sat)
    return comp_sat


@njit(cache=True, nogil=True)
def _mark_reaching(img, xs, ys, labels, thr, out):  # pragma: no cover - compiled
    """``out[label - 1] = True`` for the pixels at or above ``thr``."""
    for i in range(labels.size):
        if img[ys[i], xs[i]] >= thr:
            out[labels[i] - 1] = True


def _accepted_pixels(comps: Components):
    """(x, y, label) of the pixels of the accepted components."""
    mx, my, mlab = comps.pixel_x_px, comps.pixel_y_px, comps.pixel_label
    keep = comps.accepted[mlab - 1]
    return mx[keep], my[keep], mlab[keep]


def _mark_flat_topped(img, comps: Components, comp_sat, mx, my, mlab, bg: BackgroundMap) -> None:
    """Set ``comp_sat`` (in place) for flat-topped components: clipped below the nominal saturation level.

    E.g. dark-subtracted 8-bit frames; such a component is saturated in effect: five or
    more pixels within 10 % of its peak.
    """
    n_lab, area = comps.n_labels, comps.area_px
    bx, by, bw, bh = comps.left_px, comps.top_px, comps.width_px, comps.height_px
    cand = comps.accepted & ~comp_sat & (area >= 12)
    if not np.any(cand):
        return
    ci = np.nonzero(cand)[0]
    base = np.zeros(n_lab, np.float32)
    base[ci + 1] = bg.sample(bg.level_adu, bx[ci] + 0.5 * bw[ci], by[ci] + 0.5 * bh[ci])
    i32 = np.int32
    top, n_top = _near_top_counts(
        np.ascontiguousarray(img), cand, mx.astype(i32), my.astype(i32), mlab.astype(i32), base, n_lab
    )
    comp_sat[ci] |= (n_top[ci + 1] >= 5) & (top[ci + 1] > base[ci + 1])


@njit(cache=True, nogil=True)
def _near_top_counts(img, cand, mx, my, mlab, base, n_lab):  # pragma: no cover - compiled
    """Per label (``cand[label - 1]``): the highest pixel (float32, −inf without pixels, as :func:`_group_max`)
    and the number of pixels ``v − base >= 0.9·(top − base)`` (float32 arithmetic, numpy's for a float32
    array times a Python float)."""
    top = np.full(n_lab, -np.inf, np.float32)
    for i in range(mlab.size):
        lab = mlab[i]
        if cand[lab - 1]:
            top[lab] = max(top[lab], np.float32(img[my[i], mx[i]]))
    n_top = np.zeros(n_lab, np.int64)
    f = np.float32(0.9)
    for i in range(mlab.size):
        lab = mlab[i]
        if cand[lab - 1]:
            b = base[lab]
            if np.float32(img[my[i], mx[i]]) - b >= f * (top[lab] - b):
                n_top[lab] += 1
    return top, n_top


@njit(cache=True, nogil=True)
def _group_max(lab, values, n_lab):  # pragma: no cover - compiled
    """(n_lab,) maximum of ``values`` per label (−inf for labels without values)."""
    top = np.full(n_lab, -np.inf, values.dtype)
    for i in range(lab.size):
        top[lab[i]] = max(top[lab[i]], values[i])
    return top


def _smoothed_maxima(filt: BoxSums, mx, my, mlab):
    """(x, y, label) of the pixels ``mx, my`` that are 5×5 local maxima of the smoothed image."""
    is_max = _is_local_max(filt.sum_adu, filt.divisor, mx.astype(np.int64), my.astype(np.int64), 2)
    return mx[is_max], my[is_max], mlab[is_max]


@njit(cache=True, nogil=True)
def _is_local_max(img, div, xs, ys, r):  # pragma: no cover - compiled
    """(P,) bool: ``img[y, x] / div >=`` every pixel of its (2r+1)² neighbourhood (clamped at the border),
    the quotients rounded to float32 (``div`` 1 for an image, the box area for box sums). With ``div`` 1 the
    pixels are compared as they are (a float32 quotient by 1 is the pixel itself; integers are exact in it)."""
    h, w = img.shape
    out = np.ones(xs.size, np.bool_)
    if div == 1:
        for i in range(xs.size):
            v = img[ys[i], xs[i]]
            for dy in range(-r, r + 1):
                yy = min(max(ys[i] + dy, 0), h - 1)
                for dx in range(-r, r + 1):
                    if v < img[yy, min(max(xs[i] + dx, 0), w - 1)]:
                        out[i] = False
                        break
                if not out[i]:
                    break
        return out
    for i in range(xs.size):
        v = np.float32(img[ys[i], xs[i]] / div)
        for dy in range(-r, r + 1):
            yy = min(max(ys[i] + dy, 0), h - 1)
            for dx in range(-r, r + 1):
                if v < np.float32(img[yy, min(max(xs[i] + dx, 0), w - 1)] / div):
                    out[i] = False
                    break
            if not out[i]:
                break
    return out


def _significant_maxima(filt: BoxSums, px, py, plab, bg: BackgroundMap, merge_fraction: float):
    """The maxima that are stars: per component the highest, and those at least ``merge_fraction`` of it.

    A secondary maximum also needs to be 2.5 px or more from every maximum accepted
    before it. Returned sorted by label, then by decreasing height.
    """
    height = filt.at(py, px) - bg.sample(bg.level_adu, px, py)
    order = np.lexsort((-height, plab))
    py, px, plab, height = py[order], px[order], plab[order], height[order]
    sel = _select_maxima(
        px.astype(np.int64), py.astype(np.int64), plab.astype(np.int64), height.astype(float), float(merge_fraction)
    )
    return px[sel], py[sel], plab[sel]


@njit(cache=True, nogil=True)
def _select_maxima(px, py, plab, height, merge_fraction):  # pragma: no cover - compiled
    """Per label (rows sorted by label, then decreasing height): the highest, then each next one at least
    ``merge_fraction`` of it and 2.5 px or more from those accepted before it."""
    n = px.size
    sel = np.zeros(n, np.bool_)
    start = 0
    while start < n:
        end = start + 1
        while end < n and plab[end] == plab[start]:
            end += 1
        sel[start] = True
        top = height[start]
        for i in range(start + 1, end):
            if height[i] < merge_fraction * top:
                break
            far = True
            for j in range(start, i):
                if sel[j] and (px[j] - px[i]) ** 2 + (py[j] - py[i]) ** 2 < 6.25:
                    far = False
                    break
            if far:
                sel[i] = True
        start = end
    return sel


def _by_label_then_height(ci, clab, ch):
    """``ci`` (sorted by label, stable) with each label's entries by decreasing ``ch``: per label
    ``g[np.argsort(-ch[g])]``. One stable sort orders every label whose heights are distinct (the order is
    then unique); a label with equal heights keeps its own ``argsort`` (whose order of ties is its own)."""
    lab, key = clab[ci], -ch[ci]
    o = np.lexsort((key, lab))
    out = ci[o]
    tied = (np.diff(lab[o]) == 0) & (np.diff(key[o]) == 0)
    if not np.any(tied):
        return out
    starts = np.concatenate([[0], np.nonzero(np.diff(lab))[0] + 1, [ci.size]])
    tied_labels = set(lab[o][1:][tied].tolist())
    parts = []
    for a, b in zip(starts[:-1], starts[1:]):
        g = ci[a:b]
        parts.append(g[np.argsort(-ch[g])] if int(lab[a]) in tied_labels else out[a:b])
    return np.concatenate(parts)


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
    if mx.size == 0:
        return px, py, plab
    rmax = _is_local_max(img, np.float32(1.0), mx.astype(np.int64), my.astype(np.int64), 1)
    cx, cy, clab = mx[rmax], my[rmax], mlab[rmax]
    if cx.size <= 1:
        return px, py, plab
    bgc = bg.sample(level, cx, cy)
    ch = img[cy, cx].astype(float) - bgc
    cn = bg.sample(noise, cx, cy)
    top = np.maximum(_group_max(clab.astype(np.int64), ch, n_lab), 0.0)
    cand = (ch >= merge_fraction * top[clab]) & (ch >= k_sigma * cn)
    counts = np.bincount(clab[cand], minlength=n_lab)
    if not np.any(counts >= 2):
        return px, py, plab
    # candidates of the labels with two or more, sorted by label, then decreasing height
    # (per label the same argsort as a per-label loop would do, so that ties keep their order)
    ci = np.nonzero(cand & (counts[clab] >= 2))[0]
    ci = _by_label_then_height(ci[np.argsort(clab[ci], kind="stable")], clab, ch)
    so = np.argsort(plab, kind="stable")
    add_x, add_y, add_l = _deblend_kernel(
        img,
        cx[ci].astype(np.int64),
        cy[ci].astype(np.int64),
        clab[ci].astype(np.int64),
        ch[ci],
        cn[ci],
        bgc[ci],
        px[so].astype(np.int64),
        py[so].astype(np.int64),
        plab[so].astype(np.int64),
        float(k_sigma),
    )
    if not add_x.size:
        return px, py, plab
    return (
        np.concatenate([px, add_x.astype(px.dtype)]),
        np.concatenate([py, add_y.astype(py.dtype)]),
        np.concatenate([plab, add_l.astype(plab.dtype)]),
    )


@njit(cache=True, nogil=True)
def _dip_to_nearest(img, x, y, ax, ay, n):  # pragma: no cover - compiled
    """Lowest pixel of ``img`` on the ``n``-point straight line from (x, y) to (ax, ay) (``np.linspace``, rounded)."""
    low = np.inf
    for k in range(n):
        if k == n - 1:
            fx, fy = float(ax), float(ay)
        else:
            fx = x + k * ((ax - x) / (n - 1))
            fy = y + k * ((ay - y) / (n - 1))
        low = min(low, float(img[int(np.rint(fy)), int(np.rint(fx))]))
    return low


@njit(cache=True, nogil=True)
def _deblend_kernel(img, cx, cy, clab, ch, cn, bgc, px, py, plab, k_sigma):  # pragma: no cover - compiled
    """The dip test of :func:`_deblend_raw` over candidates sorted by label, then decreasing height."""
    nc = cx.size
    acc_x = np.empty(nc + px.size, np.int64)
    acc_y = np.empty(nc + px.size, np.int64)
    out = np.empty((nc, 3), np.int64)
    n_out = 0
    start = 0
    while start < nc:
        lab = clab[start]
        end = start + 1
        while end < nc and clab[end] == lab:
            end += 1
        n_acc = 0
        for j in range(np.searchsorted(plab, lab), np.searchsorted(plab, lab, side="right")):
            acc_x[n_acc], acc_y[n_acc] = px[j], py[j]
            n_acc += 1
        for i in range(start, end if n_acc else start):
            x, y = cx[i], cy[i]
            best, jb = 2**62, 0
            for j in range(n_acc):
                d2 = (x - acc_x[j]) ** 2 + (y - acc_y[j]) ** 2
                if d2 < best:
                    best, jb = d2, j
            if best < 4:
                continue
            n = int(np.ceil(2 * np.sqrt(best))) + 1
            saddle = _dip_to_nearest(img, x, y, acc_x[jb], acc_y[jb], n) - bgc[i]
            if ch[i] - saddle >= max(0.1 * ch[i], k_sigma * cn[i]):
                acc_x[n_acc], acc_y[n_acc] = x, y
                n_acc += 1
                out[n_out, 0], out[n_out, 1], out[n_out, 2] = x, y, lab
                n_out += 1
        start = end
    return out[:n_out, 0].copy(), out[:n_out, 1].copy(), out[:n_out, 2].copy()


def find_stars(
    img: np.ndarray,
    filt,
    comps: Components,
    bg: BackgroundMap,
    sat_thr: float | None,
    *,
    merge_fraction: float,
    k_sigma: float,
) -> Detections:
    """Split the accepted components into saturated ones (one star each) and stars at local maxima.

    Each significant 5×5 maximum of the smoothed image ``filt`` in an unsaturated
    component is a star, and so is each raw-image maximum separated from them by a
    dip (:func:`_deblend_raw`); a component with several stars is MERGED.

    Parameters
    ----------
    img : (H, W) array
        The image in ADU (as prepared by :func:`startrack.centroid.extract._prepare`).
    filt : BoxSums or (H, W) float32
        ``img`` smoothed for detection (box sums, or the means in ADU).
    comps : Components
        Components of the detection mask (:func:`label_components`), at least one besides the background.
    bg : BackgroundMap
        Background level (of ``filt``) and per-pixel noise (of ``img``) in ADU.
    sat_thr : float or None
        Pixels at or above it (ADU) are saturated; None: none are.
    merge_fraction, k_sigma : float
        As in :func:`startrack.centroid.extract_centroids`.
    """
    if not isinstance(filt, BoxSums):
        filt = BoxSums(np.asarray(filt, np.float32), np.float32(1.0))
    comp_sat = _reach_saturation(img, comps, sat_thr)
    mx, my, mlab = _accepted_pixels(comps)
    _mark_flat_topped(img, comps, comp_sat, mx, my, mlab, bg)
    keep = ~comp_sat[mlab - 1]
    mx, my, mlab = mx[keep], my[keep], mlab[keep]
    px, py, plab = _smoothed_maxima(filt, mx, my, mlab)
    px, py, plab = _significant_maxima(filt, px, py, plab, bg, merge_fraction)
    px, py, plab = _deblend_raw(
        img, mx, my, mlab, px, py, plab, bg, bg.level_adu, bg.noise_adu, comps.n_labels, merge_fraction, k_sigma
    )
    merged = np.bincount(plab, minlength=comps.n_labels)[plab] > 1
    return Detections(
        components=comps,
        saturated=comp_sat,
        pixel_x_px=mx,
        pixel_y_px=my,
        pixel_label=mlab,
        peak_x_px=px,
        peak_y_px=py,
        peak_label=plab,
        merged=merged,
        saturated_labels=np.nonzero(comp_sat & comps.accepted)[0] + 1,
    )
