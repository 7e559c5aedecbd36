"""Compiled (numba) search kernels of NDSIA, the Non-Dimensional Star-ID Algorithm.

:func:`_unique_triangle` is the unique-star-triangle test of one camera triangle
(the n-dimensional k-vector box of its sorted dihedral angles, Eq. 1, and the
vertex correspondence by permutation and handedness); :func:`_lookup_one` and
:func:`_lookup` memoise it in a per-frame table; :func:`_consistent_stars`,
:func:`_reference_pair` and :func:`_search` run the paper's steps 2.2.1-2.2.4
over the kernel triples; :func:`_unique_many` tests a batch of independent
triangles. The Python side (input checks, tolerances, the memo's set-up, the
fit and the result) is in :mod:`startrack.identify.ndsia`.

Conventions (docs/architecture.md): unit vectors as rows, camera frame for
observations and ICRS for the catalogue; angles and tolerances in radians. The
database arguments ``orders`` and ``sdata`` are the k-vector's ``entries`` and
``values`` arrays (:class:`startrack.identify.ndkv.NDKVector`), passed on to
:func:`startrack.identify.ndkv_kernels._unique_row3`.
"""

from __future__ import annotations

import numpy as np

from startrack.compiled import njit
from startrack.identify.ndkv_kernels import _unique_row3
from startrack.identify.triangle_kernels import cosines_and_det, order3

# the six vertex permutations: obs vertex v -> database slot _PERMS[p, v]; and their parities
_PERMS = np.array([[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]], dtype=np.int64)
_PERM_SIGN = np.array([1, -1, -1, 1, 1, -1], dtype=np.int64)
_NOT_DONE = -2


@njit(cache=True, nogil=True, inline="always")
def _unique_triangle(v, a, b, c, f0, f1, f2, dbt, out):
    """Unique-triangle test of observed stars (a, b, c); writes their catalogue rows to ``out``.

    ``f0, f1, f2`` are the tolerances of the angles at a, b and c. Returns True when the box (each
    sorted angle ± its tolerance) holds exactly one database triangle, that triangle meets
    Eq. 1 (with per-angle tolerances: the sum of (difference / tolerance)² below 1), the camera
    triangle's handedness is above noise (``|det| > det_min × longest chord``), and exactly one
    vertex correspondence meets the same condition with the same handedness. No array is made or
    viewed here (each counts a reference: see :func:`startrack.identify.ndkv_kernels._unique_row3`).
    ``dbt``: the handedness margin ``det_min`` and the database arrays (see :func:`_database`).
    """
    det_min, data, orders, sdata, fence, kvs, z0s, inv_hs, nb, db_stars, cat_v = dbt
    cbc, cac, cab, det = cosines_and_det(v, a, b, c)
    ax, ay, az = v[a, 0], v[a, 1], v[a, 2]
    bx, by, bz = v[b, 0], v[b, 1], v[b, 2]
    cx, cy, cz = v[c, 0], v[c, 1], v[c, 2]
    # handedness noise: δdet ≈ (direction noise) × longest chord
    chord = (ax - bx) ** 2 + (ay - by) ** 2 + (az - bz) ** 2
    d2 = (ax - cx) ** 2 + (ay - cy) ** 2 + (az - cz) ** 2
    if d2 > chord:
        chord = d2
    d2 = (bx - cx) ** 2 + (by - cy) ** 2 + (bz - cz) ** 2
    if d2 > chord:
        chord = d2
    if abs(det) <= det_min * np.sqrt(chord):
        return False
    sd = abs(det)
    g0 = np.arctan2(sd, cbc - cab * cac)
    g1 = np.arctan2(sd, cac - cab * cbc)
    g2 = np.arctan2(sd, cab - cac * cbc)
    # the angles' order as np.argsort gives it for three (an insertion sort: ties keep their order)
    i0, i1, i2, s0, s1, s2 = order3(g0, g1, g2)
    eps3 = (f0, f1, f2)
    e0, e1, e2 = eps3[i0], eps3[i1], eps3[i2]
    # the scan stops at a second triangle in the box: not unique (a small triangle's box holds thousands)
    n_in, row = _unique_row3(
        data, orders, sdata, fence, kvs, z0s, inv_hs, nb, s0 - e0, s1 - e1, s2 - e2, s0 + e0, s1 + e1, s2 + e2
    )
    if n_in != 1:
        return False
    l2 = ((s0 - data[row, 0]) / e0) ** 2
    l2 += ((s1 - data[row, 1]) / e1) ** 2
    l2 += ((s2 - data[row, 2]) / e2) ** 2
    if not l2 < 1.0:
        return False
    q0, q1, q2 = db_stars[row, 0], db_stars[row, 1], db_stars[row, 2]
    r0x, r0y, r0z = cat_v[q0, 0], cat_v[q0, 1], cat_v[q0, 2]
    r1x, r1y, r1z = cat_v[q1, 0], cat_v[q1, 1], cat_v[q1, 2]
    r2x, r2y, r2z = cat_v[q2, 0], cat_v[q2, 1], cat_v[q2, 2]
    det_db = r0x * (r1y * r2z - r1z * r2y) - r0y * (r1x * r2z - r1z * r2x) + r0z * (r1x * r2y - r1y * r2x)
    n_valid = 0
    for p in range(6):
        p0, p1, p2 = _PERMS[p, 0], _PERMS[p, 1], _PERMS[p, 2]
        cost = ((g0 - data[row, p0]) / f0) ** 2
        cost += ((g1 - data[row, p1]) / f1) ** 2
        cost += ((g2 - data[row, p2]) / f2) ** 2
        same = (det > 0) == (det_db * _PERM_SIGN[p] > 0)
        if cost < 1.0 and same:
            n_valid += 1
            out[0], out[1], out[2] = db_stars[row, p0], db_stars[row, p1], db_stars[row, p2]
    return n_valid == 1


