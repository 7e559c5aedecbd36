"""The n-dimensional k-vector's compiled queries (numba): one box's window, blocks, runs and entries, and the
batched queries :class:`startrack.identify.ndkv.NDKVector` makes.

Per dimension ``d`` of an ``(M, n)`` data set the k-vector's counts ``kvs[d]`` give, in O(1), the window of sorted
positions that can hold a box's values (:func:`_window`); a query takes the dimension with the smallest window and
reads, in each block of :data:`BLOCK` sorted positions it spans, the run of entries whose secondary value lies in
the box (:func:`_block_range`, through the fence), testing each (:func:`_inside`). ``entries`` (n, M, n + 2) int32
hold each entry's float32 values (``values`` is the same memory viewed as float32), its row and its sorted
position; ``fence`` (n, ceil(M / FENCE)) every :data:`FENCE`-th entry's secondary value (see
:class:`~startrack.identify.ndkv.NDKVector` for the layout and :mod:`startrack.identify.ndkv_build` for the build).
Indices returned are rows of the data, in ascending order of the chosen dimension's values (not row order).
"""

from __future__ import annotations

import numpy as np

from startrack.compiled import njit

BLOCK_SHIFT = 14  # log2 of BLOCK
BLOCK = 1 << BLOCK_SHIFT
"""Sorted positions per block of a dimension's entries (see :class:`startrack.identify.ndkv.NDKVector`)."""
FENCE_SHIFT = 6
"""log2 of :data:`FENCE`."""
FENCE = 1 << FENCE_SHIFT
"""Entries per fence interval (see :class:`startrack.identify.ndkv.NDKVector`)."""
_F32_REL = 2.0**-23  # twice float32's rounding, relative: the widening of a box for the float32 values
_F32_ABS = 1e-37  # and absolute (float32's smallest normal is 1.2e-38)


# The search helpers below are inlined and take the whole (n, ...) arrays with the dimension ``d``: a call,
# or a view such as ``entries[d]``, counts a reference per array (an atomic add and its release), which took
# about a third of a unique-triangle query's time.
@njit(cache=True, nogil=True, inline="always")
def _window(kvs, d, z0, inv_h, nb, lo, hi):
    """Sorted-position window [start, stop) of dimension ``d`` containing every value in [lo, hi]."""
    if hi < lo:
        return 0, 0
    a = (lo - z0) * inv_h
    b = (hi - z0) * inv_h
    if b < 0.0 or a > nb:
        return 0, 0
    # one grid cell of slack on each side absorbs rounding between build and query
    ia = 0 if a < 1.0 else int(a) - 1
    ib = nb + 1 if b >= nb - 1 else int(b) + 2
    return kvs[d, ia], kvs[d, ib]


@njit(cache=True, nogil=True)
def _best_dim(kvs, z0s, inv_hs, nb, lo, hi):
    nd = lo.shape[0]
    best, bstart, bstop = -1, 0, 0
    for d in range(nd):
        s, e = _window(kvs, d, z0s[d], inv_hs[d], nb, lo[d], hi[d])
        if best < 0 or e - s < bstop - bstart:
            best, bstart, bstop = d, s, e
    return best, bstart, bstop


@njit(cache=True, nogil=True, inline="always")
def _bisect(fence, d, x, a, b, right):
    """First position in [a, b) with ``fence[d] > x`` (``right``) or ``>= x`` (``b`` if none; ``fence[d, a:b]``
    ascending): ``np.searchsorted(fence[d, a:b], x, side)`` + a. ``right`` is a constant at every call, so the
    inlined search keeps one comparison."""
    while a < b:
        mid = (a + b) >> 1
        v = fence[d, mid]
        if v < x or (right and v == x):
            a = mid + 1
        else:
            b = mid
    return a


@njit(cache=True, nogil=True, inline="always")
def _bisect_col(values, d, sd, x, a, b, right):
    """:func:`_bisect` on column ``sd`` of dimension ``d``'s entries ``values[d]`` (M, n + 1)."""
    while a < b:
        mid = (a + b) >> 1
        v = values[d, mid, sd]
        if v < x or (right and v == x):
            a = mid + 1
        else:
            b = mid
    return a


