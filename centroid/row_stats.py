"""The background's robust level and noise of many short float32 rows, without sorting the rows.

:func:`robust_level_noise_rows` gives, per row, the sigma-clipped median and the robust spread that
:func:`startrack.centroid.background.robust_level_noise` defines on the sorted row (its order statistics,
``sorted_row[p]``, and its counts below a value, ``np.searchsorted(sorted_row, t)``), bit for bit, from
a bucketed row instead of a sorted one. A row's values go to ``n`` buckets by a monotone map of the value
(``trunc((v - origin) * scale)``, clamped to the buckets), one counting pass and one stable scatter; then

* the value at sorted position p is in the bucket whose start offsets enclose p: only that bucket
  (a few values) is sorted, once, when first asked;
* the number of values below t is the start of t's bucket plus a count inside that bucket.

The map is first the row's [min, max]; a row whose 1 %-99 % positions share fewer than a quarter of the
buckets (a star or a hot pixel stretches the range) is bucketed again over that central range, the
values beyond it clamped into the end buckets. NaN values sort last (as ``np.sort`` puts them), ±inf
and a constant row fall in one bucket. This takes ~1.5-1.8 µs a 256-value row of the real sets (3.3 µs for
feb16's residual rows, whose values bunch), where a radix sort of the whole rows took ~3-3.5 µs and numpy's
row sort ~8-9 µs.
"""

from __future__ import annotations

import numpy as np

from startrack.compiled import njit

P16 = 0.158655  #: the 15.87 % point (−1σ of a Gaussian)
P84 = 0.841345  #: the 84.13 % point (+1σ)
P98 = 0.977250  #: the 97.72 % point (+2σ)
_SPREAD_MIN = 8  #: a bucket of more values is spread over sub-buckets before its insertion sort
_RADIX_MIN = 64  #: a bucket of more values is radix-sorted (bunched values pile up in a spread's sub-buckets)


def robust_level_noise_rows(rows: np.ndarray, clip_sigma: float, tail_clip_sigma: float):
    """(level, noise) float32 of each row of a C-contiguous (M, n) float32 array (left unchanged).

    The definition (float32 arithmetic) is :func:`startrack.centroid.background.robust_level_noise`'s.
    """
    if rows.dtype != np.float32 or rows.ndim != 2 or not rows.flags.c_contiguous:
        raise ValueError(f"need a C-contiguous (M, n) float32 array, got {rows.dtype} {rows.shape}")
    if rows.shape[1] == 0:
        raise ValueError("rows must hold at least one value")
    return _level_noise_kernel(rows, np.float32(clip_sigma), np.float32(tail_clip_sigma))


@njit(cache=True, nogil=True, inline="always")
def _bucket_of(v, origin, scale, top):  # pragma: no cover - compiled
    """The bucket of value ``v`` (non-decreasing in v; NaN is handled by the caller; ``scale`` 0: one bucket)."""
    if scale == 0.0:
        return np.int64(0)
    x = (np.float64(v) - origin) * scale
    return np.int64(min(max(x, 0.0), top))


# The work arrays of a row are two tables, not seven arrays: the helpers are inlined, and each array an
# inlined helper receives still counts a reference (an atomic add and its release) per call.
#: rows of the int32 table (max(n + 2, 257) columns): bucket offsets, sorted stamps, sub-counts (or radix keys),
#: radix digit counts
_START, _DONE, _COUNTS, _DIGITS = 0, 1, 2, 3
_VALS, _SCRATCH = 0, 1  #: rows of the float32 table (n columns): the bucketed row, scratch of a spread (or keys)


@njit(cache=True, nogil=True, inline="always")
def _scatter(row, origin, scale, n_buckets, has_nan, tab, bucket, fv, fill):  # pragma: no cover - compiled
    """Bucket the non-NaN values of ``row`` into ``fv[_VALS]`` (stable), NaN after them in a last bucket.

    ``tab[_START, b]``: offset of bucket b (``tab[_START, n_buckets]``: the first NaN's,
    ``tab[_START, n_buckets + 1]`` = n). ``has_nan``: whether ``row`` holds NaN (else a branch-free pass);
    ``bucket``: scratch of n int32, ``fill``: of ``n_buckets + 2`` int32.
    """
    n = row.size
    top = np.float64(n_buckets - 1)
    for d in range(n_buckets + 2):
        tab[_START, d] = 0
    if has_nan:
        for i in range(n):
            v = row[i]
            bucket[i] = n_buckets if v != v else _bucket_of(v, origin, scale, top)
    else:
        for i in range(n):
            bucket[i] = _bucket_of(row[i], origin, scale, top)
    for i in range(n):
        tab[_START, bucket[i] + 1] += 1
    for d in range(n_buckets + 1):
        tab[_START, d + 1] += tab[_START, d]
    for d in range(n_buckets + 1):  # a copy to advance
        fill[d] = tab[_START, d]
    for i in range(n):
        b = bucket[i]
        fv[_VALS, fill[b]] = row[i]
        fill[b] += 1


