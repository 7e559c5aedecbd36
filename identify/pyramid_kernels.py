"""Compiled (numba) kernels of Pyramid star identification: the search and the attitude fit.

:func:`_pyramid_core` runs steps 1-3 of :mod:`startrack.identify.pyramid` over a
chunk of star triples (unique triangle from the pair database's k-vector,
reference star, remaining stars through :func:`_unique_completion`);
:func:`_post_fit_core` runs step 4's fit-discard-refit loop with :func:`_wahba_fit`
(Wahba by SVD), and :func:`_focal_scale` and :func:`_predicted_presence` give
the post-fit checks their numbers. The Python driver, the checks' thresholds and
the result are in :mod:`startrack.identify.pyramid`.

Conventions (docs/architecture.md): unit vectors as rows, camera frame for
observations and ICRS for the catalogue; ``R`` maps ICRS to camera
(``b ≈ R r``); angles in radians.
"""

from __future__ import annotations

import numpy as np

from startrack.compiled import njit
from startrack.identify.kvector import kvector_bounds, kvector_trim, kvector_window
from startrack.identify.star_lists import (
    BLOCK_PAIRS,
    _dot,
    _triple,
    make_filter,
    make_list,
    pair_row,
    partners_of,
    triangles,
)

# stats slots filled by the compiled core
_S_TRIPLES, _S_UNIQUE, _S_AMBIGUOUS, _S_NO_REF = range(4)


@njit(cache=True, nogil=True, inline="always")
def _ang(b, i, j):
    """Angle (rad) between rows i and j of unit vectors b, accurate at small angles."""
    cx = b[i, 1] * b[j, 2] - b[i, 2] * b[j, 1]
    cy = b[i, 2] * b[j, 0] - b[i, 0] * b[j, 2]
    cz = b[i, 0] * b[j, 1] - b[i, 1] * b[j, 0]
    d = b[i, 0] * b[j, 0] + b[i, 1] * b[j, 1] + b[i, 2] * b[j, 2]
    return np.arctan2(np.sqrt(cx * cx + cy * cy + cz * cz), d)


@njit(cache=True, nogil=True)
def _unit_rows(b, out):
    """``b`` (N, 3) as unit rows into ``out``: 0, or 1 when a value is not finite, 2 for a zero row (< 1e-12).

    The norm as ``numpy.linalg.norm(b, axis=1)`` sums the squares, ``(x² + y²) + z²``, and each value is
    divided by it, as ``b / norm[:, None]``: the same floats.
    """
    n = b.shape[0]
    for i in range(n):
        for j in range(3):
            if not np.isfinite(b[i, j]):
                return 1
    for i in range(n):
        if np.sqrt((b[i, 0] * b[i, 0] + b[i, 1] * b[i, 1]) + b[i, 2] * b[i, 2]) < 1e-12:
            return 2
    for i in range(n):
        norm = np.sqrt((b[i, 0] * b[i, 0] + b[i, 1] * b[i, 1]) + b[i, 2] * b[i, 2])
        for j in range(3):
            out[i, j] = b[i, j] / norm
    return 0


@njit(cache=True, nogil=True)
def _angle_matrix(b, n):
    """Angles between the first ``n`` rows of ``b`` (n, n)."""
    A = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            a = _ang(b, i, j)
            A[i, j] = a
            A[j, i] = a
    return A


@njit(cache=True, nogil=True, inline="always")
def _cos_window(theta, eps):
    """(cos_lo, cos_hi): an angle is within theta ± eps iff cos_lo <= cos(angle) <= cos_hi."""
    hi = theta + eps
    lo = theta - eps
    cos_lo = -1.0 if hi >= np.pi else np.cos(hi)
    cos_hi = 1.0 if lo <= 0.0 else np.cos(lo)
    return cos_lo, cos_hi


@njit(cache=True, nogil=True, inline="always")
def _completes(cat, cand, anchors_cat, n_anchor, cos_lo, cos_hi, signed, best, u_best, v_best, exclude_mask):
    """True when catalogue star ``cand`` has every anchor's angle window and (``signed``) the orientation."""
    if exclude_mask[cand]:
        return False
    for t in range(1, n_anchor):
        d = _dot(cat, anchors_cat[t], cand)
        if d < cos_lo[t] or d > cos_hi[t]:
            return False
    return not (signed and best * _triple(cat, anchors_cat[u_best], anchors_cat[v_best], cand) < 0.0)