@njit(cache=True, nogil=True, inline="always")
def _block_range(values, fence, d, sd, b, lo_sd, hi_sd):
    """Entries ``[i0, i1)`` of dimension ``d``'s block ``b`` whose secondary value (column ``sd``) lies in
    ``[lo_sd, hi_sd]``. With a fence (the secondary value of every :data:`FENCE`-th entry) the
    binary searches read the fence and one fence interval of entries; without (``fence`` empty)
    they read the block's entries."""
    m = values.shape[1]
    bs = b << BLOCK_SHIFT
    be = min(bs + (1 << BLOCK_SHIFT), m)
    if fence.shape[1] == 0:
        i0 = _bisect_col(values, d, sd, lo_sd, bs, be, False)
        return i0, _bisect_col(values, d, sd, hi_sd, i0, be, True)
    fs = bs >> FENCE_SHIFT
    fe = (be + (1 << FENCE_SHIFT) - 1) >> FENCE_SHIFT
    # the first fence value >= lo: the bound is after the fence before it, at most at this one
    f = _bisect(fence, d, lo_sd, fs, fe, False)
    a = bs if f == fs else (f - 1) << FENCE_SHIFT
    i0 = _bisect_col(values, d, sd, lo_sd, a, be if f == fe else f << FENCE_SHIFT, False)
    g = _bisect(fence, d, hi_sd, fs, fe, True)
    a = bs if g == fs else (g - 1) << FENCE_SHIFT
    return i0, _bisect_col(values, d, sd, hi_sd, max(a, i0), be if g == fe else g << FENCE_SHIFT, True)


@njit(cache=True, nogil=True, inline="always")
def _edge_tolerance(lo, hi):
    """How far :func:`_widened` widens one dimension's bounds ``[lo, hi]`` (a float32 rounding of them)."""
    return max(abs(lo), abs(hi)) * _F32_REL + _F32_ABS


@njit(cache=True, nogil=True)
def _widened(lo, hi):
    """The box ``[lo, hi]`` widened by a float32 rounding on each side: every float64 value inside the
    box has its float32 copy (an entry's value) inside the widened box."""
    nd = lo.shape[0]
    lo_w = np.empty(nd)
    hi_w = np.empty(nd)
    for dd in range(nd):
        tol = _edge_tolerance(lo[dd], hi[dd])
        lo_w[dd] = lo[dd] - tol
        hi_w[dd] = hi[dd] + tol
    return lo_w, hi_w


@njit(cache=True, nogil=True, inline="always")
def _inside(data, vals_d, bits_d, i, lo, hi, lo_w, hi_w):
    """Whether entry ``i`` is inside the box. Its float32 values decide, except within their rounding of an
    edge (outside ``[lo_w, hi_w]``: out; inside the box narrowed alike: in); there its row's float64 values
    (``data``) do, so that the answer is the float64 data's and ``data`` is read for the rare edge cases only
    (a memory-mapped table stays unread). The caller tests the entry's sorted position first (:func:`_in_window`):
    most entries of a block's run fail that test, and a call of this function per entry (its array arguments
    passed and reference-counted) took ~20 times the loop's own time. :func:`_hits`, the range query's loop,
    writes this test out in its loop; :func:`_scan` (counts) calls it."""
    nd = lo.shape[0]
    edge = False
    for dd in range(nd):
        v = vals_d[i, dd]
        if v < lo_w[dd] or v > hi_w[dd]:
            return False
        # lo_w = lo - tol: v within tol above lo (or below hi) may be on either side of the edge
        if v <= 2.0 * lo[dd] - lo_w[dd] or v >= 2.0 * hi[dd] - hi_w[dd]:
            edge = True
    if not edge:
        return True
    r = bits_d[i, nd]
    for dd in range(nd):
        v = data[r, dd]
        if v < lo[dd] or v > hi[dd]:
            return False
    return True


@njit(cache=True, nogil=True, inline="always")
def _in_window(bits_d, i, nd, s, e):
    """Whether entry ``i``'s sorted position lies in the window ``[s, e)``."""
    p = bits_d[i, nd + 1]
    return s <= p < e


