"""The n-dimensional k-vector (Arnas, Leake & Mortari 2020) for orthogonal range searching.

A k-vector is kept for every dimension ``d`` of an ``(M, n)`` data set: the permutation ``order[d]`` that
sorts column ``d`` and, on an evenly spaced grid ``z_i = lo_d + i h_d`` (``i = 0..B``, the straight line of
Mortari's k-vector through the extreme values), the counts ``kv[d][i] = #{values < z_i}``. For a box
``[lo, hi]`` the sorted positions of the values inside ``[lo_d, hi_d]`` lie within
``kv[d][floor((lo_d - z_0)/h)] .. kv[d][floor((hi_d - z_0)/h) + 1]``, found in O(1), and the width of that
window is an O(1) upper bound on the number of candidates of dimension ``d``. A query takes the dimension
with the smallest window and checks its elements against every bound; they are stored in blocks ordered by a
second dimension (:class:`NDKVector`), so that only those also within the second dimension's bounds are read.

The query loops are compiled with numba (:mod:`startrack.identify.ndkv_kernels`). Indices returned are rows of the
data, in ascending order of the chosen dimension's values (not row order).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from startrack.identify.ndkv_kernels import BLOCK, FENCE, _count_many, _query_many, _window_sizes


@dataclass(frozen=True)
class NDKVector:
    """An n-dimensional k-vector over the rows of ``data`` (M, n).

    Build with :meth:`build` (or :meth:`from_arrays` for stored arrays).

    Per dimension ``d`` the points are kept as *entries* in ``d``'s sorted order cut into
    blocks of :data:`BLOCK` sorted positions, and within each block ordered by the next
    dimension ``(d + 1) % n`` (the *secondary* one). An entry holds the point's ``n`` values as
    float32, its row and its sorted position ``p`` (int32), side by side (``n + 2`` 4-byte words:
    20 bytes for a triangle, where float64 values would take 32). A search decides on the float32 values
    and, for a value within their rounding of the box's edge, on the row's float64 values (:attr:`data`),
    so that its answer is the float64 data's. The points of a k-vector window of ``d`` are those of a
    few blocks, and in each block a binary search on the secondary value (through
    :attr:`fence`, every :data:`FENCE`-th entry's secondary value) finds the contiguous run of
    entries that can be inside the box. A query reads those runs only: the other points of
    the window are not touched, nor their memory pages (a memory-mapped database holds in
    memory only what its searches read, and the kernel maps a file's pages 64 kB at a time).
    Rows come back in ascending order of ``d``'s values, as a scan of the whole window gives them.

    Attributes
    ----------
    data : (M, n) float64
        The points (C-contiguous).
    kvs : (n, B + 2) int64
        k-vector counts per dimension on ``B + 1`` grid points (plus a final ``M``).
    z0, inv_h : (n,) float64
        Grid origin and inverse spacing per dimension.
    entries : (n, M, n + 2) int32
        Per dimension, the entries in blocked order: ``n`` float32 values (their bits; see
        :attr:`values`), the row and the sorted position.
    fence : (n, ceil(M / FENCE)) float64
        Per dimension, the (float32) secondary value of every :data:`FENCE`-th entry.
    """

    data: np.ndarray
    kvs: np.ndarray
    z0: np.ndarray
    inv_h: np.ndarray
    entries: np.ndarray = field(repr=False)
    fence: np.ndarray = field(repr=False)

    @property
    def values(self) -> np.ndarray:
        """:attr:`entries` as float32 (n, M, n + 2): columns ``0..n-1`` are the values (a view)."""
        return self.entries.view(np.float32)

    @property
    def n_bins(self) -> int:
        return int(self.kvs.shape[1] - 2)

    @property
    def ndim(self) -> int:
        return int(self.data.shape[1])

    def __len__(self) -> int:
        return int(self.data.shape[0])

    @property
    def orders(self) -> np.ndarray:
        """``orders[d]`` (n, M) int64 sorts ``data[:, d]`` ascending (derived from :attr:`entries`: a copy)."""
        nd = self.entries.shape[0]
        out = np.empty((nd, self.entries.shape[1]), np.int64)
        for d in range(nd):
            out[d, self.entries[d, :, nd + 1]] = self.entries[d, :, nd]
        return out

    @property
    def sorted_data(self) -> np.ndarray:
        """``data[orders[d]].T`` per dimension (n, n, M) (derived: a copy)."""
        nd, m = self.entries.shape[:2]
        out = np.empty((nd, nd, m))
        for d in range(nd):
            out[d][:, self.entries[d, :, nd + 1]] = self.data[self.entries[d, :, nd]].T
        return out

    @classmethod
    def build(cls, data, n_bins: int | None = None, orders=None) -> NDKVector:
        """Sort each dimension and build its k-vector and entries.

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
        """
        from startrack.identify.ndkv_build import _check_orders, default_bins, dimension_arrays

        data = np.ascontiguousarray(np.asarray(data, dtype=np.float64))
        if data.ndim != 2 or data.shape[1] < 1:
            raise ValueError(f"data must be (M, n) with n >= 1, got shape {data.shape}")
        if not np.all(np.isfinite(data)):
            raise ValueError("data must be finite (NaN or inf found)")
        m, nd = data.shape
        if m >= 2**31:
            raise ValueError(f"{m} points: an NDKVector holds fewer than 2**31")
        nb = max(1, int(n_bins)) if n_bins is not None else default_bins(m)
        if orders is not None:
            orders = np.ascontiguousarray(np.asarray(orders, dtype=np.int64))
            if orders.shape != (nd, m):
                raise ValueError(f"orders must have shape {(nd, m)}, got {orders.shape}")
            _check_orders(orders, data)
        entries = np.empty((nd, m, nd + 2), np.int32)
        kvs = np.empty((nd, nb + 2), np.int64)
        z0 = np.zeros(nd)
        inv_h = np.ones(nd)
        fence = np.empty((nd, -(-m // FENCE)))
        for d in range(nd):  # one dimension's order at a time (a build holds no (n, M) orders)
            od = None if orders is None else orders[d]
            _, kvs[d], z0[d], inv_h[d], fence[d] = dimension_arrays(data, d, nb, od, out=entries[d])
        return cls(data, kvs, z0, inv_h, entries, fence)

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays that :meth:`from_arrays` takes back (for an on-disk cache; orders as int32 when they fit)."""
        orders = self.orders
        orders = orders.astype(np.int32) if orders.shape[1] < 2**31 else orders
        return {"ndkv_orders": orders, "ndkv_kvs": self.kvs, "ndkv_z0": self.z0, "ndkv_inv_h": self.inv_h}

    @classmethod
    def from_arrays(cls, data, arrays: dict) -> NDKVector:
        """Rebuild from ``data`` and the arrays of :meth:`arrays` (checked for consistency)."""
        from startrack.identify.ndkv_build import _blocked_copies

        data = np.ascontiguousarray(np.asarray(data, dtype=np.float64))
        orders = np.ascontiguousarray(arrays["ndkv_orders"], dtype=np.int64)
        kvs = np.ascontiguousarray(arrays["ndkv_kvs"], dtype=np.int64)
        nd, m = orders.shape
        if data.shape != (m, nd) or kvs.shape[0] != nd or kvs[0, -1] != m:
            raise ValueError(
                f"stored n-dimensional k-vector arrays (for {m} points in {nd} dimensions) "
                f"do not match the data {data.shape}"
            )
        entries, fence = _blocked_copies(data, orders)
        return cls(
            data, kvs, np.asarray(arrays["ndkv_z0"], float), np.asarray(arrays["ndkv_inv_h"], float), entries, fence
        )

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
        offsets, rows, _ = self._query(lo, hi, False, -1)
        return offsets, rows

    def query_many_values(self, lo, hi, max_rows: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """As :meth:`query_many`, plus ``values`` (C, n): ``data[rows]`` as the entries hold it (float32, within
        2**-24 relative), read without random access.

        ``max_rows``: a box holding more rows than this comes back empty (its scan stops at the first row
        over), for a caller that would skip such a box anyway (the robust NDSIA's ``max_candidates``).
        """
        if max_rows is not None and int(max_rows) < 0:
            raise ValueError(f"max_rows must be >= 0 or None, got {max_rows!r}")
        return self._query(lo, hi, True, -1 if max_rows is None else int(max_rows))

    def _query(self, lo, hi, with_values: bool, limit: int):
        lo, hi = self._boxes(lo, hi)
        arrays = (self.data, self.entries, self.values, self.fence, self.kvs, self.z0, self.inv_h, self.n_bins)
        return _query_many(*arrays, lo, hi, with_values, limit)

    def count_many(self, lo, hi, max_keep: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Number of rows in each box and the first ``max_keep`` of them (-1 padded).

        Returns ``(counts (Q,), rows (Q, max_keep))``. This is what a uniqueness
        test needs: ``counts == 1`` and ``rows[:, 0]``.
        """
        lo, hi = self._boxes(lo, hi)
        first = np.full((lo.shape[0], max(1, int(max_keep))), -1, np.int64)
        counts = _count_many(
            self.data,
            self.entries,
            self.values,
            self.fence,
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


__all__ = ["NDKVector", "BLOCK", "FENCE"]