@njit(cache=True, nogil=True)
def _unique_completion(b, cat, prows, s, K, m, q, eps, anchors_obs, anchors_cat, n_anchor, x, exclude_mask, lists):
    """The unique catalogue star whose angles to the catalogue anchors match those of observation ``x``.

    Candidates are anchor 0's catalogue partners in the k-vector range of the angle (x, anchor 0):
    looked up in that observation pair's star list when it was made (``lists``,
    :mod:`startrack.identify.star_lists`),
    else by a scan of the range; the other anchors are checked by dot products,
    and the orientation (triple product) of ``x`` with the best-conditioned
    anchor pair must match when it is clear of the noise (a mirrored sky keeps
    every angle). ``n_anchor``: 3 or 4. Returns the row, -1 if none, -2 if more than one.
    """
    # best-conditioned anchor pair for the orientation check
    best = 0.0
    u_best = 0
    v_best = 1
    for u in range(n_anchor):
        for v in range(u + 1, n_anchor):
            tpv = _triple(b, anchors_obs[u], anchors_obs[v], x)
            if abs(tpv) > abs(best):
                best = tpv
                u_best = u
                v_best = v
    ou = anchors_obs[u_best]
    ov = anchors_obs[v_best]
    signed = abs(best) > eps * (_ang(b, ou, ov) + _ang(b, ou, x) + _ang(b, ov, x))
    a0 = anchors_cat[0]
    # the windows of anchors 1..3 as a tuple, not two arrays made a call (an allocation each)
    lo1, hi1 = _cos_window(_ang(b, x, anchors_obs[1]), eps)
    lo2, hi2 = _cos_window(_ang(b, x, anchors_obs[2]), eps)
    lo3, hi3 = 0.0, 0.0
    if n_anchor > 3:
        lo3, hi3 = _cos_window(_ang(b, x, anchors_obs[3]), eps)
    cos_lo = (0.0, lo1, lo2, lo3)
    cos_hi = (0.0, hi1, hi2, hi3)
    found = -1
    first, stop = partners_of(lists, x, anchors_obs[0], a0)
    if first >= 0:  # the range of (x, anchor 0) grouped by star: a0's partners
        partners = lists[0]
        for p in range(first, stop):
            cand = partners[p]
            if _completes(cat, cand, anchors_cat, n_anchor, cos_lo, cos_hi, signed, best, u_best, v_best, exclude_mask):
                if found >= 0 and found != cand:
                    return -2
                found = cand
        return found
    ax0 = _ang(b, x, anchors_obs[0])
    lo_b, hi_b = kvector_bounds(s, K, m, q, ax0 - eps, ax0 + eps)
    for p in range(lo_b, hi_b):
        pa = prows[p, 0]
        pb = prows[p, 1]
        if pa == a0:
            cand = pb
        elif pb == a0:
            cand = pa
        else:
            continue
        if _completes(cat, cand, anchors_cat, n_anchor, cos_lo, cos_hi, signed, best, u_best, v_best, exclude_mask):
            if found >= 0 and found != cand:
                return -2
            found = cand
    return found


@njit(cache=True, nogil=True)
def _pair_bounds(b, n_use, s, K, m, q, eps):
    """The angles (rad) between the first ``n_use`` observations (n_use, n_use) and each pair's
    k-vector range ``lo[a, x]:hi[a, x]`` of catalogue pairs within ``eps`` (both (n_use, n_use))."""
    A = _angle_matrix(b, n_use)
    lo = np.zeros((n_use, n_use), np.int64)
    hi = np.zeros((n_use, n_use), np.int64)
    # kvector_bounds in two loops: every pair's k-vector window first, then the trims. A search's first
    # frame after other work finds the database out of the cache; one loop would wait on each pair's reads
    # in turn, two issue them together (cold: ~160 µs a call for the paper camera's 435 pairs, ~140 so)
    for a in range(n_use):
        for x in range(a + 1, n_use):
            lo[a, x], hi[a, x] = kvector_window(s, K, m, q, A[a, x] - eps, A[a, x] + eps)
    for a in range(n_use):
        for x in range(a + 1, n_use):
            lo[a, x], hi[a, x] = kvector_trim(s, A[a, x] - eps, A[a, x] + eps, lo[a, x], hi[a, x])
            lo[x, a] = lo[a, x]
            hi[x, a] = hi[a, x]
    return A, lo, hi


