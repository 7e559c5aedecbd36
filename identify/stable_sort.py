"""A stable argsort of float64 keys and counts of sorted values, compiled: the database builds' sorts (issue 13).

:func:`bucket_order` spreads the keys over evenly spaced buckets of their range, in input order, and
sorts each bucket by insertion (a merge sort for a crowded one): two linear passes and short sorts of
adjacent memory. The result is the permutation of a stable comparison sort
(``numpy.argsort(kind="stable")``) of the same keys.

:func:`sort_rows` sorts the rows of a table by one column in two levels and carries the rows along:
the rows go to :data:`COARSE_KEYS`-key buckets of the column's range in input order (each bucket
written in sequence), then each bucket, a few tens of kB, is put in order by :func:`bucket_order`.
On this project's machine a random access to memory costs 130-260 ns (a virtual machine's page
walks, huge pages or not: docs/architecture.md), so one bucket pass over millions of keys, each
written to its own place, and a gather of each row in sorted order are what a build pays for; the two
levels write every row to one of ~500 places filled in turn and read it back from the cache. On
the 3.9 million triangles of the esa_tetra3 camera's database, a column's order and its sorted rows
take ~0.15 s on one thread (~0.09 s on two: each level is cut in parts, one a thread), against
0.4-0.5 s for :func:`bucket_order`'s order alone and 0.5-1 s more for the gather of the rows in that
order (numpy's ``data[order]``).
"""

from __future__ import annotations

import numpy as np

from startrack.ahead import build_threads, even_cuts, in_parallel
from startrack.compiled import njit

#: keys per bucket of :func:`bucket_order`, on average
KEYS_PER_BUCKET = 4
#: a bucket with more keys than this is merge-sorted (insertion sort is quadratic)
INSERTION_MAX = 32
#: keys per first-level bucket of :func:`sort_rows`, on average (a bucket's rows stay in the L2 cache)
COARSE_KEYS = 8192


@njit(cache=True, nogil=True, inline="always")
def _bucket(v, lo, scale, nb):
    """The bucket of key ``v``, clamped to ``[0, nb)`` before the conversion to an integer (``scale`` is
    infinite for keys a few subnormals apart, and a NaN, which a caller must not give, goes to 0): never
    out of bounds. Monotone in ``v``, as IEEE subtraction and multiplication are."""
    f = (v - lo) * scale
    if not f >= 1.0:
        return 0
    if f >= nb:
        return nb - 1
    return np.int64(f)