@njit(cache=True, nogil=True, inline="always")
def _bucket_at(tab, n_buckets, p):  # pragma: no cover - compiled
    """The bucket (of ``n_buckets + 1``, the NaN one last) whose values hold sorted position p."""
    lo, hi = 0, n_buckets + 1
    while hi - lo > 1:
        mid = (lo + hi) >> 1
        if tab[_START, mid] <= p:
            lo = mid
        else:
            hi = mid
    return lo


@njit(cache=True, nogil=True)
def _radix_sort(fv, tab, s, e):  # pragma: no cover - compiled
    """Sort ``fv[_VALS, s:e]`` (no NaN) in place: LSD radix on 8-bit digits of order-preserving keys of the
    float32 bits (sign bit flipped for positives, every bit for negatives), skipping the digits all keys
    share (a bucket's values share their high bits). -0.0 sorts before +0.0 (a comparison sort leaves equal
    values in either order). Keys in ``tab[_COUNTS]`` and ``fv[_SCRATCH]`` (viewed as uint32), digit counts in
    ``tab[_DIGITS]``."""
    m = e - s
    bits = fv[_VALS, s:e].view(np.uint32)
    keys = tab[_COUNTS, :m].view(np.uint32)
    other = fv[_SCRATCH, :m].view(np.uint32)
    counts = tab[_DIGITS]
    all_ones = np.uint32(0xFFFFFFFF)
    sign = np.uint32(0x80000000)
    same, seen = all_ones, np.uint32(0)
    for i in range(m):
        u = bits[i]
        k = (u ^ all_ones) if u >> 31 else (u | sign)
        keys[i] = k
        same &= k
        seen |= k
    differ = same ^ seen
    for shift in range(0, 32, 8):
        if (differ >> shift) & 0xFF == 0:
            continue
        for d in range(257):
            counts[d] = 0
        for i in range(m):
            counts[((keys[i] >> shift) & 0xFF) + 1] += 1
        for d in range(256):
            counts[d + 1] += counts[d]
        for i in range(m):
            digit = (keys[i] >> shift) & 0xFF
            other[counts[digit]] = keys[i]
            counts[digit] += 1
        keys, other = other, keys
    for i in range(m):
        k = keys[i]
        bits[i] = (k ^ sign) if k >> 31 else (k ^ all_ones)


@njit(cache=True, nogil=True)
def _sort_span(fv, tab, s, e):  # pragma: no cover - compiled
    """Sort ``fv[_VALS, s:e]`` (no NaN) in place.

    Values all equal: nothing to do (quantised levels: a bucket holds one value). More than
    ``_SPREAD_MIN`` values of a finite span: spread first over as many sub-buckets by value (one counting
    pass into ``tab[_COUNTS]`` and a scatter through ``fv[_SCRATCH]``; a bucket's values are often bunched,
    e.g. integer pixels minus a smooth level), which leaves them nearly sorted for the insertion sort that
    ends the case; more than ``_RADIX_MIN`` values are radix-sorted (:func:`_radix_sort`: bunches in a
    spread's sub-buckets make the insertion sort quadratic, ~3× the radix sort's time at 170 values).
    """
    lo, hi = fv[_VALS, s], fv[_VALS, s]
    for i in range(s + 1, e):
        v = fv[_VALS, i]
        lo = min(lo, v)
        hi = max(hi, v)
    if not hi > lo:
        return
    m = e - s
    span = np.float64(hi) - np.float64(lo)
    if m > _SPREAD_MIN:
        if not span < np.inf:
            fv[_VALS, s:e].sort()
            return
        if m > _RADIX_MIN:
            _radix_sort(fv, tab, s, e)
            return
        sub = (m - 1) / span
        top = np.float64(m - 1)
        for d in range(m + 1):
            tab[_COUNTS, d] = 0
        for i in range(s, e):
            tab[_COUNTS, _bucket_of(fv[_VALS, i], np.float64(lo), sub, top) + 1] += 1
        for d in range(m):
            tab[_COUNTS, d + 1] += tab[_COUNTS, d]
        for i in range(s, e):
            b = _bucket_of(fv[_VALS, i], np.float64(lo), sub, top)
            fv[_SCRATCH, tab[_COUNTS, b]] = fv[_VALS, i]
            tab[_COUNTS, b] += 1
        for i in range(m):
            fv[_VALS, s + i] = fv[_SCRATCH, i]
    for i in range(s + 1, e):
        v = fv[_VALS, i]
        j = i - 1
        while j >= s and fv[_VALS, j] > v:
            fv[_VALS, j + 1] = fv[_VALS, j]
            j -= 1
        fv[_VALS, j + 1] = v


