"""One batch of the robust NDSIA's kernel triangles in one compiled pass (:mod:`startrack.identify.robust`).

:func:`_batch_pass` runs, for a batch of kernel triangles, what the search's numpy steps do between
the kernels they call: the n-dimensional k-vector's range search
(:func:`startrack.identify.ndkv_kernels._query_many`), the vertex orders, handedness and sides of each
triangle and the side bounds of the pre-check (:func:`startrack.identify.robust_kernels._precheck_kernel`),
the screen of every hypothesis (:func:`startrack.identify.robust_kernels._screen_kernel`), then the
verification (:func:`startrack.identify.verify_kernels._verify_kernel`) in the order of
:func:`startrack.identify.robust._verify_batch`, stopping at the first hypothesis that verifies. Each
value is computed by the operations of the numpy step it replaces, in the same order (numpy's
``arctan2``, ``sqrt`` and ``sin`` are the C library's here, as numba's are), so the hypotheses, their
counts and the answer are the same as those of :meth:`startrack.identify.robust._PreCheck.hypotheses`,
:meth:`startrack.identify.robust_verify._Verifier.screen` and ``_verify_batch``, which stay as the
reference they are tested against. Without the Python between them a batch costs ~0.2 ms less
(docs/architecture.md, "Identification"). :func:`_batch_passes` runs several batches in one call, and
:func:`_ranked_triangles` ranks the kernel triangles the batches take (their terms, numpy's stable rank and
cuts, the ranked rows), so that a frame's search is two compiled calls.
"""

from __future__ import annotations

import numpy as np

from startrack.compiled import njit
from startrack.identify.ndkv_kernels import _query_many
from startrack.identify.robust_kernels import (
    _kernel_triangle_terms,
    _precheck_kernel,
    _screen_kernel,
    _side_rad,
    angle_boxes,
)
from startrack.identify.star_lists import _triple
from startrack.identify.verify_kernels import _verify_kernel

# vertex orders of a kernel triangle (as robust._PERMS): identity, swap of the two smallest angles, of the two largest
_PERM = ((0, 1, 2), (1, 0, 2), (0, 2, 1))


@njit(cache=True, nogil=True)
def _side_bounds(s, side_tol, ff):
    """The squared-chord bounds of one observed side ``s`` (rad) in :func:`robust_kernels._precheck`'s arithmetic."""
    lo = min(max((s - side_tol) / (1 + ff), 0.0), np.pi)
    hi = min(max((s + side_tol) / (1 - ff), 0.0), np.pi) if ff < 1 else np.pi
    c = 2 * np.sin(lo / 2)
    c2_lo = c * c * (1 - 1e-7)
    if hi >= np.pi:
        return c2_lo, np.inf
    c = 2 * np.sin(hi / 2)
    return c2_lo, c * c * (1 + 1e-7)


