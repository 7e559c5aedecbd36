"""Sorting many short float32 rows in place: the background cells' sub-samples (a few hundred values a row).

On a CPU without AVX-512 numpy's row sort (an introsort per row, ~47 ns a value on 256-value rows) was half
of the centroider's time on a 1024² frame; with AVX-512 numpy sorts float32 by SIMD, several times faster.
:func:`sort_rows` has a least-significant-digit radix sort on the float32 bits, turned into unsigned keys
that order as the floats do (negative values' bits all flipped, positive values' sign bit set), 8 bits a
pass, a pass skipped where every key of the row shares its byte (the exponent byte of a background's level,
mostly): ~2.2× numpy's speed on a CPU without AVX-512. Which of the two sorts is faster is measured once a
process, on a synthetic block of such rows (:func:`radix_is_faster`); both give the same rows, so the
choice changes the time only. The radix result is ``np.sort``'s value for value (−0.0 before +0.0, which
``np.sort`` leaves in either order); a row holding NaN, which the keys would not put last, is left to
``np.sort``.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from startrack.compiled import njit


def sort_rows(a: np.ndarray, method: str | None = None) -> None:
    """Sort each row of a C-contiguous (M, n) float32 array in place, as ``a.sort(axis=-1)`` does.

    ``method``: ``"radix"`` or ``"numpy"``; None: the faster here (:func:`radix_is_faster`).
    """
    if a.dtype != np.float32 or a.ndim != 2 or not a.flags.c_contiguous or not a.flags.writeable:
        raise ValueError(f"sort_rows needs a writeable C-contiguous (M, n) float32 array, got {a.dtype} {a.shape}")
    if method not in (None, "radix", "numpy"):
        raise ValueError(f"method must be 'radix', 'numpy' or None, got {method!r}")
    if a.shape[1] < 2 or a.shape[0] == 0:
        return
    radix = radix_is_faster() if method is None else method == "radix"
    if not radix or not _radix_sort_rows(a.view(np.uint32)):  # a NaN: sorted rows stay sorted under np.sort
        a.sort(axis=-1)


@lru_cache(maxsize=1)
def radix_is_faster() -> bool:
    """Whether the radix sort beats ``np.sort`` on this CPU: the best of 3 times each on 64 rows of 256 quantised
    background samples (~1 ms once a process; AVX-512 numpy sorts float32 by SIMD)."""
    import time

    block = np.round(100 + np.random.default_rng(0).normal(0, 5, (64, 256))).astype(np.float32)
    best = {}
    for name in ("radix", "numpy", "radix", "numpy", "radix", "numpy"):
        work = block.copy()
        t0 = time.perf_counter()
        if name == "radix":
            _radix_sort_rows(work.view(np.uint32))
        else:
            work.sort(axis=-1)
        best[name] = min(best.get(name, np.inf), time.perf_counter() - t0)
    return best["radix"] < best["numpy"]


@njit(cache=True, nogil=True)
def _radix_sort_rows(bits):  # pragma: no cover - compiled
    """Radix-sort each row of ``bits`` (M, n) uint32, the float32 rows' bits, in place; False (at the first row
    holding a NaN, the rows before it sorted, the rest as they were) when a row holds a NaN."""
    m, n = bits.shape
    sign = np.uint32(0x80000000)
    ones = np.uint32(0xFFFFFFFF)
    exp_mask = np.uint32(0x7F800000)
    frac_mask = np.uint32(0x007FFFFF)
    ka = np.empty(n, np.uint32)
    kb = np.empty(n, np.uint32)
    count = np.empty(256, np.int64)
    for r in range(m):
        row = bits[r]
        for i in range(n):
            b = row[i]
            if (b & exp_mask) == exp_mask and (b & frac_mask) != 0:
                return False
            ka[i] = b ^ ones if b & sign else b ^ sign
        src, dst = ka, kb
        for shift in range(0, 32, 8):
            s = np.uint32(shift)
            count[:] = 0
            for i in range(n):
                count[(src[i] >> s) & np.uint32(255)] += 1
            if count[(src[0] >> s) & np.uint32(255)] == n:  # every key shares this byte: nothing moves
                continue
            total = 0
            for d in range(256):
                c = count[d]
                count[d] = total
                total += c
            for i in range(n):
                d = (src[i] >> s) & np.uint32(255)
                dst[count[d]] = src[i]
                count[d] += 1
            src, dst = dst, src
        for i in range(n):
            k = src[i]
            row[i] = k ^ sign if k & sign else k ^ ones
    return True


__all__ = ["radix_is_faster", "sort_rows"]
