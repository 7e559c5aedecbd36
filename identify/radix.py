"""A stable radix argsort of float64 keys, compiled: the database builds' sorts (issue 13).

The keys' bits are mapped to unsigned integers of the same order (finite values; ``-0.0`` as ``+0.0``,
which compare equal), then sorted least significant digit first, each pass a stable counting sort;
a pass whose digit is the same for every key is skipped. The result is the permutation of a stable
comparison sort (``numpy.argsort(kind="stable")``) of the same keys, in a few linear passes.
"""

from __future__ import annotations

import numpy as np

from startrack.compiled import njit

_SIGN = np.uint64(1 << 63)
_ALL = np.uint64(0xFFFFFFFFFFFFFFFF)


@njit(cache=True, nogil=True)
def radix_order(x, order, digit_bits):
    """Write the stable ascending order of the finite float64 keys ``x`` (1-D) to ``order`` (int64),
    sorting ``digit_bits`` bits a pass (8 for thousands of keys, 11 for millions)."""
    n = x.shape[0]
    f = np.empty(n)
    for i in range(n):
        f[i] = x[i] + 0.0  # -0.0 becomes +0.0
    fu = f.view(np.uint64)
    src_k = np.empty(n, np.uint64)
    for i in range(n):
        u = fu[i]
        src_k[i] = (u ^ _ALL) if (u >> np.uint64(63)) != np.uint64(0) else (u | _SIGN)
    dst_k = fu  # f's memory, reused
    src_i = order
    dst_i = np.empty(n, np.int64)
    for i in range(n):
        src_i[i] = i
    nb = 1 << digit_bits
    mask = np.uint64(nb - 1)
    count = np.empty(nb, np.int64)
    swapped = False
    for shift in range(0, 64, digit_bits):
        sh = np.uint64(shift)
        count[:] = 0
        for i in range(n):
            count[np.int64((src_k[i] >> sh) & mask)] += 1
        if n == 0 or count[np.int64((src_k[0] >> sh) & mask)] == n:
            continue  # one digit for every key: the pass would not move any
        pos = 0
        for b in range(nb):
            c = count[b]
            count[b] = pos
            pos += c
        for i in range(n):
            b = np.int64((src_k[i] >> sh) & mask)
            p = count[b]
            count[b] = p + 1
            dst_k[p] = src_k[i]
            dst_i[p] = src_i[i]
        src_k, dst_k = dst_k, src_k
        src_i, dst_i = dst_i, src_i
        swapped = not swapped
    if swapped:
        for i in range(n):
            dst_i[i] = src_i[i]  # dst_i is ``order`` again


def argsort_stable(x) -> np.ndarray:
    """``numpy.argsort(x, kind="stable")`` of finite float64 keys (1-D), by :func:`radix_order`."""
    x = np.ascontiguousarray(x, dtype=np.float64)
    order = np.empty(x.shape[0], np.int64)
    radix_order(x, order, 11 if x.shape[0] > 1 << 16 else 8)
    return order


__all__ = ["radix_order", "argsort_stable"]
