"""A stable argsort of float64 keys, compiled: the database builds' sorts (issue 13).

:func:`bucket_order` spreads the keys over evenly spaced buckets of their range, in input order, and
sorts each bucket by insertion (a merge sort for a crowded one): two linear passes and short sorts of
adjacent memory. The result is the permutation of a stable comparison sort
(``numpy.argsort(kind="stable")``) of the same keys. On a column of 3.9 million triangles' dihedral
angles (the esa_tetra3 camera's database) it takes 0.3 s on this project's machine, numpy's default
sort 0.7-1.0 s and the 11-bit LSD radix sort the builds used before 0.6-1.3 s.
"""

from __future__ import annotations

import numpy as np

from startrack.compiled import njit

#: keys per bucket of :func:`bucket_order`, on average
KEYS_PER_BUCKET = 4
#: a bucket with more keys than this is merge-sorted (insertion sort is quadratic)
INSERTION_MAX = 32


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


def sorted_with_order(x) -> tuple[np.ndarray, np.ndarray]:
    """``(order, x[order])``, ``order`` = ``numpy.argsort(x, kind="stable")`` of finite float64 keys (1-D),
    by :func:`bucket_order`."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"keys must be 1-D, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError("keys must be finite (NaN or infinity given)")
    order, keys = np.empty(x.shape[0], np.int64), np.empty(x.shape[0])
    bucket_order(x, order, keys)
    return order, keys


__all__ = ["bucket_order", "sorted_with_order"]
