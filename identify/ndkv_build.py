"""Building the n-dimensional k-vector's per-dimension arrays (:class:`startrack.identify.ndkv.NDKVector`).

A dimension's part is its sorting permutation's k-vector counts on an evenly spaced grid
(:func:`_kvector_row`) and its entries: every point's float32 values, row and sorted position,
in blocks of :data:`startrack.identify.ndkv_kernels.BLOCK` sorted positions each ordered by the next
dimension's value, with a fence of every :data:`startrack.identify.ndkv_kernels.FENCE`-th secondary value
(:func:`_entries_chunk`, compiled). :func:`dimension_pieces` yields the entries in pieces of
:data:`CHUNK` positions, so that a large database is written to its cache piece by piece
(:class:`startrack.identify.cache.Pieces`) instead of being held whole; :func:`dimension_arrays`
gives them in one array. The queries are in :mod:`startrack.identify.ndkv_kernels`.
"""

from __future__ import annotations

from functools import partial

import numpy as np

from startrack.ahead import build_threads, in_parallel
from startrack.compiled import njit
from startrack.identify.ndkv_kernels import BLOCK, BLOCK_SHIFT, FENCE, FENCE_SHIFT
from startrack.identify.stable_sort import bucket_order, sorted_counts, sorted_rows

_BUILD_BLOCKS = 16  # blocks per piece of the entries


def _check_orders(orders, data) -> None:
    nd, m = orders.shape
    if m and (data.shape != (m, nd) or int(orders.min()) < 0 or int(orders.max()) >= m):
        raise ValueError(f"orders {orders.shape} do not index the rows of data {data.shape}")


@njit(cache=True, nogil=True)
def _entries_chunk(src, od, in_order, d, c0, c1, bits, vals):
    """Dimension ``d``'s entries of sorted positions ``[c0, c1)`` (``c0`` a multiple of :data:`BLOCK`) into
    ``bits`` (c1 - c0, n + 2) int32 and its float32 view ``vals``: each block by the (float64) secondary
    value (stable: ties by position; the float32 copies keep that order, rounding being monotone).
    ``src`` holds the points in sorted order (``in_order``: row ``p`` is sorted position ``p``'s point)
    or in their own order (``in_order`` false: each is gathered through ``od``, the sorting permutation)."""
    nd = src.shape[1]
    sd = (d + 1) % nd
    rows_v = np.empty((1 << BLOCK_SHIFT, nd))
    key = np.empty(1 << BLOCK_SHIFT)
    key_sorted = np.empty(1 << BLOCK_SHIFT)
    order = np.empty(1 << BLOCK_SHIFT, np.int64)
    for bs in range(c0, c1, 1 << BLOCK_SHIFT):
        n = min(bs + (1 << BLOCK_SHIFT), c1) - bs
        for t in range(n):
            r = bs + t if in_order else od[bs + t]
            for dd in range(nd):
                rows_v[t, dd] = src[r, dd]
            key[t] = rows_v[t, sd]
        local = order[:n]
        bucket_order(key[:n], local, key_sorted[:n])  # a stable sort's order (a mergesort's)
        w0 = bs - c0
        for t in range(n):
            q = local[t]
            for dd in range(nd):
                vals[w0 + t, dd] = rows_v[q, dd]
            bits[w0 + t, nd] = od[bs + q]
            bits[w0 + t, nd + 1] = bs + q


CHUNK = _BUILD_BLOCKS * BLOCK
"""Sorted positions per piece of :func:`dimension_pieces` (a multiple of :data:`FENCE`)."""


