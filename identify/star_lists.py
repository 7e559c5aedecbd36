"""Pyramid's pair ranges grouped by catalogue star, made once a search (compiled; issue 13).

Pyramid (:mod:`startrack.identify.pyramid`) joins, for each observed triple ``(i, j, k)``, the
catalogue pairs whose angle matches ``θ_ij`` with those matching ``θ_ik`` on their shared star
``I``; the reference and remaining stars look up anchor ``I``'s partners in the pairs matching
``θ_xi``. Each observation pair's range of catalogue pairs (the k-vector's ``lo:hi``) is the same
in every triple it is part of, so it is grouped by star once, on its first use, into a
:class:`list<_new_lists>` of

- the partners of each star (every pair twice, once from each end), sorted by star (a least
  significant digit first radix sort),
- each distinct star's run ``runs[r]:runs[r + 1]`` in that order,
- a bitmap of the stars present (64 a word) and the runs before each word (``rank``), so that a
  star's run is found by a population count, and two pairs' shared stars by ANDing their words.

A triple's catalogue triangles are then the shared stars' runs (:func:`triangles`), the same
``(I, J, K)`` as a scan of one range against a per-star linked list of the other, found without
touching the stars either range lacks. Lists are indexed by the observation pair ``(a, c)``,
``a < c < n_use``; :func:`new_lists` makes the room (nothing is sorted until a list is asked for).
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
#: the radix passes' counts at the end of the scratch (2 ** _MAX_DIGIT_BITS)
_COUNT_SLOTS = 2048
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
    and ``2 m + 1`` runs from ``start``); returns the pools' size and the longest list's ``2 m``."""
    n = pair_lo.shape[0]
    pos = 0
    longest = 0
    for a in range(n):
        for c in range(a + 1, n):
            m2 = 2 * (pair_hi[a, c] - pair_lo[a, c])
            start[a, c] = pos
            end[a, c] = pos + m2
            pos += m2 + 1
            longest = max(longest, m2)
    return pos, longest


