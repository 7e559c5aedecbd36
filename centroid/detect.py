"""Star detection: threshold mask, connected components, saturated components, one peak per star.

Stage 2 of :func:`startrack.centroid.extract_centroids` (see there for the
whole pipeline). Pixel convention of docs/architecture.md: ``image[y, x]``, x the column,
y the row. Component labels follow OpenCV: 0 is the background, component
``l ≥ 1`` is row ``l − 1`` of the per-component arrays.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from startrack.centroid.background import BackgroundMap


@dataclass
class Components:
    """8-connected components of the detection mask.

    Attributes
    ----------
    n_labels : int
        Number of labels including the background (0).
    labels : (H, W) int32
        Label of every pixel, 0 outside the mask.
    area_px : (n_labels − 1,) int32
        Pixels per component.
    left_px, top_px, width_px, height_px : (n_labels − 1,) int32
        Bounding box of each component (column, row of its top-left pixel; size).
    accepted : (n_labels − 1,) bool
        Area within [``min_area_px``, ``max_area_px``].
    """

    n_labels: int
    labels: np.ndarray
    area_px: np.ndarray
    left_px: np.ndarray
    top_px: np.ndarray
    width_px: np.ndarray
    height_px: np.ndarray
    accepted: np.ndarray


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


def threshold_mask(filt: np.ndarray, bg: BackgroundMap, noise_f: np.ndarray, k_sigma: float,
                   filter_px: int) -> np.ndarray:
    """(H, W) uint8 mask (255 = detected) of the smoothed image above background + ``k_sigma``·σ.

    Parameters
    ----------
    filt : (H, W) float32
        The image smoothed with a ``filter_px`` box, in ADU.
    bg : BackgroundMap
        Background level (of ``filt``) on the cell grid.
    noise_f : (ny, nx) float32
        1σ noise of ``filt`` per cell in ADU.
    k_sigma : float
        Threshold in σ of ``filt``.
    filter_px : int
        Side of the box filter (1 = no smoothing, no border correction).
    """
    import cv2

    h, w = filt.shape
    # the threshold map is held constant beyond the outer cell centres (a plain resize: cheaper than
    # extrapolating; a crossing there that is no star fails the SNR test with the extrapolated level)
    thr_grid = bg.level_adu + np.float32(k_sigma) * noise_f
    thr = (cv2.resize(thr_grid, (w, h), interpolation=cv2.INTER_LINEAR) if thr_grid.size > 1
           else np.full((h, w), thr_grid.flat[0], np.float32))
    if filter_px > 1:
        _raise_border_threshold(thr, bg, noise_f, k_sigma, filter_px)
    return cv2.compare(filt, thr, cv2.CMP_GT)


def label_components(mask: np.ndarray, min_area_px: int, max_area_px: int) -> Components:
    """8-connected components of ``mask``, accepted if their area is within [``min_area_px``, ``max_area_px``]."""
    import cv2

    # GRANA (block-based) with 32-bit labels is ~3x faster here than the default algorithm with stats
    n_lab, labels, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(mask, 8, cv2.CV_32S, cv2.CCL_GRANA)
    st = stats[1:]
    area = st[:, cv2.CC_STAT_AREA]
    return Components(n_labels=n_lab, labels=labels, area_px=area, left_px=st[:, cv2.CC_STAT_LEFT],
                      top_px=st[:, cv2.CC_STAT_TOP], width_px=st[:, cv2.CC_STAT_WIDTH],
                      height_px=st[:, cv2.CC_STAT_HEIGHT], accepted=(area >= min_area_px) & (area <= max_area_px))


def _reach_saturation(img: np.ndarray, comps: Components, sat_thr: float | None) -> np.ndarray:
    """(n_labels − 1,) bool: components holding a pixel at or above ``sat_thr`` (ADU)."""
    comp_sat = np.zeros(comps.n_labels - 1, bool)
    if sat_thr is not None and float(img.max()) >= sat_thr:
        sy, sx = np.nonzero(img >= sat_thr)
        lab_s = comps.labels[sy, sx]
        lab_s = lab_s[lab_s > 0]
        comp_sat[np.unique(lab_s) - 1] = True
    return comp_sat


def _accepted_pixels(mask: np.ndarray, comps: Components):
    """(x, y, label) of the pixels of the accepted components."""
    import cv2

    nz = cv2.findNonZero(mask)[:, 0, :]
    mx, my = nz[:, 0], nz[:, 1]
    mlab = comps.labels[my, mx]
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
    sel_px = cand[mlab - 1]
    cl, cxp, cyp = mlab[sel_px], mx[sel_px], my[sel_px]
    rvals = img[cyp, cxp].astype(np.float32)
    top = np.full(n_lab, -np.inf, np.float32)
    np.maximum.at(top, cl, rvals)
    ci = np.nonzero(cand)[0]
    base = np.zeros(n_lab, np.float32)
    base[ci + 1] = bg.sample(bg.level_adu, bx[ci] + 0.5 * bw[ci], by[ci] + 0.5 * bh[ci])
    near_top = rvals - base[cl] >= 0.9 * (top[cl] - base[cl])
    n_top = np.bincount(cl[near_top], minlength=n_lab)
    comp_sat[ci] |= (n_top[ci + 1] >= 5) & (top[ci + 1] > base[ci + 1])


def _smoothed_maxima(filt: np.ndarray, mx, my, mlab):
    """(x, y, label) of the pixels ``mx, my`` that are 5×5 local maxima of the smoothed image."""
    h, w = filt.shape
    v = filt[my, mx]
    is_max = np.ones(v.size, bool)
    xs_off = [np.minimum(np.maximum(mx + ddx, 0), w - 1) for ddx in range(-2, 3)]
    for ddy in range(-2, 3):
        yy = np.minimum(np.maximum(my + ddy, 0), h - 1)
        for k, ddx in enumerate(range(-2, 3)):
            if ddy or ddx:
                is_max &= v >= filt[yy, xs_off[k]]
    return mx[is_max], my[is_max], mlab[is_max]


def _significant_maxima(filt: np.ndarray, px, py, plab, bg: BackgroundMap, merge_fraction: float):
    """The maxima that are stars: per component the highest, and those at least ``merge_fraction`` of it.

    A secondary maximum also needs to be 2.5 px or more from every maximum accepted
    before it. Returned sorted by label, then by decreasing height.
    """
    height = filt[py, px] - bg.sample(bg.level_adu, px, py)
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
    return px[sel], py[sel], plab[sel]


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


def find_stars(img: np.ndarray, filt: np.ndarray, mask: np.ndarray, comps: Components, bg: BackgroundMap,
               sat_thr: float | None, *, merge_fraction: float, k_sigma: float) -> Detections:
    """Split the accepted components into saturated ones (one star each) and stars at local maxima.

    Each significant 5×5 maximum of the smoothed image ``filt`` in an unsaturated
    component is a star, and so is each raw-image maximum separated from them by a
    dip (:func:`_deblend_raw`); a component with several stars is MERGED.

    Parameters
    ----------
    img : (H, W) array
        The image in ADU (as prepared by :func:`startrack.centroid.extract._prepare`).
    filt : (H, W) float32
        ``img`` smoothed for detection, in ADU.
    mask : (H, W) uint8
        Detection mask (:func:`threshold_mask`); ``comps`` are its components.
    comps : Components
        Components with at least one besides the background.
    bg : BackgroundMap
        Background level (of ``filt``) and per-pixel noise (of ``img``) in ADU.
    sat_thr : float or None
        Pixels at or above it (ADU) are saturated; None: none are.
    merge_fraction, k_sigma : float
        As in :func:`startrack.centroid.extract_centroids`.
    """
    comp_sat = _reach_saturation(img, comps, sat_thr)
    mx, my, mlab = _accepted_pixels(mask, comps)
    _mark_flat_topped(img, comps, comp_sat, mx, my, mlab, bg)
    keep = ~comp_sat[mlab - 1]
    mx, my, mlab = mx[keep], my[keep], mlab[keep]
    px, py, plab = _smoothed_maxima(filt, mx, my, mlab)
    px, py, plab = _significant_maxima(filt, px, py, plab, bg, merge_fraction)
    px, py, plab = _deblend_raw(img, mx, my, mlab, px, py, plab, bg, bg.level_adu, bg.noise_adu, comps.n_labels,
                                merge_fraction, k_sigma)
    merged = np.bincount(plab, minlength=comps.n_labels)[plab] > 1
    return Detections(components=comps, saturated=comp_sat, pixel_x_px=mx, pixel_y_px=my, pixel_label=mlab,
                      peak_x_px=px, peak_y_px=py, peak_label=plab, merged=merged,
                      saturated_labels=np.nonzero(comp_sat & comps.accepted)[0] + 1)