@njit(cache=True, nogil=True)
def _discard_shared(rows_out, i, j, k, r):
    """Two observations claiming one catalogue star (the pyramid's ``i, j, k, r`` aside): discard both."""
    n = rows_out.shape[0]
    for x in range(n):
        cx = rows_out[x]
        if cx < 0 or x == i or x == j or x == k or x == r:
            continue
        dup = False
        for y in range(x + 1, n):
            if rows_out[y] == cx:
                rows_out[y] = -1
                dup = True
        if dup:
            rows_out[x] = -1


@njit(cache=True, nogil=True)
def _confirm_pyramid(b, cat, prows, s, K, m, q, eps, ambiguous, anchors_obs, anchors_cat, exclude, lists, rows_out):
    """Steps 2-3 for the unique triangle ``anchors_*[:3]``: the first observation that completes it
    uniquely becomes the reference star (``anchors_*[3]``); then every other observation is identified
    against the four vertices or discarded, two claiming one catalogue star both discarded
    (``rows_out``). Returns False, ``rows_out`` untouched, when no observation confirms the triangle."""
    n = b.shape[0]
    i, j, k = anchors_obs[0], anchors_obs[1], anchors_obs[2]
    for v in range(3):
        exclude[anchors_cat[v]] = True
    r = -1
    for x in range(n):
        if x == i or x == j or x == k:
            continue
        c = _unique_completion(b, cat, prows, s, K, m, q, eps, anchors_obs, anchors_cat, 3, x, exclude, lists)
        if c >= 0 and not ambiguous[c]:
            r = x
            anchors_obs[3] = x
            anchors_cat[3] = c
            break
    if r < 0:
        for v in range(3):
            exclude[anchors_cat[v]] = False
        return False
    # the pyramid stands: identify or discard every other star against all four vertices
    exclude[anchors_cat[3]] = True
    for x in range(n):
        rows_out[x] = -1
    for v in range(4):
        rows_out[anchors_obs[v]] = anchors_cat[v]
    for x in range(n):
        if x == i or x == j or x == k or x == r:
            continue
        c = _unique_completion(b, cat, prows, s, K, m, q, eps, anchors_obs, anchors_cat, 4, x, exclude, lists)
        rows_out[x] = c if (c >= 0 and not ambiguous[c]) else -1
    _discard_shared(rows_out, i, j, k, r)
    for v in range(4):
        exclude[anchors_cat[v]] = False
    return True


@njit(cache=True, nogil=True)
def _pyramid_core(
    b,
    n_use,
    cat,
    prows,
    s,
    K,
    m,
    q,
    triples,
    t_begin,
    t_end,
    eps,
    ambiguous,
    rows_out,
    stats,
    pyr,
    A,
    pair_lo,
    pair_hi,
    list_partners,
    list_runs,
    list_start,
    list_end,
    list_built,
    list_bits,
    list_rank,
    filter_bits,
    filter_built,
    list_scratch,
    max_unconfirmed,
):
    """Try triples ``t_begin <= t < t_end`` (indices < ``n_use``); on a confirmed pyramid fill ``rows_out``
    and return t + 1. The search also stops, after that triple, once ``stats`` counts ``max_unconfirmed``
    unique triangles that no reference star confirmed (nothing found: ``pyr[0] = -1``).

    Returns the index of the next triple to try; ``pyr`` receives
    ``i, j, k, r, I, J, K, R`` (``pyr[0] = -1`` when nothing was found). ``A``, ``pair_lo``,
    ``pair_hi``: the observations' angles and their pairs' catalogue ranges (:func:`_pair_bounds`);
    ``list_*``, ``filter_*``: the ranges grouped by star and the third sides' filters
    (:func:`startrack.identify.star_lists.lists_for`), made on first use.
    """
    ncat = cat.shape[0]
    exclude = np.zeros(ncat, np.bool_)
    anchors_obs = np.empty(4, np.int64)
    anchors_cat = np.empty(4, np.int64)
    lists = (list_partners, list_runs, list_start, list_end, list_built, list_bits, list_rank, list_scratch)
    candidates = np.empty(2 * BLOCK_PAIRS, np.int64)
    pyr[0] = -1
    for t in range(t_begin, t_end):
        i = triples[t, 0]
        j = triples[t, 1]
        k = triples[t, 2]
        stats[_S_TRIPLES] += 1
        if pair_lo[i, j] == pair_hi[i, j] or pair_lo[i, k] == pair_hi[i, k]:
            continue
        cjk_lo, cjk_hi = _cos_window(A[j, k], eps)
        tp_obs = _triple(b, i, j, k)
        # sign check only where the observed orientation is clear of the noise
        signed = abs(tp_obs) > eps * (A[i, j] + A[i, k] + A[j, k])
        # the (i, j) pair's list is used again by the next triples of the same gaps, (i, k)'s rarely; most
        # triples find both made, tested here: a call of the makers (array arguments) costs ~0.2 µs a triple
        lo_ij, hi_ij, row_ij = pair_row(i, j, list_built.shape[0])
        if not list_built[lo_ij, hi_ij]:
            row_ij = make_list(i, j, prows, pair_lo, pair_hi, lists)
        lo_jk, hi_jk, row_jk = pair_row(j, k, filter_built.shape[0])
        if not filter_built[lo_jk, hi_jk]:
            row_jk = make_filter(j, k, A[j, k], eps, prows, s, K, m, q, filter_bits, filter_built)
        count, fI, fJ, fK = triangles(
            lists,
            row_ij,
            list_start[i, j],
            prows,
            pair_lo[i, k],
            pair_hi[i, k],
            filter_bits,
            row_jk,
            cat,
            cjk_lo,
            cjk_hi,
            signed,
            tp_obs,
            candidates,
        )
        if count == 1 and (ambiguous[fI] or ambiguous[fJ] or ambiguous[fK]):
            count = 2  # a vertex is one of a close double: not uniquely identifiable
        if count != 1:
            if count > 1:
                stats[_S_AMBIGUOUS] += 1
            continue
        stats[_S_UNIQUE] += 1
        anchors_obs[0] = i
        anchors_obs[1] = j
        anchors_obs[2] = k
        anchors_cat[0] = fI
        anchors_cat[1] = fJ
        anchors_cat[2] = fK
        if _confirm_pyramid(
            b, cat, prows, s, K, m, q, eps, ambiguous, anchors_obs, anchors_cat, exclude, lists, rows_out
        ):
            for v in range(4):
                pyr[v] = anchors_obs[v]
                pyr[4 + v] = anchors_cat[v]
            return t + 1
        stats[_S_NO_REF] += 1
        if stats[_S_NO_REF] >= max_unconfirmed:
            return t + 1
    return t_end


