"""The 1-D k-vector (Mortari & Neta 2000) for range searching in a static array.

Build once on values ``y`` (N,): sort them (``s = y[order]``), lay a straight
line ``z(j) = m j + q`` (j = 0 … N-1) from just below ``s[0]`` to just above
``s[N-1]``, and store ``K[j]`` = the number of sorted values ``<= z(j)``. A range
query ``[lo, hi]`` maps ``lo`` and ``hi`` onto the line in O(1) (one division
each), reads a slightly larger window ``s[K[jb]:K[jt]]`` that is guaranteed to
contain every value in the range, and trims its two ends. For data spread
roughly like the line (the usual case; interstellar angles are close to it)
the window holds only a handful of extra elements, so a query costs O(1) plus
the output.

Exactness: the line index of ``lo`` is taken one step further down (and that of
``hi`` one step further up) to absorb floating-point rounding, and the trimmed
bounds are checked against their neighbours; in the rare case that check fails
(pathological data, rounding on huge values) the bounds are recomputed by
binary search. The answer is therefore always exactly ``{i : lo <= y[i] <= hi}``.

The numba kernels :func:`kvector_bounds` and :func:`kvector_bounds_many` work on
the raw arrays so that compiled search loops (Pyramid) can call them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from startrack.compiled import njit
from startrack.identify.stable_sort import sorted_counts

#: a k-vector holds fewer values than this (its counts are int32)
MAX_VALUES = 1 << 31


@njit(cache=True, nogil=True)
def _lower_bound(s, x, a, b):
    """First position p in [a, b) with s[p] >= x (b if none)."""
    while a < b:
        mid = (a + b) >> 1
        if s[mid] < x:
            a = mid + 1
        else:
            b = mid
    return a


@njit(cache=True, nogil=True)
def _upper_bound(s, x, a, b):
    """First position p in [a, b) with s[p] > x (b if none)."""
    while a < b:
        mid = (a + b) >> 1
        if s[mid] <= x:
            a = mid + 1
        else:
            b = mid
    return a


@njit(cache=True, nogil=True)
def kvector_bounds(s, K, m, q, lo, hi):
    """Positions ``(start, end)`` in the sorted values ``s`` with ``lo <= s[start:end] <= hi``.

    ``s`` (N,) sorted float64, ``K`` (N,) int32 k-vector, ``m``, ``q`` the line.
    Returns ``(0, 0)``-like empty bounds (``start == end``) when nothing matches
    (including ``lo > hi`` or NaN bounds). Its two steps, :func:`kvector_window` (the k-vector's read)
    and :func:`kvector_trim` (the sorted values' reads), may run in separate loops over many queries:
    each loop's reads then do not wait on each other's (``pyramid_kernels._pair_bounds``).
    """
    start, end = kvector_window(s, K, m, q, lo, hi)
    return kvector_trim(s, lo, hi, start, end)


@njit(cache=True, nogil=True, inline="always")
def kvector_window(s, K, m, q, lo, hi):
    """:func:`kvector_bounds`'s first step: the k-vector's window ``(start, end)`` around ``[lo, hi]``, or
    ``(-1, -1)`` when the answer is empty without one (no values, ``lo > hi`` or a NaN bound)."""
    n = s.shape[0]
    if n == 0 or not (lo <= hi):
        return -1, -1
    # line index of lo (one step down) and hi (one step up), clipped in float first
    fb = np.floor((lo - q) / m) - 1.0
    ft = np.ceil((hi - q) / m) + 1.0
    if fb < 0.0:
        start = 0
    elif fb > n - 1:
        start = n
    else:
        start = K[int(fb)]
    if ft < 0.0:
        end = 0
    elif ft >= n - 1:
        end = n
    else:
        end = K[int(ft)]
    if start > end:
        start = end
    return start, end


@njit(cache=True, nogil=True, inline="always")
def kvector_trim(s, lo, hi, start, end):
    """:func:`kvector_bounds`'s second step: the window :func:`kvector_window` gave, trimmed to ``[lo, hi]``
    (``(0, 0)`` for its ``(-1, -1)``)."""
    if start < 0:
        return 0, 0
    n = s.shape[0]
    # trim the window's ends
    while start < end and s[start] < lo:
        start += 1
    while end > start and s[end - 1] > hi:
        end -= 1
    # verify the window was wide enough; if not (rounding), binary search
    if (start > 0 and s[start - 1] >= lo) or (end < n and s[end] <= hi):
        start = _lower_bound(s, lo, 0, n)
        end = _upper_bound(s, hi, start, n)
    return start, end


@njit(cache=True, nogil=True)
def kvector_bounds_many(s, K, m, q, lo, hi, starts, ends):
    """Batched :func:`kvector_bounds` over arrays ``lo``, ``hi``; writes ``starts``, ``ends``."""
    for t in range(lo.shape[0]):
        a, b = kvector_bounds(s, K, m, q, lo[t], hi[t])
        starts[t] = a
        ends[t] = b


@dataclass(frozen=True)
class KVector:
    """A 1-D k-vector over values ``y`` (see the module docstring).

    Attributes
    ----------
    sorted_values : (N,) float64
        ``y`` sorted ascending.
    order : (N,) int64 or None
        ``y[order] == sorted_values`` (stable sort, so equal values keep input order); None when ``y``
        was sorted already (the identity, not stored: :func:`kvector_of_sorted`).
    K : (N,) int32
        ``K[j]`` = number of sorted values ``<= m * j + q`` (N < 2³¹: half the memory of int64, and a
        memory-mapped Pyramid database's K is read at random, so all of it is resident).
    m, q : float
        Slope and intercept of the line.
    """

    sorted_values: np.ndarray
    order: np.ndarray | None
    K: np.ndarray
    m: float
    q: float

    def __len__(self) -> int:
        return int(self.sorted_values.size)

    def bounds(self, lo: float, hi: float) -> tuple[int, int]:
        """``(start, end)``: positions in :attr:`sorted_values` of the values in ``[lo, hi]``."""
        a, b = kvector_bounds(self.sorted_values, self.K, self.m, self.q, float(lo), float(hi))
        return int(a), int(b)

    def query(self, lo: float, hi: float) -> np.ndarray:
        """Indices into the original ``y`` of the values with ``lo <= y <= hi``, in ascending value order."""
        a, b = self.bounds(lo, hi)
        return np.arange(a, b, dtype=np.int64) if self.order is None else self.order[a:b]

    def bounds_many(self, lo, hi) -> tuple[np.ndarray, np.ndarray]:
        """Batched :meth:`bounds`: arrays ``starts, ends`` (int64) for arrays of ``lo`` and ``hi``."""
        lo = np.ascontiguousarray(lo, dtype=np.float64).ravel()
        hi = np.ascontiguousarray(hi, dtype=np.float64).ravel()
        if lo.shape != hi.shape:
            raise ValueError(f"lo and hi must have the same number of elements, got {lo.size} and {hi.size}")
        starts = np.empty(lo.size, np.int64)
        ends = np.empty(lo.size, np.int64)
        kvector_bounds_many(self.sorted_values, self.K, self.m, self.q, lo, hi, starts, ends)
        return starts, ends

    def count(self, lo: float, hi: float) -> int:
        a, b = self.bounds(lo, hi)
        return b - a

    def to_arrays(self, prefix: str = "kv_", with_values: bool = True) -> dict[str, np.ndarray]:
        """The arrays to store (e.g. in :func:`startrack.identify.cache.cached_arrays`); the order only when
        it is not the identity, the sorted values only ``with_values`` (a caller that stores them
        itself gives them back to :meth:`from_arrays`)."""
        out = {prefix + "sorted_values": self.sorted_values} if with_values else {}
        if self.order is not None:
            out[prefix + "order"] = self.order
        return {**out, prefix + "K": self.K, prefix + "line": np.array([self.m, self.q])}

    @classmethod
    def from_arrays(cls, arrays, prefix: str = "kv_", scan: bool = True, sorted_values=None) -> KVector:
        """Inverse of :meth:`to_arrays`; checks shapes, order and the line (``ValueError`` if inconsistent).

        ``scan=False`` checks shapes, the line and the ends of ``K`` and the values only, not that
        every value and count is sorted: for memory-mapped arrays already written whole (a scan
        reads every page of them; :mod:`startrack.identify.cache`). ``sorted_values``: the values
        when they were not stored with the k-vector (``to_arrays(with_values=False)``); an absent
        order is the identity.
        """
        s = arrays[prefix + "sorted_values"] if sorted_values is None else sorted_values
        s = np.ascontiguousarray(s, dtype=np.float64)
        order = arrays.get(prefix + "order")
        order = None if order is None else np.ascontiguousarray(order, dtype=np.int64)
        K = np.ascontiguousarray(arrays[prefix + "K"], dtype=np.int32)
        line = np.asarray(arrays[prefix + "line"], dtype=np.float64)
        n = s.size
        bad_order = order is not None and order.shape != (n,)
        if s.ndim != 1 or bad_order or K.shape != (n,) or line.shape != (2,):
            raise ValueError("k-vector arrays have inconsistent shapes")
        unsorted = scan and (np.any(np.diff(s) < 0) or np.any(np.diff(K) < 0))
        if n and (
            unsorted
            or s[0] > s[-1]
            or K[0] > K[-1]
            or K[-1] > n
            or K[0] < 0
            or not np.all(np.isfinite(line))
            or line[0] <= 0
        ):
            raise ValueError("k-vector arrays are not a valid k-vector (unsorted values, K or line)")
        return cls(s, order, K, float(line[0]), float(line[1]))


def build_kvector(values) -> KVector:
    """Build the k-vector of a 1-D array of finite values.

    Parameters
    ----------
    values : (N,) array_like
        Any finite numbers (duplicates allowed, N may be 0 or 1).

    Returns
    -------
    KVector
    """
    y = np.asarray(values, dtype=np.float64)
    if y.ndim != 1:
        raise ValueError(f"build_kvector takes a 1-D array, got shape {y.shape}")
    if not np.all(np.isfinite(y)):
        raise ValueError("build_kvector: values must be finite (found NaN or inf)")
    order = np.argsort(y, kind="stable").astype(np.int64)
    return _kvector(np.ascontiguousarray(y[order]), order)


def kvector_of_sorted(sorted_values) -> KVector:
    """:func:`build_kvector` of values already sorted ascending (finite; not checked): the same k-vector,
    its order the identity (``None``), without a sort or a copy of the values."""
    return _kvector(np.ascontiguousarray(sorted_values, dtype=np.float64), None)


def _kvector(s, order) -> KVector:
    n = s.size
    if n >= MAX_VALUES:
        raise ValueError(f"build_kvector: {n} values; a k-vector holds fewer than 2**31")
    if n == 0:
        return KVector(s, order, np.zeros(0, np.int32), 1.0, 0.0)
    ymin, ymax = float(s[0]), float(s[-1])
    # ξ keeps the line strictly outside the data at both ends (and m > 0 for constant data)
    xi = 4.0 * np.finfo(float).eps * max(abs(ymin), abs(ymax), np.finfo(float).tiny / np.finfo(float).eps)
    span = (ymax - ymin) + 2.0 * xi
    m = span / (n - 1) if n > 1 else span
    q = ymin - xi
    if not np.isfinite(m) or m <= 0:
        raise ValueError(f"build_kvector: value range too large or degenerate ({ymin} .. {ymax})")
    z = m * np.arange(n) + q  # ascending, as m > 0
    K = np.empty(n, np.int32)
    sorted_counts(s, z, True, K)  # numpy's searchsorted(s, z, side="right"), in one merge
    return KVector(s, order, K, float(m), float(q))


__all__ = [
    "KVector",
    "build_kvector",
    "kvector_of_sorted",
    "kvector_bounds",
    "kvector_bounds_many",
    "kvector_window",
    "kvector_trim",
]