@njit(cache=True, nogil=True)
def _sort_by_position(bits_d, nd, buf, a, b, slots):
    """Sort the entries ``buf[a:b]`` by their sorted position (positions are unique in a dimension).

    Few entries: an insertion sort. Many whose positions lie close together (within 8 slots an entry,
    as most of a wide box's hits do): each placed in ``slots`` at its position's offset, then collected
    in slot order (``slots``: -1 everywhere and left so; a span longer than it is sorted). Else np.argsort.
    """
    if b - a <= 32:
        for t in range(a + 1, b):
            x = buf[t]
            px = bits_d[x, nd + 1]
            u = t - 1
            while u >= a and bits_d[buf[u], nd + 1] > px:
                buf[u + 1] = buf[u]
                u -= 1
            buf[u + 1] = x
        return
    p_min = bits_d[buf[a], nd + 1]
    p_max = p_min
    for t in range(a + 1, b):
        p = bits_d[buf[t], nd + 1]
        p_min = min(p_min, p)
        p_max = max(p_max, p)
    span = p_max - p_min + 1
    if span <= 8 * (b - a) and span <= slots.shape[0]:
        for t in range(a, b):
            slots[bits_d[buf[t], nd + 1] - p_min] = buf[t]
        w = a
        for u in range(span):
            if slots[u] >= 0:
                buf[w] = slots[u]
                slots[u] = -1
                w += 1
        return
    keys = np.empty(b - a, np.int64)
    for t in range(a, b):
        keys[t - a] = bits_d[buf[t], nd + 1]
    order = np.argsort(keys)
    tmp = buf[a:b].copy()
    for t in range(b - a):
        buf[a + t] = tmp[order[t]]


@njit(cache=True, nogil=True)
def _hits(data, entries, values, fence, d, s, e, lo, hi, buf, w, limit, slots):
    """Append the entries of dimension ``d`` that are points of the sorted-position window
    ``[s, e)`` inside the box to ``buf`` from ``w``, in ascending sorted position (the order
    of a scan of the window); returns the new end. ``buf`` needs room for ``e - s`` more
    (``limit + 1`` more with ``limit`` >= 0: the scan then stops at the ``limit + 1``-th entry, its
    entries left unsorted, and returns ``w + limit + 1``). ``slots``: :func:`_sort_by_position`'s scratch
    (int64, -1 everywhere; a block's hits span at most ``min(e - s, BLOCK)`` positions)."""
    if e <= s:
        return w
    bits_d = entries[d]
    vals_d = values[d]
    nd = lo.shape[0]
    sd = (d + 1) % nd
    lo_w, hi_w = _widened(lo, hi)
    start = w
    for b in range(s >> BLOCK_SHIFT, ((e - 1) >> BLOCK_SHIFT) + 1):
        i0, i1 = _block_range(values, fence, d, sd, b, lo_w[sd], hi_w[sd])
        w0 = w
        for i in range(i0, i1):
            if not _in_window(bits_d, i, nd, s, e):
                continue
            # the test of _inside written out: a call per entry took 2.5 times this loop on a paper-camera box
            keep = True
            edge = False
            for dd in range(nd):
                v = vals_d[i, dd]
                if v < lo_w[dd] or v > hi_w[dd]:
                    keep = False
                    break
                if v <= 2.0 * lo[dd] - lo_w[dd] or v >= 2.0 * hi[dd] - hi_w[dd]:
                    edge = True
            if keep and edge:
                r = bits_d[i, nd]
                for dd in range(nd):
                    if data[r, dd] < lo[dd] or data[r, dd] > hi[dd]:
                        keep = False
            if not keep:
                continue
            buf[w] = i
            w += 1
            if limit >= 0 and w - start > limit:
                return w
        _sort_by_position(bits_d, nd, buf, w0, w, slots)
    return w