@njit(cache=True, nogil=True)
def _batch_pass(
    triple_obs,
    a_sorted,
    eps,
    v,
    data,
    entries,
    values,
    fence,
    kvs,
    z0s,
    inv_hs,
    nb,
    max_candidates,
    db_stars,
    vec,
    side_tol,
    t_obs,
    lo_t,
    hi_t,
    chord,
    cat,
    z_order,
    z_sorted,
    ff,
    sigma,
    n_sigma,
    oa,
    min_matches,
    min_fraction,
):
    """The hypotheses of kernel triangles ``triple_obs`` (B, 3) and the first that verifies.

    ``a_sorted`` (B, 3), ``eps`` (B,): their sorted dihedral angles and tolerances (rad); ``v`` (N, 3) the
    observed unit vectors; ``data`` … ``nb``: the database's k-vector (:class:`startrack.identify.ndkv.NDKVector`);
    ``max_candidates``, ``db_stars`` (the database's triangles), ``vec`` (its catalogue's vectors),
    ``side_tol`` (rad) and ``ff``: as :class:`startrack.identify.robust._PreCheck` holds them; ``t_obs`` …
    ``min_fraction``: as :class:`startrack.identify.robust_verify._Verifier` holds them (``lo_t``, ``hi_t`` its
    ``lo``, ``hi``; ``z_order``, ``z_sorted`` the verification catalogue ``cat``'s z index).

    Returns ``(n_hyp, h, q, n_upto_q, obs3, obs, rows, R, scale)``: the batch's number of hypotheses and, when
    one verified (``h >= 0``), its index, its kernel triangle ``q``, the hypotheses of triangles up to ``q``,
    its observations (3,) and the verification's output (else ``h = -1``).
    """
    m = triple_obs.shape[0]
    los, his = angle_boxes(a_sorted, eps)
    offsets, rows_c, ang = _query_many(
        data, entries, values, fence, kvs, z0s, inv_hs, nb, los, his, True, max_candidates
    )
    use = np.empty((m, 3), np.bool_)
    obs_p = np.empty((m, 3, 3), np.int64)
    hand = np.empty((m, 3), np.bool_)
    sides = np.empty((m, 3, 3))
    c2_lo = np.empty((m, 3, 3))
    c2_hi = np.empty((m, 3, 3))
    eps_l2 = np.empty(m)
    for t in range(m):
        use[t, 0] = True
        use[t, 1] = a_sorted[t, 1] - a_sorted[t, 0] < 2 * eps[t]
        use[t, 2] = a_sorted[t, 2] - a_sorted[t, 1] < 2 * eps[t]
        eps_l2[t] = eps[t] * np.sqrt(3.0)
        for k in range(3):
            p0, p1, p2 = triple_obs[t, _PERM[k][0]], triple_obs[t, _PERM[k][1]], triple_obs[t, _PERM[k][2]]
            obs_p[t, k, 0], obs_p[t, k, 1], obs_p[t, k, 2] = p0, p1, p2
            hand[t, k] = _triple(v, p0, p1, p2) > 0  # robust_verify._right_handed's triple product
            sides[t, k, 0] = _side_rad(v, p0, p1)
            sides[t, k, 1] = _side_rad(v, p0, p2)
            sides[t, k, 2] = _side_rad(v, p1, p2)
            for j in range(3):
                c2_lo[t, k, j], c2_hi[t, k, j] = _side_bounds(sides[t, k, j], side_tol, ff)
    h_q, h_k, h_c = _precheck_kernel(
        offsets,
        rows_c,
        ang,
        a_sorted,
        eps_l2,
        max_candidates,
        db_stars,
        vec,
        use,
        hand,
        sides,
        c2_lo,
        c2_hi,
        side_tol,
        ff,
    )
    n_hyp = h_q.shape[0]
    none = np.zeros(0, np.int64)
    eye = np.eye(3)
    if n_hyp == 0:
        return 0, -1, -1, 0, none, none, none, eye, 1.0
    t3 = np.empty((n_hyp, 3, 2))
    r3 = np.empty((n_hyp, 3, 3))
    obs3 = np.empty((n_hyp, 3), np.int64)
    for h in range(n_hyp):
        r = rows_c[h_c[h]]
        for u in range(3):
            o = obs_p[h_q[h], h_k[h], u]
            obs3[h, u] = o
            t3[h, u, 0], t3[h, u, 1] = t_obs[o, 0], t_obs[o, 1]
            s = db_stars[r, u]
            r3[h, u, 0], r3[h, u, 1], r3[h, u, 2] = vec[s, 0], vec[s, 1], vec[s, 2]
    counts = _screen_kernel(t_obs, t3, r3, cat, z_order, z_sorted, ff, sigma, n_sigma, oa)
    # _verify_batch: kernel triangles in order, each one's hypotheses by descending count (stable)
    s = 0
    while s < n_hyp:
        e = s + 1
        while e < n_hyp and h_q[e] == h_q[s]:
            e += 1
        order = np.argsort(-counts[s:e], kind="mergesort")
        for u in range(e - s):
            h = s + order[u]
            if counts[h] < min_matches:
                break
            ok, obs, rows, R, scale = _verify_kernel(
                t_obs, lo_t, hi_t, chord, t3[h], r3[h], cat, sigma, n_sigma, oa, ff, min_matches, min_fraction
            )
            if ok:
                return n_hyp, h, h_q[h], e, obs3[h].copy(), obs, rows, R, scale
        s = e
    return n_hyp, -1, -1, 0, none, none, none, eye, 1.0


