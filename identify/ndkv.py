"""The n-dimensional k-vector (Arnas, Leake & Mortari 2020) for orthogonal range searching.

A k-vector is kept for every dimension ``d`` of an ``(M, n)`` data set: the
permutation ``order[d]`` that sorts column ``d`` and, on an evenly spaced grid
``z_i = lo_d + i h_d`` (``i = 0..B``, the straight line of Mortari's k-vector
through the extreme values), the counts ``kv[d][i] = #{values < z_i}``. For a
box ``[lo, hi]`` the sorted positions of the values inside ``[lo_d, hi_d]``
lie within ``kv[d][floor((lo_d - z_0)/h)] .. kv[d][floor((hi_d - z_0)/h) + 1]``,
found in O(1), and the width of that window is an O(1) upper bound on the
number of candidates of dimension ``d``. A query takes the dimension with the
smallest window and checks only its elements against every bound.

The query loops are compiled with numba. Indices returned are rows of the
data, in ascending order of the chosen dimension's values (not row order).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from startrack.compiled import njit


@njit(cache=True, nogil=True)
def _window(kv, z0, inv_h, nb, lo, hi):
    """Sorted-position window [start, stop) containing every value in [lo, hi]."""
    if hi < lo:
        return 0, 0
    a = (lo - z0) * inv_h
    b = (hi - z0) * inv_h
    if b < 0.0 or a > nb:
        return 0, 0
    # one grid cell of slack on each side absorbs rounding between build and query
    ia = 0 if a < 1.0 else int(a) - 1
    ib = nb + 1 if b >= nb - 1 else int(b) + 2
    return kv[ia], kv[ib]


@njit(cache=True, nogil=True)
def _best_dim(kvs, z0s, inv_hs, nb, lo, hi):
    nd = lo.shape[0]
    best, bstart, bstop = -1, 0, 0
    for d in range(nd):
        s, e = _window(kvs[d], z0s[d], inv_hs[d], nb, lo[d], hi[d])
        if best < 0 or e - s < bstop - bstart:
            best, bstart, bstop = d, s, e
    return best, bstart, bstop


@njit(cache=True, nogil=True)
def _scan(data, orders, sdata, kvs, z0s, inv_hs, nb, lo, hi, out, max_keep):
    """Rows inside one box: the k-vector window of the best dimension ``d``, filtered on the
    columns ``sdata[d]`` (the points in ``d``'s sorted order, contiguous per dimension).

    A first branch-free pass counts the hits and remembers the last one (LLVM vectorises it);
    a second pass collects them only when more than one is wanted. Writes up to ``max_keep``
    rows to ``out`` and returns the count.
    """
    d, s, e = _best_dim(kvs, z0s, inv_hs, nb, lo, hi)
    if e <= s:
        return 0
    cols = sdata[d]
    nd = lo.shape[0]
    c = 0
    last = -1
    if nd == 3:
        x0, x1, x2 = cols[0], cols[1], cols[2]
        l0, l1, l2, h0, h1, h2 = lo[0], lo[1], lo[2], hi[0], hi[1], hi[2]
        for p in range(s, e):
            ok = (x0[p] >= l0) & (x0[p] <= h0) & (x1[p] >= l1) & (x1[p] <= h1) & (x2[p] >= l2) & (x2[p] <= h2)
            c += ok
            last = max(last, p if ok else -1)
    else:
        for p in range(s, e):
            ok = True
            for dd in range(nd):
                v = cols[dd, p]
                ok &= (v >= lo[dd]) & (v <= hi[dd])
            c += ok
            last = max(last, p if ok else -1)
    if c == 0 or max_keep <= 0:
        return c
    if c == 1 or max_keep == 1:
        out[0] = orders[d][last]
        return c
    _collect(orders, sdata, kvs, z0s, inv_hs, nb, lo, hi, out[:max_keep])
    return c


@njit(cache=True, nogil=True)
def _collect(orders, sdata, kvs, z0s, inv_hs, nb, lo, hi, out):
    """Write the first ``out.size`` rows inside the box to ``out`` (one pass over the window)."""
    d, s, e = _best_dim(kvs, z0s, inv_hs, nb, lo, hi)
    cols = sdata[d]
    nd = lo.shape[0]
    w = 0
    for p in range(s, e):
        if w == out.shape[0]:
            break
        ok = True
        for dd in range(nd):
            v = cols[dd, p]
            ok &= (v >= lo[dd]) & (v <= hi[dd])
        if ok:
            out[w] = orders[d][p]
            w += 1


@njit(cache=True, nogil=True)
def _count_many(data, orders, sdata, kvs, z0s, inv_hs, nb, los, his, max_keep, first):
    """Per box: number of rows inside (``counts``) and up to ``max_keep`` of them (``first``)."""
    m = los.shape[0]
    counts = np.zeros(m, np.int64)
    for q in range(m):
        counts[q] = _scan(data, orders, sdata, kvs, z0s, inv_hs, nb, los[q], his[q], first[q], max_keep)
    return counts


@njit(cache=True, nogil=True)
def _gather(cols, d, s, e, lo, hi, out, w):
    """Append the sorted positions ``s..e`` (of dimension ``d``) inside the box to ``out`` from ``w``.

    Column ``d`` is sorted, so a binary search trims ``s..e`` to its exact range and
    the scan tests only the other columns. Branch-free: every position is stored and
    the end advances only for those inside, so ``out`` needs room for the whole
    window past ``w``. Returns the new end.
    """
    s = s + np.searchsorted(cols[d, s:e], lo[d], side="left")
    e = s + np.searchsorted(cols[d, s:e], hi[d], side="right")
    nd = lo.shape[0]
    if nd == 3:
        d1 = 1 if d == 0 else 0
        d2 = 1 if d == 2 else 2
        x1, x2 = cols[d1], cols[d2]
        l1, l2, h1, h2 = lo[d1], lo[d2], hi[d1], hi[d2]
        for p in range(s, e):
            out[w] = p
            w += (x1[p] >= l1) & (x1[p] <= h1) & (x2[p] >= l2) & (x2[p] <= h2)
        return w
    for p in range(s, e):
        ok = True
        for dd in range(nd):
            v = cols[dd, p]
            ok &= (v >= lo[dd]) & (v <= hi[dd])
        out[w] = p
        w += ok
    return w


@njit(cache=True, nogil=True)
def _positions(sdata, kvs, z0s, inv_hs, nb, los, his):
    """Per box its best dimension (Q,), CSR offsets (Q + 1,) and the sorted positions inside it.

    One pass over each box's window; the windows' total size bounds the output, so
    the positions are gathered into one buffer of that size, box after box.
    """
    m = los.shape[0]
    best = np.empty(m, np.int64)
    start = np.empty(m, np.int64)
    stop = np.empty(m, np.int64)
    total = 0
    for q in range(m):
        best[q], start[q], stop[q] = _best_dim(kvs, z0s, inv_hs, nb, los[q], his[q])
        total += max(stop[q] - start[q], 0)
    pos = np.empty(total, np.int64)
    offsets = np.zeros(m + 1, np.int64)
    w = 0
    for q in range(m):
        if stop[q] > start[q]:
            w = _gather(sdata[best[q]], best[q], start[q], stop[q], los[q], his[q], pos, w)
        offsets[q + 1] = w
    return best, offsets, pos


@njit(cache=True, nogil=True)
def _query_many(orders, sdata, kvs, z0s, inv_hs, nb, los, his, with_values):
    """All rows inside each box as CSR ``(offsets, rows)``, and their data (C, n) if ``with_values``.

    The values come from the per-dimension sorted copies, read in order, not from
    random rows of ``data`` (the same numbers).
    """
    best, offsets, pos = _positions(sdata, kvs, z0s, inv_hs, nb, los, his)
    nd = los.shape[1]
    rows = np.empty(offsets[-1], np.int64)
    values = np.empty((offsets[-1] if with_values else 0, nd), np.float64)
    for q in range(los.shape[0]):
        d = best[q]
        order = orders[d]
        cols = sdata[d]
        for i in range(offsets[q], offsets[q + 1]):
            rows[i] = order[pos[i]]
            if with_values:
                for dd in range(nd):
                    values[i, dd] = cols[dd, pos[i]]
    return offsets, rows, values


@njit(cache=True, nogil=True)
def _window_sizes(kvs, z0s, inv_hs, nb, los, his):
    m, nd = los.shape
    out = np.empty((m, nd), np.int64)
    for q in range(m):
        for d in range(nd):
            s, e = _window(kvs[d], z0s[d], inv_hs[d], nb, los[q, d], his[q, d])
            out[q, d] = e - s
    return out


def _sorted_copies_of(data, orders) -> np.ndarray:
    """``data[orders[d]].T`` per dimension (n, n, M): one compiled pass (a build step)."""
    from startrack.identify.triangle_kernels import sorted_copies

    nd, m = orders.shape
    out = np.empty((nd, nd, m), np.float64)
    if m:
        if data.shape != (m, nd) or int(orders.min()) < 0 or int(orders.max()) >= m:
            raise ValueError(f"orders {orders.shape} do not index the rows of data {data.shape}")
        sorted_copies(np.ascontiguousarray(data, dtype=np.float64), np.ascontiguousarray(orders, np.int64), out)
    return out


@dataclass(frozen=True)
class NDKVector:
    """An n-dimensional k-vector over the rows of ``data`` (M, n).

    Build with :meth:`build` (or :meth:`from_arrays` for stored arrays).

    Attributes
    ----------
    data : (M, n) float64
        The points (C-contiguous).
    orders : (n, M) int64
        ``orders[d]`` sorts ``data[:, d]`` ascending.
    kvs : (n, B + 2) int64
        k-vector counts per dimension on ``B + 1`` grid points (plus a final ``M``).
    z0, inv_h : (n,) float64
        Grid origin and inverse spacing per dimension.
    sorted_data : (n, n, M) float64
        ``data[orders[d]].T`` per dimension, derived (not stored in caches).
    """

    data: np.ndarray
    orders: np.ndarray
    kvs: np.ndarray
    z0: np.ndarray
    inv_h: np.ndarray
    sorted_data: np.ndarray = field(default=None, repr=False)

    def __post_init__(self):
        if self.sorted_data is None:
            # per dimension, the points in that dimension's sorted order, one column per
            # dimension: the scan of a k-vector window then reads contiguous memory
            object.__setattr__(self, "sorted_data", _sorted_copies_of(self.data, self.orders))

    @property
    def n_bins(self) -> int:
        return int(self.kvs.shape[1] - 2)

    @property
    def ndim(self) -> int:
        return int(self.data.shape[1])

    def __len__(self) -> int:
        return int(self.data.shape[0])

    @classmethod
    def build(cls, data, n_bins: int | None = None, orders=None, sorted_data=None) -> NDKVector:
        """Sort each dimension and build its k-vector.

        Parameters
        ----------
        data : (M, n) array_like
            Finite values.
        n_bins : int, optional
            Grid intervals per dimension. Mortari's k-vector uses ``M``; the default
            ``M // 16`` gives windows only ~16 points wider but a table 16 times
            smaller, which stays in cache (measured ~1.5x faster queries on the
            2.4-million-triangle database).
        orders : (n, M) array_like, optional
            Precomputed sorting permutations (e.g. from a cache).
        sorted_data : (n, n, M) ndarray, optional
            ``data[orders[d]].T`` per dimension, when the caller has it (trusted, not checked).
        """
        data = np.ascontiguousarray(np.asarray(data, dtype=np.float64))
        if data.ndim != 2 or data.shape[1] < 1:
            raise ValueError(f"data must be (M, n) with n >= 1, got shape {data.shape}")
        if not np.all(np.isfinite(data)):
            raise ValueError("data must be finite (NaN or inf found)")
        m, nd = data.shape
        nb = max(1, int(n_bins if n_bins is not None else m // 16))
        if orders is None:
            orders = np.empty((nd, m), np.int64)
            for d in range(nd):
                orders[d] = np.argsort(data[:, d])
        orders = np.ascontiguousarray(np.asarray(orders, dtype=np.int64))
        if orders.shape != (nd, m):
            raise ValueError(f"orders must have shape {(nd, m)}, got {orders.shape}")
        if sorted_data is None:
            sorted_data = _sorted_copies_of(data, orders)
        elif sorted_data.shape != (nd, nd, m):
            raise ValueError(f"sorted_data must have shape {(nd, nd, m)}, got {sorted_data.shape}")
        kvs = np.empty((nd, nb + 2), np.int64)
        z0 = np.zeros(nd)
        inv_h = np.ones(nd)
        for d in range(nd):
            s = sorted_data[d, d]
            if m:
                lo, hi = float(s[0]), float(s[-1])
                span = hi - lo
                # widen by a few ulps so that both extremes fall strictly inside the grid
                pad = 4 * np.finfo(float).eps * max(abs(lo), abs(hi), 1.0)
                lo -= pad
                span += 2 * pad
                z0[d], inv_h[d] = lo, nb / span
                grid = lo + np.arange(nb + 1) * (span / nb)
                kvs[d, : nb + 1] = np.searchsorted(s, grid, side="left")
            else:
                kvs[d, : nb + 1] = 0
            kvs[d, nb + 1] = m
        return cls(data, orders, kvs, z0, inv_h, sorted_data=sorted_data)

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays that :meth:`from_arrays` takes back (for an on-disk cache; orders as int32 when they fit)."""
        orders = self.orders.astype(np.int32) if self.orders.shape[1] < 2**31 else self.orders
        return {"ndkv_orders": orders, "ndkv_kvs": self.kvs, "ndkv_z0": self.z0, "ndkv_inv_h": self.inv_h}

    @classmethod
    def from_arrays(cls, data, arrays: dict) -> NDKVector:
        """Rebuild from ``data`` and the arrays of :meth:`arrays` (checked for consistency)."""
        data = np.ascontiguousarray(np.asarray(data, dtype=np.float64))
        orders = np.ascontiguousarray(arrays["ndkv_orders"], dtype=np.int64)
        kvs = np.ascontiguousarray(arrays["ndkv_kvs"], dtype=np.int64)
        nd, m = orders.shape
        if data.shape != (m, nd) or kvs.shape[0] != nd or kvs[0, -1] != m:
            raise ValueError(
                f"stored n-dimensional k-vector arrays (for {m} points in {nd} dimensions) "
                f"do not match the data {data.shape}"
            )
        return cls(data, orders, kvs, np.asarray(arrays["ndkv_z0"], float), np.asarray(arrays["ndkv_inv_h"], float))

    # ---- queries --------------------------------------------------------
    def _boxes(self, lo, hi):
        lo = np.atleast_2d(np.asarray(lo, dtype=np.float64))
        hi = np.atleast_2d(np.asarray(hi, dtype=np.float64))
        if lo.shape != hi.shape or lo.shape[1] != self.ndim:
            raise ValueError(f"box bounds must be (n,) or (Q, n) with n = {self.ndim}, got {lo.shape} and {hi.shape}")
        return np.ascontiguousarray(lo), np.ascontiguousarray(hi)

    def query(self, lo, hi) -> np.ndarray:
        """Rows with ``lo <= data <= hi`` in every dimension (one box, bounds (n,))."""
        offsets, rows = self.query_many(lo, hi)
        if offsets.size != 2:
            raise ValueError("query takes a single box; use query_many for several")
        return rows

    def query_many(self, lo, hi) -> tuple[np.ndarray, np.ndarray]:
        """Rows inside each of ``Q`` boxes as CSR: box ``q`` has ``rows[offsets[q]:offsets[q+1]]``."""
        lo, hi = self._boxes(lo, hi)
        offsets, rows, _ = _query_many(
            self.orders, self.sorted_data, self.kvs, self.z0, self.inv_h, self.n_bins, lo, hi, False
        )
        return offsets, rows

    def query_many_values(self, lo, hi) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """As :meth:`query_many`, plus ``values = data[rows]`` (C, n), read without random access."""
        lo, hi = self._boxes(lo, hi)
        return _query_many(self.orders, self.sorted_data, self.kvs, self.z0, self.inv_h, self.n_bins, lo, hi, True)

    def count_many(self, lo, hi, max_keep: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Number of rows in each box and the first ``max_keep`` of them (-1 padded).

        Returns ``(counts (Q,), rows (Q, max_keep))``. This is what a uniqueness
        test needs: ``counts == 1`` and ``rows[:, 0]``.
        """
        lo, hi = self._boxes(lo, hi)
        first = np.full((lo.shape[0], max(1, int(max_keep))), -1, np.int64)
        counts = _count_many(
            self.data,
            self.orders,
            self.sorted_data,
            self.kvs,
            self.z0,
            self.inv_h,
            self.n_bins,
            lo,
            hi,
            int(max_keep),
            first,
        )
        return counts, first

    def window_sizes(self, lo, hi) -> np.ndarray:
        """The O(1) per-dimension candidate counts (Q, n) (upper bounds of the true counts)."""
        lo, hi = self._boxes(lo, hi)
        return _window_sizes(self.kvs, self.z0, self.inv_h, self.n_bins, lo, hi)


__all__ = ["NDKVector"]