def dimension_pieces(data, d: int, n_bins: int, od=None, rows=None):
    """Dimension ``d``'s part of an :class:`NDKVector` of points ``data`` (M, n) (C-contiguous, finite), its
    entries in pieces of :data:`CHUNK` sorted positions: ``(kvs_d (n_bins + 2,), (z0, inv_h), fence_d,
    pieces)``; ``pieces()`` yields them ((<= CHUNK, n + 2) int32, two buffers refilled in turn: each stays
    as it is until the piece after the next is asked for) and fills ``fence_d``. ``od``: the sorting
    permutation (default the stable one, ``np.argsort(data[:, d], kind="stable")``, by
    :func:`~startrack.identify.stable_sort.sorted_rows`, which carries the points along: the entries then
    read them in sequence, not one scattered row at a time); ``rows``: with ``od``, ``data[od]`` (what
    ``sorted_rows`` gives, e.g. into the buffers of another dimension's sort)."""
    m, nd = data.shape
    if od is None:
        od, rows = sorted_rows(data, d)
    else:
        od = np.ascontiguousarray(od, dtype=np.int64)
    in_order = rows is not None
    src = rows if in_order else data
    col = src[:, d] if in_order else data[od, d]
    kvs_d = np.empty(n_bins + 2, np.int64)
    line = _kvector_row(col, n_bins, kvs_d)
    del col
    fence_d = np.empty(-(-m // FENCE))
    sd = (d + 1) % nd

    def pieces():
        bufs = [np.empty((min(CHUNK, m), nd + 2), np.int32) for _ in range(2 if m > CHUNK else 1)]
        threads = build_threads()
        for k, c0 in enumerate(range(0, m, CHUNK)):
            c1 = min(c0 + CHUNK, m)
            bits = bufs[k % len(bufs)][: c1 - c0]
            vals = bits.view(np.float32)
            blocks = -(-(c1 - c0) // BLOCK)  # the piece's blocks shared by the threads, whole
            n = min(threads, blocks)
            cuts = [min(c1, c0 + (blocks * p // n) * BLOCK) for p in range(n + 1)]
            in_parallel(
                [
                    partial(_entries_chunk, src, od, in_order, d, a, b, bits[a - c0 : b - c0], vals[a - c0 : b - c0])
                    for a, b in zip(cuts[:-1], cuts[1:])
                ]
            )
            fence_d[c0 >> FENCE_SHIFT : -(-c1 // FENCE)] = vals[:: 1 << FENCE_SHIFT, sd]
            yield bits

    return kvs_d, line, fence_d, pieces


def dimension_arrays(data, d: int, n_bins: int, od=None, out=None):
    """:func:`dimension_pieces` in one array: ``(entries_d (M, n + 2) int32, kvs_d (n_bins + 2,) int64, z0,
    inv_h, fence_d)``, the entries written to ``out`` when given."""
    kvs_d, (z0, inv_h), fence_d, pieces = dimension_pieces(data, d, n_bins, od)
    entries_d = np.empty((data.shape[0], data.shape[1] + 2), np.int32) if out is None else out
    for c0, piece in zip(range(0, data.shape[0], CHUNK), pieces()):
        entries_d[c0 : c0 + piece.shape[0]] = piece
    return entries_d, kvs_d, z0, inv_h, fence_d


def default_bins(m: int) -> int:
    """Grid intervals per dimension of :meth:`NDKVector.build`'s default."""
    return max(1, m // 16)


def _kvector_row(s, nb: int, out) -> tuple[float, float]:
    """k-vector counts ``out`` (nb + 2,) of the sorted values ``s`` (M,); returns the grid's (z0, inv_h)."""
    m = s.shape[0]
    out[nb + 1] = m
    if not m:
        out[: nb + 1] = 0
        return 0.0, 1.0
    lo, hi = float(s[0]), float(s[-1])
    span = hi - lo
    # widen by a few ulps so that both extremes fall strictly inside the grid
    pad = 4 * np.finfo(float).eps * max(abs(lo), abs(hi), 1.0)
    lo -= pad
    span += 2 * pad
    grid = lo + np.arange(nb + 1) * (span / nb)
    sorted_counts(s, grid, False, out[: nb + 1])
    return lo, nb / span


def _blocked_copies(data, orders) -> tuple[np.ndarray, np.ndarray]:
    """``(entries (n, M, n + 2) int32, fence (n, ceil(M / FENCE)) float64)`` of points ``data`` (M, n)
    with per-dimension sorting permutations ``orders`` (n, M): see :class:`NDKVector` (a build step)."""
    _check_orders(orders, data)
    nd, m = orders.shape
    entries = np.empty((nd, m, nd + 2), np.int32)
    fence = np.empty((nd, -(-m // FENCE)))
    for d in range(nd):
        fence[d] = dimension_arrays(data, d, 1, orders[d], out=entries[d])[4]
    return entries, fence


__all__ = ["CHUNK", "default_bins", "dimension_arrays", "dimension_pieces"]