def lists_for(owner: int, pair_lo, pair_hi, n_stars: int) -> tuple:
    """The star lists of the observation pairs whose catalogue ranges are ``pair_lo[a, c]:pair_hi[a, c]``
    (``n_use × n_use``, symmetric) over ``n_stars`` catalogue stars, for search ``owner``
    (:func:`new_owner`): the same arrays, lists made so far kept, while no other search of this thread
    took the pools; laid out afresh (nothing made) otherwise.

    Returns ``(partners, runs, start, end, built, bits, rank, filter_bits, filter_built, scratch)``:
    pair ``(a, c)``, ``a < c``, has ``2 m`` partners from ``start[a, c]`` to ``end[a, c]`` (``m`` its pairs)
    and ``2 m + 1`` slots of ``runs``; ``built`` whether its list is made; ``bits``, ``rank``: its row
    ``a · n_use + c`` of the stars' bitmap (uint64 words) and runs before each word (int32);
    ``filter_*``: the third sides' filters (:func:`make_filter`); ``scratch``: int32 room for the sort.
    """
    pools = _POOLS
    if pools.owner == owner and pools.arrays is not None:
        return pools.arrays
    n = pair_lo.shape[0]
    start = np.zeros((n, n), np.int64)
    end = np.zeros((n, n), np.int64)
    total, longest = _layout(pair_lo, pair_hi, start, end)
    n_words = max(1, (int(n_stars) + 63) // 64)
    old = pools.arrays or (None,) * 10
    partners = _grown(old[0], (total,), np.int32)
    runs = _grown(old[1], (total,), np.int32)
    bits = _grown(old[5], (n * n, n_words), np.uint64)
    rank = _grown(old[6], (n * n, n_words), np.int32)
    filter_bits = _grown(old[7], (n * n, n_words), np.uint64)
    scratch = _grown(old[9], (3 * longest + _COUNT_SLOTS,), np.int32)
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


@njit(cache=True, nogil=True)
def sort_by_star(prows, lo, m, keys, partners, tmp_keys, tmp_partners, count, digit_bits, n_passes):
    """The ``2 m`` ends of the catalogue pairs ``prows[lo:lo + m]`` as (star, partner) sorted by star
    into ``keys``, ``partners``: ``n_passes`` stable counting passes of ``digit_bits`` bits
    (``count``: ``2**digit_bits`` slots; ``tmp_*``: scratch of at least ``2 m``); an insertion sort when
    ``n_passes`` is 0."""
    n = 2 * m
    # the passes alternate between the output and the scratch arrays and end in the output
    if n_passes % 2 == 0:
        src_k, src_p, dst_k, dst_p = keys, partners, tmp_keys, tmp_partners
    else:
        src_k, src_p, dst_k, dst_p = tmp_keys, tmp_partners, keys, partners
    for e in range(m):
        src_k[2 * e] = prows[lo + e, 0]
        src_p[2 * e] = prows[lo + e, 1]
        src_k[2 * e + 1] = prows[lo + e, 1]
        src_p[2 * e + 1] = prows[lo + e, 0]
    if n_passes == 0:
        for e in range(1, n):
            k, p = keys[e], partners[e]
            f = e
            while f > 0 and keys[f - 1] > k:
                keys[f] = keys[f - 1]
                partners[f] = partners[f - 1]
                f -= 1
            keys[f] = k
            partners[f] = p
        return
    mask = (1 << digit_bits) - 1
    for ps in range(n_passes):
        shift = ps * digit_bits
        count[: mask + 1] = 0
        for e in range(n):
            count[(src_k[e] >> shift) & mask] += 1
        pos = 0
        for d in range(mask + 1):
            c = count[d]
            count[d] = pos
            pos += c
        for e in range(n):
            d = (src_k[e] >> shift) & mask
            dst_k[count[d]] = src_k[e]
            dst_p[count[d]] = src_p[e]
            count[d] += 1
        src_k, src_p, dst_k, dst_p = dst_k, dst_p, src_k, src_p


@njit(cache=True, nogil=True)
def _index_runs(keys, n, runs, start, bits, rank):
    """The runs of equal stars of the sorted ``keys[:n]`` (into ``runs`` from ``start``: positions in the
    pool of the list starting at ``start``, one past the last run its end), the stars' bitmap and the
    runs before each word."""
    bits[:] = _ZERO
    n_runs = 0
    for e in range(n):
        star = keys[e]
        if e == 0 or star != keys[e - 1]:
            runs[start + n_runs] = start + e
            n_runs += 1
            bits[star >> 6] |= _ONE << np.uint64(star & 63)
    runs[start + n_runs] = start + n
    before = 0
    for w in range(bits.shape[0]):
        rank[w] = before
        before += _popcount(bits[w])


#: entries up to which a list is sorted by insertion; the radix's digits of at most this many bits
_INSERTION_MAX = 32
_MAX_DIGIT_BITS = 11


@njit(cache=True, nogil=True)
def _digits(n_stars, n):
    """The radix sort of ``n`` keys below ``n_stars``: its digit bits and passes (the fewest passes of
    digits no wider than ``n`` has bits, 4 to 11); 0 passes (insertion) for up to 32 keys."""
    if n <= _INSERTION_MAX:
        return 0, 0
    bits = 1
    while (1 << bits) < n_stars:
        bits += 1
    widest = 4
    while widest < _MAX_DIGIT_BITS and (1 << widest) < n:
        widest += 1
    n_passes = (bits + widest - 1) // widest
    return (bits + n_passes - 1) // n_passes, n_passes


@njit(cache=True, nogil=True)
def make_list(a, c, prows, pair_lo, pair_hi, lists, n_stars):
    """Observation pair ``(a, c)``'s list (made on its first use: :func:`sort_by_star`, its runs and
    bitmap; ``lists``: the first seven arrays of :func:`lists_for` and its scratch); returns the pair's
    row in the bitmap and rank (``a · n_use + c``, ``a < c``)."""
    partners, runs, start, end, built, bits, rank, scratch = lists
    if a > c:
        a, c = c, a
    row = a * built.shape[0] + c
    if not built[a, c]:
        s0 = start[a, c]
        s1 = end[a, c]
        lo = pair_lo[a, c]
        m = pair_hi[a, c] - lo
        n = 2 * m
        room = (scratch.shape[0] - _COUNT_SLOTS) // 3
        keys = scratch[:room]
        digit_bits, n_passes = _digits(n_stars, n)
        sort_by_star(
            prows,
            lo,
            m,
            keys,
            partners[s0:s1],
            scratch[room : 2 * room],
            scratch[2 * room : 3 * room],
            scratch[3 * room :],
            digit_bits,
            n_passes,
        )
        _index_runs(keys, n, runs, s0, bits[row], rank[row])
        built[a, c] = True
    return row


@njit(cache=True, nogil=True, inline="always")
def _has(bits, star):
    """Whether ``star``'s bit is set in the bitmap ``bits``."""
    return (bits[star >> 6] >> np.uint64(star & 63)) & _ONE != _ZERO


@njit(cache=True, nogil=True, inline="always")
def _run_of(bits, rank, runs, start, star):
    """``(first, stop)`` of ``star``'s partners in a made list (row ``bits``, ``rank``; ``start`` its
    start in the pools); ``first == stop`` when the star is absent."""
    w = star >> 6
    bit = _ONE << np.uint64(star & 63)
    word = bits[w]
    if (word & bit) == _ZERO:
        return 0, 0
    r = start + rank[w] + _popcount(word & (bit - _ONE))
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
    return _run_of(bits[row], rank[row], runs, start[a, c], star)


@njit(cache=True, nogil=True)
def make_filter(j, k, theta_rad, eps, prows, s, K, m, q, fbits, fbuilt):
    """The stars of the catalogue pairs within ``theta_rad ± (eps + margin)`` of observation pair
    ``(j, k)`` (its bitmap row of ``fbits``, made on first use; ``s, K, m, q``: the k-vector): every star
    of a pair whose dot product passes the third side's window ``theta_rad ± eps`` is one of them.
    Where that cannot be promised (the window beyond the database's largest angle, or all of it
    within :data:`_FILTER_MIN_RAD`) every bit is set. Returns the row."""
    if j > k:
        j, k = k, j
    row = j * fbuilt.shape[0] + k
    if fbuilt[j, k]:
        return row
    fbuilt[j, k] = True
    words = fbits[row]
    words[:] = _ZERO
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


@njit(cache=True, nogil=True)
def triangles(lists, row_ij, start_ij, prows, lo_ik, hi_ik, jk_bits, cat, cjk_lo, cjk_hi, signed, tp_obs):
    """The catalogue triangles (I, J, K) of a triple: ``(I, K)`` a pair of the range ``prows[lo_ik:hi_ik]``
    (either end ``I``), ``(I, J)`` one of ``I``'s pairs in the made list of ``ij`` (row and start in
    ``lists``), ``J ≠ K`` with ``J · K`` in ``[cjk_lo, cjk_hi]`` and, when ``signed``,
    ``tp_obs · I · (J × K) >= 0``. ``jk_bits``: the third side's filter (:func:`make_filter`): a J or K
    outside it cannot pass the window, so is not looked at.

    Returns ``(count, I, J, K)``: the count stops at 2 (ambiguous); the triangle is the last found.
    """
    partners, runs, start, end, built, bits, rank, scratch = lists
    bij = bits[row_ij]
    rij = rank[row_ij]
    count = 0
    fI = -1
    fJ = -1
    fK = -1
    for p in range(lo_ik, hi_ik):
        for side in range(2):
            K_cat = prows[p, 1 - side]
            if not _has(jk_bits, K_cat):
                continue
            I_cat = prows[p, side]
            first, stop = _run_of(bij, rij, runs, start_ij, I_cat)
            for u in range(first, stop):
                J_cat = partners[u]
                if J_cat == K_cat or not _has(jk_bits, J_cat):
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


__all__ = ["lists_for", "new_owner", "make_list", "make_filter", "partners_of", "triangles", "sort_by_star"]