@njit(cache=True, nogil=True)
def bucket_order(x, order, keys):
    """Write the stable ascending order of the finite float64 keys ``x`` (1-D, any stride) to ``order``
    (int64) and the keys in that order to ``keys`` (float64): ``order`` is
    ``numpy.argsort(x, kind="stable")`` and ``keys`` is ``x[order]``.

    Buckets of equal width over ``[min, max]``, :data:`KEYS_PER_BUCKET` keys each on average; a key's
    bucket is computed twice (count, then scatter) rather than stored."""
    n = x.shape[0]
    if n == 0:
        return
    lo = x[0]
    hi = x[0]
    for i in range(n):
        lo = min(lo, x[i])
        hi = max(hi, x[i])
    if not hi > lo:  # one value (signed zeros included): the input order
        for i in range(n):
            order[i] = i
            keys[i] = x[i]
        return
    nb = max(1, n // KEYS_PER_BUCKET)
    scale = nb / (hi - lo)
    ends = np.zeros(nb + 1, np.int64)
    for i in range(n):
        ends[_bucket(x[i], lo, scale, nb) + 1] += 1
    for b in range(nb):
        ends[b + 1] += ends[b]
    for i in range(n):  # ends[b] runs from bucket b's start to its end; in input order within it
        b = _bucket(x[i], lo, scale, nb)
        p = ends[b]
        ends[b] = p + 1
        order[p] = i
        keys[p] = x[i]
    start = 0
    for b in range(nb):
        end = ends[b]
        if end - start > INSERTION_MAX:
            sub = np.argsort(keys[start:end], kind="mergesort")
            idx = order[start:end][sub]
            val = keys[start:end][sub]
            order[start:end] = idx
            keys[start:end] = val
        else:
            for j in range(start + 1, end):
                v, t = keys[j], order[j]
                k = j - 1
                while k >= start and keys[k] > v:  # strictly greater: equal keys keep input order
                    keys[k + 1] = keys[k]
                    order[k + 1] = order[k]
                    k -= 1
                keys[k + 1] = v
                order[k + 1] = t
        start = end


@njit(cache=True, nogil=True)
def _key_range(data, kcol, i0, i1, out):
    """``out[0]``, ``out[1]``: the least and greatest of the keys ``data[i0:i1, kcol]`` (``i0 < i1``)."""
    lo = data[i0, kcol]
    hi = lo
    for i in range(i0, i1):
        lo = min(lo, data[i, kcol])
        hi = max(hi, data[i, kcol])
    out[0] = lo
    out[1] = hi


@njit(cache=True, nogil=True)
def _coarse_counts(data, kcol, lo, scale, nc, i0, i1, counts):
    """Add the rows ``[i0, i1)`` to the row counts of their first-level buckets, ``counts`` (nc,) int64."""
    for i in range(i0, i1):
        counts[_bucket(data[i, kcol], lo, scale, nc)] += 1


@njit(cache=True, nogil=True)
def _coarse_scatter(data, kcol, lo, scale, nc, i0, i1, fill, order, rows):
    """The rows ``[i0, i1)`` of ``data``, in input order, each to the next free place ``fill[b]`` of its
    first-level bucket ``b`` (advanced): its row index into ``order``, its values into ``rows``."""
    k = data.shape[1]
    for i in range(i0, i1):
        b = _bucket(data[i, kcol], lo, scale, nc)
        p = fill[b]
        fill[b] = p + 1
        order[p] = i
        for c in range(k):
            rows[p, c] = data[i, c]


@njit(cache=True, nogil=True)
def _sort_buckets(ends, b0, b1, kcol, order, rows):
    """Second level: each first-level bucket ``b`` of ``[b0, b1)`` (places ``ends[b]`` to ``ends[b + 1]``),
    its rows ``rows`` and indices ``order`` put in order in place by :func:`bucket_order` of its keys
    ``rows[:, kcol]``."""
    k = rows.shape[1]
    big = 0
    for b in range(b0, b1):
        big = max(big, ends[b + 1] - ends[b])
    local = np.empty(big, np.int64)
    keys = np.empty(big)
    order_b = np.empty(big, np.int64)
    rows_b = np.empty((big, k))
    for b in range(b0, b1):
        s = ends[b]
        m = ends[b + 1] - s
        if m < 2:
            continue
        bucket_order(rows[s : s + m, kcol], local[:m], keys[:m])
        for t in range(m):
            order_b[t] = order[s + t]
            for c in range(k):
                rows_b[t, c] = rows[s + t, c]
        for t in range(m):
            q = local[t]
            order[s + t] = order_b[q]
            for c in range(k):
                rows[s + t, c] = rows_b[q, c]


def _coarse_grid(n: int, lo: float, hi: float) -> tuple[int, float]:
    """(first-level buckets, their scale) of ``n`` keys in ``[lo, hi]``: :data:`COARSE_KEYS` keys a bucket on
    average, one bucket when all keys are equal."""
    if not hi > lo:
        return 1, 0.0
    nc = max(1, n // COARSE_KEYS)
    return nc, nc / (hi - lo)


def sort_rows(data, kcol: int, order, rows, threads: int = 1) -> None:
    """Write the stable ascending order of the finite keys ``data[:, kcol]`` to ``order`` (int64) and the
    rows of ``data`` (N, k) float64 (any strides) in that order to ``rows`` (N, k) float64: ``order`` is
    ``numpy.argsort(data[:, kcol], kind="stable")`` and ``rows`` is ``data[order]``.

    First level: buckets of equal width over the column's range, :data:`COARSE_KEYS` rows each on
    average, filled in input order; second: each bucket's rows put in order in place by
    :func:`bucket_order` of its keys (stable within a bucket, and the buckets are in key order).
    With ``threads`` > 1 each level is shared by that many threads (:func:`startrack.ahead.in_parallel`):
    the rows cut in consecutive parts, each part's rows counted and scattered to places after those of
    the parts before it in every bucket (so the order is the same), then the buckets cut in parts of
    about as many rows; below :data:`PARALLEL_MIN_ROWS` rows one thread does it all."""
    n = data.shape[0]
    if n == 0:
        return
    cuts = even_cuts(n, PARALLEL_MIN_ROWS, threads)
    parts = len(cuts) - 1
    spans = list(zip(cuts[:-1], cuts[1:]))
    lims = np.empty((parts, 2))
    _each(parts, lambda p: _key_range(data, kcol, spans[p][0], spans[p][1], lims[p]))
    lo, hi = float(lims[:, 0].min()), float(lims[:, 1].max())
    nc, scale = _coarse_grid(n, lo, hi)
    counts = np.zeros((parts, nc), np.int64)
    _each(parts, lambda p: _coarse_counts(data, kcol, lo, scale, nc, spans[p][0], spans[p][1], counts[p]))
    ends = np.zeros(nc + 1, np.int64)
    np.cumsum(counts.sum(axis=0), out=ends[1:])
    fills = ends[:nc] + np.cumsum(counts, axis=0) - counts  # part p after parts 0..p-1 in each bucket
    _each(parts, lambda p: _coarse_scatter(data, kcol, lo, scale, nc, spans[p][0], spans[p][1], fills[p], order, rows))
    bcuts = [0, *np.searchsorted(ends, cuts[1:-1], side="left").tolist(), nc]
    _each(parts, lambda p: _sort_buckets(ends, bcuts[p], max(bcuts[p], bcuts[p + 1]), kcol, order, rows))


#: rows below which :func:`sort_rows` keeps to one thread (a thread's start costs ~0.1 ms)
PARALLEL_MIN_ROWS = 1 << 16


def _each(parts: int, call) -> None:
    """``call(p)`` for every part ``p``, in parallel when there are several."""
    if parts == 1:
        call(0)
    else:
        in_parallel([lambda p=p: call(p) for p in range(parts)])


@njit(cache=True, nogil=True)
def sorted_counts(s, z, inclusive, out):
    """``out[j]`` = ``numpy.searchsorted(s, z[j], side="right" if inclusive else "left")``: how many of the
    ascending values ``s`` are below (``inclusive``: at most) each of the ascending values ``z``, by one
    merge of the two. A binary search per value of ``z`` reads ~20 scattered values of a column of
    millions, each a cache miss on this project's machine: a k-vector's counts took 0.2 s that way."""
    i = 0
    n = s.shape[0]
    for j in range(z.shape[0]):
        g = z[j]
        if inclusive:
            while i < n and s[i] <= g:
                i += 1
        else:
            while i < n and s[i] < g:
                i += 1
        out[j] = i


def _finite_keys(x, what: str) -> None:
    if not np.isfinite(x).all():
        raise ValueError(f"{what} must be finite (NaN or infinity given)")


def sorted_with_order(x) -> tuple[np.ndarray, np.ndarray]:
    """``(order, x[order])``, ``order`` = ``numpy.argsort(x, kind="stable")`` of finite float64 keys (1-D),
    by :func:`sort_rows`."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"keys must be 1-D, got shape {x.shape}")
    _finite_keys(x, "keys")
    order, keys = np.empty(x.shape[0], np.int64), np.empty((x.shape[0], 1))
    sort_rows(np.ascontiguousarray(x).reshape(-1, 1), 0, order, keys)  # contiguous: one compiled type
    return order, keys.reshape(-1)


def sorted_rows(data, kcol: int, out=None, threads: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(order, data[order])``, ``order`` = ``numpy.argsort(data[:, kcol], kind="stable")``, of a table
    ``data`` (N, k) of finite float64 values (its column ``kcol`` the keys), by :func:`sort_rows`.

    ``out``: ``(order, rows)`` to write them to (int64 (N,) and C-contiguous float64 (N, k), neither
    overlapping ``data``), e.g. a previous sort's: a build sorting one table by each of its columns
    in turn then touches fresh memory once. ``threads``: default :func:`startrack.ahead.build_threads`.
    """
    data = np.ascontiguousarray(data, dtype=np.float64)  # one compiled type
    if data.ndim != 2 or not (0 <= int(kcol) < data.shape[1]):
        raise ValueError(f"data must be 2-D with a column {kcol!r}, got shape {data.shape}")
    _finite_keys(data[:, kcol], "keys")
    if out is None:
        order, rows = np.empty(data.shape[0], np.int64), np.empty(data.shape)
    else:
        order, rows = out
        if not (
            order.shape == data.shape[:1]
            and order.dtype == np.int64
            and rows.shape == data.shape
            and rows.dtype == np.float64
            and order.flags.c_contiguous
            and rows.flags.c_contiguous
        ):
            raise ValueError(f"out must be int64 ({data.shape[0]},) and C-contiguous float64 {data.shape}")
    sort_rows(data, int(kcol), order, rows, build_threads() if threads is None else threads)
    return order, rows


__all__ = ["bucket_order", "sort_rows", "sorted_counts", "sorted_rows", "sorted_with_order"]