@njit(cache=True, nogil=True, inline="always")
def _database(margin, data, orders, sdata, fence, kvs, z0s, inv_hs, nb, db_stars, cat_v):
    """The arguments every look-up passes on, as one tuple: the handedness margin, the k-vector's
    ``data``, ``entries`` (``orders``), ``values`` (``sdata``), ``fence``, ``kvs``, ``z0``, ``inv_h`` and bin
    count (``nb``), the database's stars and the catalogue's vectors."""
    return margin, data, orders, sdata, fence, kvs, z0s, inv_hs, nb, db_stars, cat_v


@njit(cache=True, nogil=True, inline="always")
def _lookup_one(table, eps_table, v, t0, t1, t2, dbt, stats, out, tmp):
    """Unique-triangle look-up of observed triple (t0, t1, t2), memoised in ``table``.

    Writes the catalogue rows of t0, t1, t2 to ``out`` (-1 when not unique) and returns
    whether the triple is unique. ``tmp``: (3,) int64 scratch, made once by the caller.
    """
    n = v.shape[0]
    # sort the three indices, remembering where each went
    x0, x1, x2 = t0, t1, t2
    i0, i1, i2 = 0, 1, 2
    if x0 > x1:
        x0, x1, i0, i1 = x1, x0, i1, i0
    if x1 > x2:
        x1, x2, i1, i2 = x2, x1, i2, i1
    if x0 > x1:
        x0, x1, i0, i1 = x1, x0, i1, i0
    key = (x0 * n + x1) * n + x2
    if table[key, 0] == _NOT_DONE:
        stats[0] += 1
        e = key if eps_table.shape[0] > 1 else 0
        if _unique_triangle(v, x0, x1, x2, eps_table[e, 0], eps_table[e, 1], eps_table[e, 2], dbt, tmp):
            stats[1] += 1
            table[key, 0], table[key, 1], table[key, 2] = tmp[0], tmp[1], tmp[2]
        else:
            table[key, 0], table[key, 1], table[key, 2] = -1, -1, -1
    out[i0] = table[key, 0]
    out[i1] = table[key, 1]
    out[i2] = table[key, 2]
    return out[0] >= 0


@njit(cache=True, nogil=True)
def _lookup_call(table, eps_table, v, t0, t1, t2, dbt, stats, out, tmp):
    """:func:`_lookup_one` as a call, for the look-ups outside the kernel loop (mostly the memo's answers): the
    look-up's code inlined at each of them took four times as long to compile."""
    return _lookup_one(table, eps_table, v, t0, t1, t2, dbt, stats, out, tmp)


@njit(cache=True, nogil=True)
def _lookup(
    table, eps_table, v, triples, margin, data, orders, sdata, fence, kvs, z0s, inv_hs, nb, db_stars, cat_v, stats
):
    """Catalogue rows (M, 3) of the vertices of each observed triple (-1 if not unique)."""
    dbt = _database(margin, data, orders, sdata, fence, kvs, z0s, inv_hs, nb, db_stars, cat_v)
    m = triples.shape[0]
    out = np.full((m, 3), -1, np.int64)
    scr = np.empty(3, np.int64)  # _lookup_one's scratch
    for q in range(m):
        _lookup_call(table, eps_table, v, triples[q, 0], triples[q, 1], triples[q, 2], dbt, stats, out[q], scr)
    return out


