"""Pyramid's pair ranges grouped by catalogue star, made once a search (compiled; issue 13).

Pyramid (:mod:`startrack.identify.pyramid`) joins, for each observed triple ``(i, j, k)``, the
catalogue pairs whose angle matches ``θ_ij`` with those matching ``θ_ik`` on their shared star
``I`` and checks the third side ``JK``; the reference and remaining stars look up anchor ``I``'s
partners among the pairs matching ``θ_xi``. An observation pair's range of catalogue pairs (the
k-vector's ``lo:hi``) is the same in every triple it is part of, so it is grouped by star once, on
its first use (:func:`make_list`, a counting sort), into

- the partners of each star (every pair twice, once from each end), star after star,
- each present star's run ``runs[r]:runs[r + 1]`` of them,
- a bitmap of the stars present (64 a word) and the runs before each word (``rank``), so that a
  star's run is found by a population count.

A triple then scans the ``(i, k)`` range against the ``(i, j)`` list (the ``(i, j)`` pair is the one
the next triples of the pattern-shifting order use again), screening its pairs a block at a time
without branches: ``I`` must be in the list and ``K`` in the third side's filter (:func:`make_filter`:
the stars of the pairs within the ``JK`` window widened by far more than any rounding, so that no star
of a pair passing the window is left out). The triangles found are exactly those of the plain scan
(the same ``(I, J, K)`` checked by the same dot and triple products), in another order; the count
stops at two either way (tests/test_pyramid_lists.py checks them against a numpy brute force).

Lists are indexed by the observation pair ``(a, c)``, ``a < c < n_use``; :func:`lists_for` lays them
out in pools that a thread reuses from search to search (fresh memory costs a page fault every 4 KiB).
"""

from __future__ import annotations

import itertools
import threading

import numpy as np

from startrack.compiled import njit
from startrack.identify.kvector import kvector_bounds

_M1 = np.uint64(0x5555555555555555)
_M2 = np.uint64(0x3333333333333333)
_M4 = np.uint64(0x0F0F0F0F0F0F0F0F)
_H01 = np.uint64(0x0101010101010101)
_ONE = np.uint64(1)
_ZERO = np.uint64(0)
_ALL = np.uint64(0xFFFFFFFFFFFFFFFF)
#: the third side's filter widens its window by this (rad): far beyond the rounding of a dot product
#: and of the database's angles above :data:`_FILTER_MIN_RAD`
_FILTER_MARGIN_RAD = 1e-7
#: below this angle (rad) the filter's window starts at 0 (a dot product's rounding is larger there)
_FILTER_MIN_RAD = 1e-5


@njit(cache=True, nogil=True, inline="always")
def _dot(c, a, b):
    """c[a] · c[b]."""
    return c[a, 0] * c[b, 0] + c[a, 1] * c[b, 1] + c[a, 2] * c[b, 2]


@njit(cache=True, nogil=True, inline="always")
def _triple(v, a, b, c):
    """v[a] · (v[b] × v[c])."""
    return (
        v[a, 0] * (v[b, 1] * v[c, 2] - v[b, 2] * v[c, 1])
        + v[a, 1] * (v[b, 2] * v[c, 0] - v[b, 0] * v[c, 2])
        + v[a, 2] * (v[b, 0] * v[c, 1] - v[b, 1] * v[c, 0])
    )


class _Pools(threading.local):
    """This thread's pools of star lists, reused from search to search (fresh memory costs a page fault
    every 4 KiB, more than the sorting): the arrays of the search that laid them out last."""

    owner = None
    arrays = None


_POOLS = _Pools()
_OWNERS = itertools.count()


def new_owner() -> int:
    """A token for :func:`lists_for` (one per search)."""
    return next(_OWNERS)


def _grown(a, shape, dtype):
    """``a`` when it holds ``shape`` (1-D: at least that many), else a new array (room to grow)."""
    if a is not None and (a.shape[1:] == shape[1:] if len(shape) > 1 else True) and a.shape[0] >= shape[0]:
        return a
    return np.empty((max(shape[0], int(shape[0] * 1.25)),) + tuple(shape[1:]), dtype)