@njit(cache=True, nogil=True)
def _scan(data, entries, values, fence, kvs, z0s, inv_hs, nb, lo, hi, out, max_keep, stop_at):
    """Rows inside one box: the points of the best dimension ``d``'s k-vector window, found in its entries
    (``entries[d]``, ``values[d]``: see :class:`startrack.identify.ndkv.NDKVector`). Writes up to ``max_keep``
    rows to ``out`` and returns the count (the count reached when it stops at ``stop_at`` > 0: is a row unique?); with
    one row wanted (or found) it is the last in sorted order, else the first ``max_keep``. ``data``
    (float64) decides the entries whose float32 values lie within rounding of the box."""
    d, s, e = _best_dim(kvs, z0s, inv_hs, nb, lo, hi)
    if e <= s:
        return 0
    bits_d = entries[d]
    vals_d = values[d]
    nd = lo.shape[0]
    sd = (d + 1) % nd
    lo_w, hi_w = _widened(lo, hi)
    c = 0
    last = -1
    last_p = -1
    for b in range(s >> BLOCK_SHIFT, ((e - 1) >> BLOCK_SHIFT) + 1):
        i0, i1 = _block_range(values, fence, d, sd, b, lo_w[sd], hi_w[sd])
        for i in range(i0, i1):
            if _in_window(bits_d, i, nd, s, e) and _inside(data, vals_d, bits_d, i, lo, hi, lo_w, hi_w):
                c += 1
                p = bits_d[i, nd + 1]
                if p > last_p:
                    last_p, last = p, i
                if c == stop_at:
                    return c
    if c == 0 or max_keep <= 0:
        return c
    if c == 1 or max_keep == 1:
        out[0] = bits_d[last, nd]
        return c
    buf = np.empty(e - s, np.int64)
    w = _hits(data, entries, values, fence, d, s, e, lo, hi, buf, 0, -1, np.full(min(e - s, BLOCK), -1, np.int64))
    for t in range(min(w, out.shape[0], max_keep)):
        out[t] = bits_d[buf[t], nd]
    return c


@njit(cache=True, nogil=True, inline="always")
def _unique_row3(data, entries, values, fence, kvs, z0s, inv_hs, nb, lo0, lo1, lo2, hi0, hi1, hi2):
    """``(count, row)`` of the 3-D box ``[lo0, hi0] × [lo1, hi1] × [lo2, hi2]``: its number of rows up to 2
    (2: two or more; the scan stops there) and, when it holds exactly one, that row (else -1).

    :func:`_scan` with ``stop_at=2`` and one row kept, for the 3-D k-vector of triangle angles, written
    with the box as scalars and inlined into its caller: no array is made, viewed or passed per query
    (NDSIA's unique-triangle test runs it for every triangle of a frame, most of them in an empty box;
    the paper's evaluation frames took 2.2 ms of look-ups, 1.7 ms so)."""
    s0, e0 = _window(kvs, 0, z0s[0], inv_hs[0], nb, lo0, hi0)
    s1, e1 = _window(kvs, 1, z0s[1], inv_hs[1], nb, lo1, hi1)
    s2, e2 = _window(kvs, 2, z0s[2], inv_hs[2], nb, lo2, hi2)
    d, s, e = 0, s0, e0  # the smallest window, the first on ties (as _best_dim)
    if e1 - s1 < e - s:
        d, s, e = 1, s1, e1
    if e2 - s2 < e - s:
        d, s, e = 2, s2, e2
    if e <= s:
        return 0, -1
    lo = (lo0, lo1, lo2)
    hi = (hi0, hi1, hi2)
    t0, t1, t2 = _edge_tolerance(lo0, hi0), _edge_tolerance(lo1, hi1), _edge_tolerance(lo2, hi2)
    lo_w = (lo0 - t0, lo1 - t1, lo2 - t2)
    hi_w = (hi0 + t0, hi1 + t1, hi2 + t2)
    sd = (d + 1) % 3
    c = 0
    first = -1
    for b in range(s >> BLOCK_SHIFT, ((e - 1) >> BLOCK_SHIFT) + 1):
        i0, i1 = _block_range(values, fence, d, sd, b, lo_w[sd], hi_w[sd])
        for i in range(i0, i1):
            p = entries[d, i, 4]  # an entry: 3 values, then its row and its sorted position
            if not s <= p < e:
                continue
            # _inside written out, as in _hits: inlined on the whole arrays, the call made range queries 3x slower
            keep = True
            edge = False
            for dd in range(3):
                v = values[d, i, dd]
                if v < lo_w[dd] or v > hi_w[dd]:
                    keep = False
                    break
                if v <= 2.0 * lo[dd] - lo_w[dd] or v >= 2.0 * hi[dd] - hi_w[dd]:
                    edge = True
            if keep and edge:
                r = entries[d, i, 3]
                for dd in range(3):
                    if data[r, dd] < lo[dd] or data[r, dd] > hi[dd]:
                        keep = False
            if not keep:
                continue
            c += 1
            if c == 2:
                return 2, -1
            first = i
    if c == 1:
        return 1, np.int64(entries[d, first, 3])
    return 0, -1