@njit(cache=True, nogil=True)
def _batch_passes(
    triple_obs,
    a_sorted,
    eps,
    starts,
    stops,
    first,
    max_triangles,
    v,
    data,
    entries,
    values,
    fence,
    kvs,
    z0s,
    inv_hs,
    nb,
    max_candidates,
    db_stars,
    vec,
    side_tol,
    t_obs,
    lo_t,
    hi_t,
    chord,
    cat,
    z_order,
    z_sorted,
    ff,
    sigma,
    n_sigma,
    oa,
    min_matches,
    min_fraction,
):
    """:func:`_batch_pass` over the batches ``first``, ``first + 1``, ... of the ranked kernel triangles (batch b:
    rows ``starts[b]:stops[b]`` of ``triple_obs``, ``a_sorted``, ``eps``), stopping at the first that verifies or
    once a batch takes the triangles of this call beyond ``max_triangles`` (the first batch is always searched).

    One call instead of one a batch (each call of ~30 arguments costs 40-90 µs of a frame's Python and
    argument passing: docs/architecture.md). The other arguments are :func:`_batch_pass`'s.
    Returns ``(b, n_hyp_before, n_hyp, h, q, n_upto_q, obs3, obs, rows, R, scale)``: the batch searched last
    (the one that verified when ``h >= 0``), the hypotheses of the batches before it in this call, and its
    :func:`_batch_pass` result.
    """
    b = first
    n_before = 0
    used = 0
    while True:
        s, e = starts[b], stops[b]
        n_hyp, h, q, n_upto_q, obs3, obs, rows, R, scale = _batch_pass(
            triple_obs[s:e],
            a_sorted[s:e],
            eps[s:e],
            v,
            data,
            entries,
            values,
            fence,
            kvs,
            z0s,
            inv_hs,
            nb,
            max_candidates,
            db_stars,
            vec,
            side_tol,
            t_obs,
            lo_t,
            hi_t,
            chord,
            cat,
            z_order,
            z_sorted,
            ff,
            sigma,
            n_sigma,
            oa,
            min_matches,
            min_fraction,
        )
        used += e - s
        if h >= 0 or b + 1 >= starts.shape[0] or used + stops[b + 1] - starts[b + 1] > max_triangles:
            return b, n_before, n_hyp, h, q, n_upto_q, obs3, obs, rows, R, scale
        n_before += n_hyp
        b += 1


@njit(cache=True, nogil=True)
def _ranked_triangles(v, triples, n_sigma_sig, ff, oa, floor, kvs, z0s, inv_hs, nb, max_window, max_triangles):
    """:func:`startrack.identify.robust._kernel_triangles` in one call: every triple's terms
    (:func:`startrack.identify.robust_kernels._kernel_triangle_terms`), then the rank numpy gave them (the
    smallest window first, a stable sort; windows above ``max_window`` dropped, at most ``max_triangles``
    kept, all when negative) and the ranked triangles' rows, which the batches take.

    ``triples`` (M, 3) integer observation indices; the other arguments as ``_kernel_triangle_terms``'s.
    Returns ``(rank, tri (M, 3) int32, a (M, 3), eps (M,), tri[rank] int64, a[rank], eps[rank])``.
    """
    m = triples.shape[0]
    a_all, tri, eps_all, window = np.empty((m, 3)), np.empty((m, 3), np.int64), np.empty(m), np.empty(m, np.int64)
    _kernel_triangle_terms(
        v, triples.astype(np.int64), n_sigma_sig, ff, oa, floor, kvs, z0s, inv_hs, nb, a_all, tri, eps_all, window
    )
    order = np.argsort(window, kind="mergesort")  # stable, as numpy's kind="stable" for integers
    k = 0
    while k < m and window[order[k]] <= max_window:  # ascending: the windows kept are a prefix
        k += 1
    if max_triangles >= 0:
        k = min(k, max_triangles)
    rank = order[:k].copy()
    t_r, a_r, e_r = np.empty((k, 3), np.int64), np.empty((k, 3)), np.empty(k)
    for i in range(k):
        r = rank[i]
        for j in range(3):
            t_r[i, j] = tri[r, j]
            a_r[i, j] = a_all[r, j]
        e_r[i] = eps_all[r]
    return rank, tri.astype(np.int32), a_all, eps_all, t_r, a_r, e_r


__all__ = ["_batch_pass", "_batch_passes", "_ranked_triangles"]