@njit(cache=True, nogil=True)
def _wahba_rows(b, cat, rows, R_out):
    """Wahba by SVD (the same solution as :func:`startrack.attitude.solve_wahba_svd`, unit weights) on
    the observations ``b`` with ``rows >= 0`` against ``cat[rows]``: the rotation into ``R_out``."""
    B = np.zeros((3, 3))
    for x in range(b.shape[0]):
        c = rows[x]
        if c < 0:
            continue
        for u in range(3):
            for v in range(3):
                B[u, v] += b[x, u] * cat[c, v]
    U, _, Vt = np.linalg.svd(B)
    d = np.linalg.det(U) * np.linalg.det(Vt)
    for u in range(3):
        for v in range(3):
            R_out[u, v] = U[u, 0] * Vt[0, v] + U[u, 1] * Vt[1, v] + d * U[u, 2] * Vt[2, v]


@njit(cache=True, nogil=True)
def _wahba_fit(b, cat, rows, R_out, res_out):
    """:func:`_wahba_rows`, and the residual angles (rad) into ``res_out`` (NaN where ``rows < 0``)."""
    _wahba_rows(b, cat, rows, R_out)
    for x in range(b.shape[0]):
        c = rows[x]
        if c < 0:
            res_out[x] = np.nan
            continue
        p0 = R_out[0, 0] * cat[c, 0] + R_out[0, 1] * cat[c, 1] + R_out[0, 2] * cat[c, 2]
        p1 = R_out[1, 0] * cat[c, 0] + R_out[1, 1] * cat[c, 1] + R_out[1, 2] * cat[c, 2]
        p2 = R_out[2, 0] * cat[c, 0] + R_out[2, 1] * cat[c, 1] + R_out[2, 2] * cat[c, 2]
        cx = b[x, 1] * p2 - b[x, 2] * p1
        cy = b[x, 2] * p0 - b[x, 0] * p2
        cz = b[x, 0] * p1 - b[x, 1] * p0
        res_out[x] = np.arctan2(np.sqrt(cx * cx + cy * cy + cz * cz), b[x, 0] * p0 + b[x, 1] * p1 + b[x, 2] * p2)