@njit(cache=True, nogil=True)
def _count_many(data, entries, values, fence, kvs, z0s, inv_hs, nb, los, his, max_keep, first):
    """Per box: number of rows inside (``counts``) and up to ``max_keep`` of them (``first``)."""
    m = los.shape[0]
    counts = np.zeros(m, np.int64)
    for q in range(m):
        counts[q] = _scan(data, entries, values, fence, kvs, z0s, inv_hs, nb, los[q], his[q], first[q], max_keep, 0)
    return counts


@njit(cache=True, nogil=True)
def _positions(data, entries, values, fence, kvs, z0s, inv_hs, nb, los, his, limit):
    """Per box its best dimension (Q,), CSR offsets (Q + 1,) and the entries inside it (in
    ascending sorted position). The windows' total size bounds the output, so the entries
    are gathered into one buffer of that size, box after box. With ``limit`` >= 0 a box holding
    more than ``limit`` entries is left empty, its scan stopped at the first entry over.
    """
    m = los.shape[0]
    best = np.empty(m, np.int64)
    start = np.empty(m, np.int64)
    stop = np.empty(m, np.int64)
    total = 0
    widest = 0
    for q in range(m):
        best[q], start[q], stop[q] = _best_dim(kvs, z0s, inv_hs, nb, los[q], his[q])
        window = max(stop[q] - start[q], 0)
        total += window if limit < 0 else min(window, limit + 1)
        widest = max(widest, window)
    slots = np.full(min(widest, BLOCK), -1, np.int64)  # a block's hits span at most its positions
    pos = np.empty(total, np.int64)
    offsets = np.zeros(m + 1, np.int64)
    w = 0
    for q in range(m):
        d = best[q]
        w0 = w
        w = _hits(data, entries, values, fence, d, start[q], stop[q], los[q], his[q], pos, w, limit, slots)
        if limit >= 0 and w - w0 > limit:
            w = w0
        offsets[q + 1] = w
    return best, offsets, pos


@njit(cache=True, nogil=True)
def _query_many(data, entries, values, fence, kvs, z0s, inv_hs, nb, los, his, with_values, limit):
    """All rows inside each box as CSR ``(offsets, rows)``, and their values (C, n) if ``with_values``: the
    entries' float32 values (within 2**-24 relative of ``data``'s), read beside the rows, not from random
    rows of ``data``. ``limit`` >= 0: a box holding more rows than that comes back empty."""
    best, offsets, pos = _positions(data, entries, values, fence, kvs, z0s, inv_hs, nb, los, his, limit)
    nd = los.shape[1]
    rows = np.empty(offsets[-1], np.int64)
    out = np.empty((offsets[-1] if with_values else 0, nd), np.float64)
    for q in range(los.shape[0]):
        d = best[q]
        bits_d = entries[d]
        vals_d = values[d]
        for i in range(offsets[q], offsets[q + 1]):
            rows[i] = bits_d[pos[i], nd]
            if with_values:
                for dd in range(nd):
                    out[i, dd] = vals_d[pos[i], dd]
    return offsets, rows, out


@njit(cache=True, nogil=True)
def _window_sizes(kvs, z0s, inv_hs, nb, los, his):
    m, nd = los.shape
    out = np.empty((m, nd), np.int64)
    for q in range(m):
        for d in range(nd):
            s, e = _window(kvs, d, z0s[d], inv_hs[d], nb, los[q, d], his[q, d])
            out[q, d] = e - s
    return out