@njit(cache=True, nogil=True, inline="always")
def _value_at(fv, tab, stamp, n_buckets, p):  # pragma: no cover - compiled
    """``np.sort(row)[p]``: the bucket holding p sorted (once a row: ``tab[_DONE, b] == stamp``), its value at p."""
    b = _bucket_at(tab, n_buckets, p)
    if tab[_DONE, b] != stamp and b < n_buckets:  # the NaN bucket needs no order
        tab[_DONE, b] = stamp
        _sort_span(fv, tab, tab[_START, b], tab[_START, b + 1])
    return fv[_VALS, p]


@njit(cache=True, nogil=True, inline="always")
def _count_below(fv, tab, n_buckets, origin, scale, t, right):  # pragma: no cover - compiled
    """``np.searchsorted(np.sort(row), t, side="right" if right else "left")`` (NaN sorting last)."""
    n_real = tab[_START, n_buckets]
    if t != t:  # NaN sorts after every number, among the NaN
        return tab[_START, n_buckets + 1] if right else n_real
    b = _bucket_of(t, origin, scale, np.float64(n_buckets - 1))
    c = tab[_START, b]
    for i in range(tab[_START, b], tab[_START, b + 1]):
        v = fv[_VALS, i]
        if v < t or (right and v == t):
            c += 1
    return c


@njit(cache=True, nogil=True)
def _level_noise_kernel(rows, clip, tail):  # pragma: no cover - compiled
    """:func:`robust_level_noise_rows`: per row, the bucketed row's order statistics and counts."""
    m, n = rows.shape
    nb = n  # about one value a bucket
    level = np.empty(m, np.float32)
    noise = np.empty(m, np.float32)
    half = np.float32(0.5)
    i84, i16, i98 = int(P84 * (n - 1) + 0.5), int(P16 * (n - 1) + 0.5), int(P98 * (n - 1) + 0.5)
    edge = n // 100
    tab = np.empty((4, max(n + 2, 257)), np.int32)
    tab[_DONE, :] = -1
    fv = np.empty((2, n), np.float32)
    fill = np.empty(nb + 2, np.int32)
    bucket = np.empty(n, np.int32)
    for k in range(m):
        row = rows[k]
        lo, hi = np.float32(np.inf), np.float32(-np.inf)
        has_nan = False
        for i in range(n):
            v = row[i]
            lo = min(lo, v)
            hi = max(hi, v)
            has_nan |= v != v
        span = np.float64(hi) - np.float64(lo)
        origin = np.float64(lo) if lo <= hi else 0.0
        scale = (nb - 1) / span if 0.0 < span < np.inf else 0.0  # else one bucket: constant, ±inf or all NaN
        _scatter(row, origin, scale, nb, has_nan, tab, bucket, fv, fill)
        n_real = tab[_START, nb]
        if scale > 0.0 and n_real == n:
            b0, b1 = _bucket_at(tab, nb, edge), _bucket_at(tab, nb, n - 1 - edge)
            if 4 * (b1 - b0 + 1) < nb:  # outliers stretch the range: bucket the central values again
                new_origin = origin + b0 / scale
                scale = (nb - 1) / ((b1 + 1 - b0) / scale)
                origin = new_origin
                _scatter(row, origin, scale, nb, has_nan, tab, bucket, fv, fill)
        # tab[_DONE, b] == k: bucket b sorted in this row
        med = _value_at(fv, tab, k, nb, n // 2)
        v84 = _value_at(fv, tab, k, nb, i84)
        spread = half * (v84 - _value_at(fv, tab, k, nb, i16))
        if not spread > 0:  # more than 68 % equal values (clipped or quantised): use the upper side
            spread = _value_at(fv, tab, k, nb, i98) - med
        n_lo = _count_below(fv, tab, nb, origin, scale, med - clip * spread, False)
        n_keep = max(_count_below(fv, tab, nb, origin, scale, med + clip * spread, True) - n_lo, 1)
        lev = _value_at(fv, tab, k, nb, min(n_lo + n_keep // 2, n - 1))
        p_hi = min(max(n_lo + round(P84 * (n_keep - 1)), 0), n - 1)
        p_lo = min(max(n_lo + round(P16 * (n_keep - 1)), 0), n - 1)
        hi_v = _value_at(fv, tab, k, nb, p_hi)
        central = half * (hi_v - _value_at(fv, tab, k, nb, p_lo))
        n_tail = max(_count_below(fv, tab, nb, origin, scale, lev + tail * max(central, spread), True), 1)
        p_up = min(max(round(P98 * (n_tail - 1)), 0), n - 1)
        upper = half * (_value_at(fv, tab, k, nb, p_up) - lev)
        level[k] = lev
        noise[k] = max(central, upper)
    return level, noise


__all__ = ["P16", "P84", "P98", "robust_level_noise_rows"]