@njit(cache=True, nogil=True)
def _consistent_stars(table, eps_table, v, i, j, k, ijk, dbt, stats, c, cand_obs, cand_cat, scr):
    """Stars s with {s,i,j}, {s,i,k}, {s,j,k} unique and consistent with the catalogue rows ``ijk`` of i, j, k
    (2.2.2 and 2.2.4): written to ``cand_obs``, their catalogue rows to ``cand_cat``; returns how many."""
    n = v.shape[0]
    I_cat, J_cat, K_cat = ijk[0], ijk[1], ijk[2]
    n_cand = 0
    for s in range(n):
        if s == i or s == j or s == k:
            continue
        if not _lookup_call(table, eps_table, v, s, i, j, dbt, stats, c, scr):
            continue
        S_cat = c[0]
        if c[1] != I_cat or c[2] != J_cat or S_cat == K_cat:
            continue
        if not _lookup_call(table, eps_table, v, s, i, k, dbt, stats, c, scr):
            continue
        if c[0] != S_cat or c[1] != I_cat or c[2] != K_cat:
            continue
        if not _lookup_call(table, eps_table, v, s, j, k, dbt, stats, c, scr):
            continue
        if c[0] != S_cat or c[1] != J_cat or c[2] != K_cat:
            continue
        cand_obs[n_cand] = s
        cand_cat[n_cand] = S_cat
        n_cand += 1
    return n_cand


@njit(cache=True, nogil=True)
def _reference_pair(table, eps_table, v, i, j, k, ijk, n_cand, dbt, stats, c, cand_obs, cand_cat, scr):
    """First reference star r (2.2.2), then a second one r2 (2.2.3) among the ``n_cand`` candidates.

    Returns the candidate indices ``(a, b)`` of r and r2, or ``(-1, -1)`` when no pair makes
    ``{i,r,r2}``, ``{j,r,r2}``, ``{k,r,r2}`` unique and consistent.
    """
    I_cat, J_cat, K_cat = ijk[0], ijk[1], ijk[2]
    for a in range(n_cand):
        r, R_cat = cand_obs[a], cand_cat[a]
        for b in range(n_cand):
            if b == a or cand_cat[b] == R_cat:
                continue
            r2, S2_cat = cand_obs[b], cand_cat[b]
            ok = True
            for base, B_cat in ((i, I_cat), (j, J_cat), (k, K_cat)):
                if not _lookup_call(table, eps_table, v, base, r, r2, dbt, stats, c, scr):
                    ok = False
                    break
                if c[0] != B_cat or c[1] != R_cat or c[2] != S2_cat:
                    ok = False
                    break
            if ok:
                return a, b
    return -1, -1


@njit(cache=True, nogil=True)
def _search(
    kernel,
    table,
    eps_table,
    v,
    margin,
    data,
    orders,
    sdata,
    fence,
    kvs,
    z0s,
    inv_hs,
    nb,
    db_stars,
    cat_v,
    stats,
    cand_obs,
    cand_cat,
):
    """Sections 2.2.1-2.2.4 over the kernel triples.

    Returns ``(n_cand, core (5,), ijk_rows (3,), n_kernel_done, n_unique_ijk)``; ``n_cand < 0``
    when nothing was confirmed. On success ``cand_obs[:n_cand], cand_cat[:n_cand]`` are the stars that passed
    the three-triangle test with i, j, k (2.2.4), ``core`` holds i, j, k, r, r2.
    """
    dbt = _database(margin, data, orders, sdata, fence, kvs, z0s, inv_hs, nb, db_stars, cat_v)
    core = np.full(5, -1, np.int64)
    c = np.empty(3, np.int64)
    ijk = np.empty(3, np.int64)
    scr = np.empty(3, np.int64)  # _lookup_one's scratch
    n_unique_ijk = 0
    for t in range(kernel.shape[0]):
        i, j, k = kernel[t, 0], kernel[t, 1], kernel[t, 2]
        if not _lookup_one(table, eps_table, v, i, j, k, dbt, stats, ijk, scr):
            continue
        n_unique_ijk += 1
        n_cand = _consistent_stars(table, eps_table, v, i, j, k, ijk, dbt, stats, c, cand_obs, cand_cat, scr)
        a, b = _reference_pair(table, eps_table, v, i, j, k, ijk, n_cand, dbt, stats, c, cand_obs, cand_cat, scr)
        if a >= 0:
            core[0], core[1], core[2], core[3], core[4] = i, j, k, cand_obs[a], cand_obs[b]
            return n_cand, core, ijk, t + 1, n_unique_ijk
    return -1, core, ijk, kernel.shape[0], n_unique_ijk


@njit(cache=True, nogil=True)
def _unique_many(b, eps, margin, data, orders, sdata, fence, kvs, z0s, inv_hs, nb, db_stars, cat_v):
    dbt = _database(margin, data, orders, sdata, fence, kvs, z0s, inv_hs, nb, db_stars, cat_v)
    m = b.shape[0]
    out = np.full((m, 3), -1, np.int64)
    tmp = np.empty(3, np.int64)
    for q in range(m):
        if _unique_triangle(b[q], 0, 1, 2, eps[q, 0], eps[q, 1], eps[q, 2], dbt, tmp):
            out[q] = tmp
    return out