@njit(cache=True, nogil=True)
def _focal_scale(b, cat, rows, R):
    """Least-squares radial scale s of observed vs predicted gnomonic coordinates (u_obs ≈ s u_pred)
    and the RMS radius of the predictions (rad); s = 1 for a camera whose focal length is right."""
    num = 0.0
    den = 0.0
    n = 0
    for x in range(b.shape[0]):
        c = rows[x]
        if c < 0:
            continue
        p0 = R[0, 0] * cat[c, 0] + R[0, 1] * cat[c, 1] + R[0, 2] * cat[c, 2]
        p1 = R[1, 0] * cat[c, 0] + R[1, 1] * cat[c, 1] + R[1, 2] * cat[c, 2]
        p2 = R[2, 0] * cat[c, 0] + R[2, 1] * cat[c, 1] + R[2, 2] * cat[c, 2]
        if p2 <= 0.0 or b[x, 2] <= 0.0:
            continue
        ux, uy = p0 / p2, p1 / p2
        num += (b[x, 0] / b[x, 2]) * ux + (b[x, 1] / b[x, 2]) * uy
        den += ux * ux + uy * uy
        n += 1
    if n == 0 or den <= 0.0:
        return 1.0, 0.0
    return num / den, np.sqrt(den / n)


@njit(cache=True, nogil=True)
def _predicted_presence(b, cat, cat_mag, rows, R, cos_tol):
    """Catalogue stars no fainter than the faintest identified one that ``R`` puts inside the
    observations' bounding box (gnomonic coordinates), and how many of them have an observation
    within the tolerance: ``(n_predicted, n_present)``."""
    n = b.shape[0]
    mag_lim = -np.inf
    for x in range(n):
        if rows[x] >= 0:
            mag_lim = max(mag_lim, cat_mag[rows[x]])
    xmin = np.inf
    xmax = -np.inf
    ymin = np.inf
    ymax = -np.inf
    for x in range(n):
        if b[x, 2] <= 0.0:
            continue
        ux = b[x, 0] / b[x, 2]
        uy = b[x, 1] / b[x, 2]
        xmin = min(xmin, ux)
        xmax = max(xmax, ux)
        ymin = min(ymin, uy)
        ymax = max(ymax, uy)
    # a direction inside the box is within the cone through its farthest corner: p2 >= |p| / sqrt(1 + r²)
    # (slackened far beyond rounding), so the stars outside that cone are passed over unprojected
    r2 = max(xmin * xmin, xmax * xmax) + max(ymin * ymin, ymax * ymax)
    p2_min = (1.0 - 1e-9) / np.sqrt(1.0 + r2)
    n_pred = 0
    n_present = 0
    for c in range(cat.shape[0]):
        if cat_mag[c] > mag_lim:
            continue
        p2 = R[2, 0] * cat[c, 0] + R[2, 1] * cat[c, 1] + R[2, 2] * cat[c, 2]
        if p2 <= 0.0 or p2 < p2_min:
            continue
        p0 = R[0, 0] * cat[c, 0] + R[0, 1] * cat[c, 1] + R[0, 2] * cat[c, 2]
        p1 = R[1, 0] * cat[c, 0] + R[1, 1] * cat[c, 1] + R[1, 2] * cat[c, 2]
        ux = p0 / p2
        uy = p1 / p2
        if ux < xmin or ux > xmax or uy < ymin or uy > ymax:
            continue
        n_pred += 1
        for x in range(n):
            if b[x, 0] * p0 + b[x, 1] * p1 + b[x, 2] * p2 >= cos_tol:
                n_present += 1
                break
    return n_pred, n_present


# post-fit outcome codes
_FIT_OK, _FIT_FEW, _FIT_PYRAMID_OUTLIER, _FIT_UNSETTLED = range(4)


@njit(cache=True, nogil=True)
def _post_fit_core(b, cat, rows, pyr_obs, tol_rad, min_identified, max_passes, R_out, res_out):
    """Fit, discard stars with residual > tol, refit (up to ``max_passes``). ``rows`` is edited in place."""
    n = b.shape[0]
    for _ in range(max_passes):
        n_id = 0
        for x in range(n):
            if rows[x] >= 0:
                n_id += 1
        if n_id < min_identified:
            return _FIT_FEW
        _wahba_fit(b, cat, rows, R_out, res_out)
        n_bad = 0
        for x in range(n):
            if rows[x] >= 0 and res_out[x] > tol_rad:
                for v in range(4):
                    if pyr_obs[v] == x:
                        return _FIT_PYRAMID_OUTLIER
                rows[x] = -1
                n_bad += 1
        if n_bad == 0:
            return _FIT_OK
    return _FIT_UNSETTLED