@njit(cache=True, nogil=True)
def _layout(pair_lo, pair_hi, start, end):
    """Each observation pair's place in the pools (``start``, ``end`` filled for ``a < c``: ``2 m`` partners
    and ``2 m + 1`` runs from ``start``); returns the pools' size."""
    n = pair_lo.shape[0]
    pos = 0
    for a in range(n):
        for c in range(a + 1, n):
            m2 = 2 * (pair_hi[a, c] - pair_lo[a, c])
            start[a, c] = pos
            end[a, c] = pos + m2
            pos += m2 + 1
    return pos


def lists_for(owner: int, pair_lo, pair_hi, n_stars: int) -> tuple:
    """The star lists of the observation pairs whose catalogue ranges are ``pair_lo[a, c]:pair_hi[a, c]``
    (``n_use × n_use``, symmetric) over ``n_stars`` catalogue stars, for search ``owner``
    (:func:`new_owner`): the same arrays, lists made so far kept, while no other search of this thread
    took the pools; laid out afresh (nothing made) otherwise.

    Returns ``(partners, runs, start, end, built, bits, rank, filter_bits, filter_built, scratch)``:
    pair ``(a, c)``, ``a < c``, has ``2 m`` partners from ``start[a, c]`` to ``end[a, c]`` (``m`` its pairs)
    and ``2 m + 1`` slots of ``runs``; ``built`` whether its list is made; ``bits``, ``rank``: its row
    ``a · n_use + c`` of the stars' bitmap (uint64 words) and runs before each word (int32);
    ``filter_*``: the third sides' filters (:func:`make_filter`); ``scratch``: a zero counter (int32) a
    catalogue star, for :func:`make_list`.
    """
    pools = _POOLS
    if pools.owner == owner and pools.arrays is not None:
        return pools.arrays
    n = pair_lo.shape[0]
    start = np.zeros((n, n), np.int64)
    end = np.zeros((n, n), np.int64)
    total = _layout(pair_lo, pair_hi, start, end)
    n_words = max(1, (int(n_stars) + 63) // 64)
    old = pools.arrays or (None,) * 10
    partners = _grown(old[0], (total,), np.int32)
    runs = _grown(old[1], (total,), np.int32)
    bits = _grown(old[5], (n * n, n_words), np.uint64)
    rank = _grown(old[6], (n * n, n_words), np.int32)
    filter_bits = _grown(old[7], (n * n, n_words), np.uint64)
    scratch = old[9] if old[9] is not None and old[9].shape[0] >= n_stars else np.zeros(int(n_stars), np.int32)
    built = np.zeros((n, n), np.bool_)
    arrays = (partners, runs, start, end, built, bits, rank, filter_bits, np.zeros((n, n), np.bool_), scratch)
    pools.owner, pools.arrays = owner, arrays
    return arrays


@njit(cache=True, nogil=True, inline="always")
def _popcount(x):
    """Set bits of a uint64 (SWAR)."""
    x = x - ((x >> _ONE) & _M1)
    x = (x & _M2) + ((x >> np.uint64(2)) & _M2)
    x = (x + (x >> np.uint64(4))) & _M4
    return np.int64((x * _H01) >> np.uint64(56))


@njit(cache=True, nogil=True, inline="always")
def pair_row(a, c, n_use):
    """``(lo, hi, row)`` of observation pair ``(a, c)``: ``lo < hi`` its observations, ``row = lo · n_use + hi``
    its row of the lists' and filters' bitmaps (``built[lo, hi]`` says whether it is made)."""
    lo, hi = min(a, c), max(a, c)
    return lo, hi, lo * n_use + hi


@njit(cache=True, nogil=True, inline="always")
def _claim(a, c, built, bits):
    """``(a, c, row, new)`` of observation pair ``(a, c)`` (``a < c`` from here on, :func:`pair_row`):
    ``new`` when its entry was not made yet, then marked made, its bitmap row cleared."""
    a, c, row = pair_row(a, c, built.shape[0])
    if built[a, c]:
        return a, c, row, False
    built[a, c] = True
    bits[row][:] = _ZERO
    return a, c, row, True


@njit(cache=True, nogil=True)
def make_list(a, c, prows, pair_lo, pair_hi, lists):
    """Observation pair ``(a, c)``'s list, made on its first use (``lists``: the first seven arrays of
    :func:`lists_for` and its scratch); returns the pair's row in the bitmap and rank (``a · n_use + c``,
    ``a < c``).

    A counting sort by star: each star's ends counted and its bit set; the bitmap walked in star
    order gives each star's run (and the runs before each word); the partners placed in their runs.
    ``scratch`` (one counter a catalogue star) is all zero before and after."""
    partners, runs, start, end, built, bits, rank, count = lists
    a, c, row, new = _claim(a, c, built, bits)
    if not new:
        return row
    s0 = start[a, c]
    lo = pair_lo[a, c]
    hi = pair_hi[a, c]
    words = bits[row]
    for p in range(lo, hi):
        x = prows[p, 0]
        y = prows[p, 1]
        count[x] += 1
        count[y] += 1
        words[x >> 6] |= _ONE << np.uint64(x & 63)
        words[y >> 6] |= _ONE << np.uint64(y & 63)
    n_runs = 0
    pos = s0
    ranks = rank[row]
    for w in range(words.shape[0]):
        ranks[w] = n_runs
        word = words[w]
        while word != _ZERO:
            low = word & (~word + _ONE)
            star = w * 64 + _popcount(low - _ONE)
            runs[s0 + n_runs] = pos
            n_runs += 1
            ends = count[star]
            count[star] = pos  # from here on, where its next partner goes
            pos += ends
            word &= word - _ONE
    runs[s0 + n_runs] = pos
    for p in range(lo, hi):
        x = prows[p, 0]
        y = prows[p, 1]
        partners[count[x]] = y
        count[x] += 1
        partners[count[y]] = x
        count[y] += 1
    for p in range(lo, hi):
        count[prows[p, 0]] = 0
        count[prows[p, 1]] = 0
    return row


# The bitmaps are read as ``bits[row, word]``, not through a row view: a view counts a reference (an atomic
# add and its release), and these run for every triple.
@njit(cache=True, nogil=True, inline="always")
def _has(bits, row, star):
    """Whether ``star``'s bit is set in row ``row`` of the bitmaps ``bits``."""
    return (bits[row, star >> 6] >> np.uint64(star & 63)) & _ONE != _ZERO


@njit(cache=True, nogil=True, inline="always")
def _run_of(bits, rank, row, runs, start, star):
    """``(first, stop)`` of ``star``'s partners in a made list (row ``row`` of ``bits`` and ``rank``;
    ``start`` its start in the pools); ``first == stop`` when the star is absent."""
    w = star >> 6
    bit = _ONE << np.uint64(star & 63)
    word = bits[row, w]
    if (word & bit) == _ZERO:
        return 0, 0
    r = start + rank[row, w] + _popcount(word & (bit - _ONE))
    return runs[r], runs[r + 1]


@njit(cache=True, nogil=True)
def partners_of(lists, a, c, star):
    """``(first, stop)`` in ``lists``' partners of ``star``'s partners in observation pair ``(a, c)``'s
    list, or ``(-1, -1)`` when that list was not made."""
    partners, runs, start, end, built, bits, rank, scratch = lists
    if a > c:
        a, c = c, a
    if c >= built.shape[0] or not built[a, c]:
        return -1, -1
    row = a * built.shape[0] + c
    return _run_of(bits, rank, row, runs, start[a, c], star)


@njit(cache=True, nogil=True)
def make_filter(j, k, theta_rad, eps, prows, s, K, m, q, fbits, fbuilt):
    """The stars of the catalogue pairs within ``theta_rad ± (eps + margin)`` of observation pair
    ``(j, k)`` (its bitmap row of ``fbits``, made on first use; ``s, K, m, q``: the k-vector): every star
    of a pair whose dot product passes the third side's window ``theta_rad ± eps`` is one of them.
    Where that cannot be promised (the window beyond the database's largest angle, or all of it
    within :data:`_FILTER_MIN_RAD`) every bit is set. Returns the row."""
    j, k, row, new = _claim(j, k, fbuilt, fbits)
    if not new:
        return row
    words = fbits[row]
    hi = theta_rad + eps + _FILTER_MARGIN_RAD
    if s.shape[0] == 0 or hi > s[s.shape[0] - 1] - _FILTER_MARGIN_RAD or theta_rad + eps < _FILTER_MIN_RAD:
        words[:] = _ALL
        return row
    lo = theta_rad - eps - _FILTER_MARGIN_RAD
    if lo < _FILTER_MIN_RAD:
        lo = -1.0
    a, b = kvector_bounds(s, K, m, q, lo, hi)
    for p in range(a, b):
        for side in range(2):
            star = prows[p, side]
            words[star >> 6] |= _ONE << np.uint64(star & 63)
    return row


#: pairs of a range screened at a time by :func:`triangles` (its candidate buffer holds twice as many)
BLOCK_PAIRS = 64


@njit(cache=True, nogil=True, inline="always")
def triangles(lists, row_ij, start_ij, prows, lo_ik, hi_ik, fbits, row_jk, cat, cjk_lo, cjk_hi, signed, tp_obs, buf):
    """The catalogue triangles (I, J, K) of a triple: ``(I, K)`` a pair of the range ``prows[lo_ik:hi_ik]``
    (either end ``I``), ``(I, J)`` one of ``I``'s pairs in the made list of ``ij`` (row and start in
    ``lists``), ``J ≠ K`` with ``J · K`` in ``[cjk_lo, cjk_hi]`` and, when ``signed``,
    ``tp_obs · I · (J × K) >= 0``. Row ``row_jk`` of ``fbits``: the third side's filter (:func:`make_filter`): a
    J or K outside it cannot pass the window, so is not looked at.

    The range is screened :data:`BLOCK_PAIRS` pairs at a time without branches (the ends whose ``I`` is
    in the list and ``K`` in the filter, into ``buf``: room for ``2 · BLOCK_PAIRS``), then the ends
    kept are joined. Returns ``(count, I, J, K)``: the count stops at 2 (ambiguous); the triangle is
    the last found. Inlined into :func:`startrack.identify.pyramid_kernels._pyramid_core`, which calls it a
    triple: a call's array arguments count a reference each, ~10 % of a failing search's time.
    """
    partners, runs, start, end, built, bits, rank, scratch = lists
    count = 0
    fI = -1
    fJ = -1
    fK = -1
    for p0 in range(lo_ik, hi_ik, BLOCK_PAIRS):
        n_kept = 0
        for p in range(p0, min(hi_ik, p0 + BLOCK_PAIRS)):
            a = prows[p, 0]
            c = prows[p, 1]
            ba, bc = np.uint64(a & 63), np.uint64(c & 63)
            buf[n_kept] = 2 * p  # I = a, K = c
            n_kept += np.int64((bits[row_ij, a >> 6] >> ba) & (fbits[row_jk, c >> 6] >> bc) & _ONE)
            buf[n_kept] = 2 * p + 1  # I = c, K = a
            n_kept += np.int64((bits[row_ij, c >> 6] >> bc) & (fbits[row_jk, a >> 6] >> ba) & _ONE)
        for e in range(n_kept):
            p = buf[e] >> 1
            side = buf[e] & 1
            I_cat = prows[p, side]
            K_cat = prows[p, 1 - side]
            first, stop = _run_of(bits, rank, row_ij, runs, start_ij, I_cat)
            for u in range(first, stop):
                J_cat = partners[u]
                if J_cat == K_cat or not _has(fbits, row_jk, J_cat):
                    continue
                d = _dot(cat, J_cat, K_cat)
                if d < cjk_lo or d > cjk_hi:
                    continue
                if signed and tp_obs * _triple(cat, I_cat, J_cat, K_cat) < 0.0:
                    continue  # mirror image
                count += 1
                fI = I_cat
                fJ = J_cat
                fK = K_cat
                if count > 1:
                    return count, fI, fJ, fK
    return count, fI, fJ, fK


__all__ = ["lists_for", "new_owner", "make_list", "make_filter", "pair_row", "partners_of", "triangles", "BLOCK_PAIRS"]
