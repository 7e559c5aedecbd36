"""Compiled loops of the NDSIA database build (issue 13): triangle enumeration and row sorting.

The triangles ``i < j < k`` of a graph given as its upper adjacency in CSR form
(``start`` (n + 1,), ``nbr``: the sorted upper neighbours of each vertex) are the
pairs ``(i, j)`` extended by every ``k > j`` that is a neighbour of both: a sorted
merge of ``i``'s neighbours after ``j`` with ``j``'s neighbours. They come out in
lexicographic ``(i, j, k)`` order, the order of the vectorised build they replace.

The dihedral angles' ``atan2`` stays with numpy (its SIMD ``arctan2`` and libm's
differ in the last bit), so :func:`fill_triangles` writes its two arguments and
:func:`sort_rows3` sorts the angles of each row afterwards; every other operation
is the same IEEE arithmetic in the same order as :func:`startrack.identify.dihedral.dihedral_angles`
(no fastmath), so the database is bit for bit the same.
"""

from __future__ import annotations

import numpy as np

from startrack.compiled import njit


@njit(cache=True, nogil=True)
def _walk_triangles(start, nbr, vectors, tri, sin_num, cos_den, write, with_angles, i0, i1):
    """Every triangle ``(i, j, k)``, ``i0 <= i < i1``, of the upper-adjacency graph ``(start, nbr)``, in
    order; returns how many.

    With ``write`` each goes into row ``t`` of ``tri`` (counted from the first of vertex ``i0``; and,
    with ``with_angles``, its dihedral angles' atan2 arguments into ``sin_num``/``cos_den``); without,
    they are only counted.
    """
    t = 0
    for i in range(i0, i1):
        ie = start[i + 1]
        for p in range(start[i], ie):
            j = nbr[p]
            a, b, be = p + 1, start[j], start[j + 1]
            while a < ie and b < be:
                x, y = nbr[a], nbr[b]
                if x < y:
                    a += 1
                elif x > y:
                    b += 1
                else:
                    if write:
                        tri[t, 0] = i
                        tri[t, 1] = j
                        tri[t, 2] = x
                        if with_angles:
                            _angle_args(vectors, i, j, x, t, sin_num, cos_den)
                    t += 1
                    a += 1
                    b += 1
    return t


@njit(cache=True, nogil=True)
def count_triangles(start, nbr):
    """Number of triangles of the upper-adjacency graph ``(start, nbr)``."""
    return _walk_triangles(
        start,
        nbr,
        np.zeros((0, 3)),
        np.zeros((0, 3), np.int64),
        np.zeros(0),
        np.zeros((3, 0)),
        False,
        False,
        0,
        start.shape[0] - 1,
    )


@njit(cache=True, nogil=True)
def triangles_per_vertex(start, nbr, i0, i1, out):
    """``out[i]``: the triangles ``(i, j, k)`` of each first vertex ``i`` of ``[i0, i1)`` (over all vertices,
    their sum is :func:`count_triangles`)."""
    no_v, no_t, no_s, no_c = np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0), np.zeros((3, 0))
    for i in range(i0, i1):
        out[i] = _walk_triangles(start, nbr, no_v, no_t, no_s, no_c, False, False, i, i + 1)


@njit(cache=True, nogil=True)
def fill_triangles(start, nbr, vectors, tri, sin_num, cos_den, with_angles):
    """Write the triangles ``(i, j, k)`` to ``tri`` (T, 3) and their dihedral angles' atan2 arguments.

    For vertices ``A = i, B = j, C = k`` (unit vectors, rows of ``vectors``) the angle at
    vertex ``d`` is ``atan2(sin_num[t], cos_den[d, t])`` with ``sin_num = |b_A · (b_B × b_C)|``
    and ``cos_den[0] = cos a - cos b cos c`` (and its rotations), as in ``dihedral_angles``.
    ``tri`` needs :func:`count_triangles` rows; with ``with_angles`` false only ``tri`` is written.
    Returns the number written.
    """
    return _walk_triangles(start, nbr, vectors, tri, sin_num, cos_den, True, with_angles, 0, start.shape[0] - 1)


@njit(cache=True, nogil=True)
def fill_triangles_range(start, nbr, vectors, i0, i1, tri, sin_num, cos_den):
    """:func:`fill_triangles` (with the angles) of the triangles whose first vertex is in ``[i0, i1)``, into
    rows from 0 of ``tri``, ``sin_num`` and ``cos_den`` (each at least that many rows); returns how many."""
    return _walk_triangles(start, nbr, vectors, tri, sin_num, cos_den, True, True, i0, i1)


@njit(cache=True, nogil=True, inline="always")
def cosines_and_det(v, i, j, k):
    """``(cos_a, cos_b, cos_c, det)`` of the triangle of unit vectors ``v[i], v[j], v[k]``: the cosines of
    the sides opposite each vertex (``v[j]·v[k]``, ``v[i]·v[k]``, ``v[i]·v[j]``) and ``v[i]·(v[j] × v[k])``,
    from which the vertex angles are ``atan2(|det|, cos_a - cos_b·cos_c)`` and its rotations."""
    a0, a1, a2 = v[i, 0], v[i, 1], v[i, 2]
    b0, b1, b2 = v[j, 0], v[j, 1], v[j, 2]
    c0, c1, c2 = v[k, 0], v[k, 1], v[k, 2]
    cos_a = b0 * c0 + b1 * c1 + b2 * c2
    cos_b = a0 * c0 + a1 * c1 + a2 * c2
    cos_c = a0 * b0 + a1 * b1 + a2 * b2
    det = a0 * (b1 * c2 - b2 * c1) + a1 * (b2 * c0 - b0 * c2) + a2 * (b0 * c1 - b1 * c0)
    return cos_a, cos_b, cos_c, det


@njit(cache=True, nogil=True)
def _angle_args(v, i, j, k, t, sin_num, cos_den):
    cos_a, cos_b, cos_c, det = cosines_and_det(v, i, j, k)
    sin_num[t] = abs(det)
    cos_den[0, t] = cos_a - cos_b * cos_c
    cos_den[1, t] = cos_b - cos_a * cos_c
    cos_den[2, t] = cos_c - cos_a * cos_b


@njit(cache=True, nogil=True, inline="always")
def order3(x0, x1, x2):
    """The positions ``(o0, o1, o2)`` of three values in ascending order (a stable three-element insertion
    sort: ties keep their order) and the values so sorted."""
    o0, o1, o2 = 0, 1, 2
    if x1 < x0:
        x0, x1 = x1, x0
        o0, o1 = o1, o0
    if x2 < x1:
        x1, x2 = x2, x1
        o1, o2 = o2, o1
        if x1 < x0:
            x0, x1 = x1, x0
            o0, o1 = o1, o0
    return o0, o1, o2, x0, x1, x2


@njit(cache=True, nogil=True)
def sort_rows3(ang_cols, tri, ang_out, stars_out):
    """Per row, the three angles ``ang_cols[:, t]`` sorted ascending (ties keep vertex order, as a
    stable argsort) into ``ang_out`` (T, 3), and the vertices ``tri[t]`` in that order into ``stars_out``
    (which may be ``tri`` itself)."""
    for t in range(tri.shape[0]):
        o0, o1, o2, x0, x1, x2 = order3(ang_cols[0, t], ang_cols[1, t], ang_cols[2, t])
        ang_out[t, 0], ang_out[t, 1], ang_out[t, 2] = x0, x1, x2
        s0, s1, s2 = tri[t, o0], tri[t, o1], tri[t, o2]
        stars_out[t, 0], stars_out[t, 1], stars_out[t, 2] = s0, s1, s2


@njit(cache=True, nogil=True)
def sort_rows3_coded(ang_cols, tri, ang_out, codes):
    """:func:`sort_rows3` of the angles only, each row's vertex order kept as a code ``3 o0 + o1`` in
    ``codes`` (uint8): :func:`apply_codes3` puts the vertices of the same rows in that order later."""
    for t in range(tri.shape[0]):
        o0, o1, o2, x0, x1, x2 = order3(ang_cols[0, t], ang_cols[1, t], ang_cols[2, t])
        ang_out[t, 0], ang_out[t, 1], ang_out[t, 2] = x0, x1, x2
        codes[t] = 3 * o0 + o1


@njit(cache=True, nogil=True)
def vertices_range(start, nbr, i0, i1, tri):
    """The triangles ``(i, j, k)`` whose first vertex is in ``[i0, i1)``, into rows from 0 of ``tri``, without
    their angles (:func:`fill_triangles_range`'s rows); returns how many."""
    no_v, no_s, no_c = np.zeros((0, 3)), np.zeros(0), np.zeros((3, 0))
    return _walk_triangles(start, nbr, no_v, tri, no_s, no_c, True, False, i0, i1)


@njit(cache=True, nogil=True)
def apply_codes3(tri, codes, stars_out):
    """Each row's vertices ``tri[t]`` in the order of its code (:func:`sort_rows3_coded`) into ``stars_out``
    (which may be ``tri`` itself): what :func:`sort_rows3` gives for the same rows."""
    for t in range(tri.shape[0]):
        c = np.int64(codes[t])
        o0 = c // 3
        o1 = c - 3 * o0
        s0, s1, s2 = tri[t, o0], tri[t, o1], tri[t, 3 - o0 - o1]
        stars_out[t, 0], stars_out[t, 1], stars_out[t, 2] = s0, s1, s2


@njit(cache=True, nogil=True)
def _is_pair(start, nbr, a, b):
    """Whether ``(min(a, b), max(a, b))`` is in the upper-adjacency graph (binary search of a row)."""
    lo, hi = (a, b) if a < b else (b, a)
    s, e = start[lo], start[lo + 1]
    while s < e:
        mid = (s + e) // 2
        if nbr[mid] < hi:
            s = mid + 1
        else:
            e = mid
    return s < start[lo + 1] and nbr[s] == hi


@njit(cache=True, nogil=True)
def triangles_within(start, nbr, stars, keep):
    """``keep[t]``: all three sides of triangle ``stars[t]`` are pairs of ``(start, nbr)``; returns the count."""
    c = 0
    for t in range(stars.shape[0]):
        a, b, d = stars[t, 0], stars[t, 1], stars[t, 2]
        ok = _is_pair(start, nbr, a, b) and _is_pair(start, nbr, a, d) and _is_pair(start, nbr, b, d)
        keep[t] = ok
        c += ok
    return c


@njit(cache=True, nogil=True)
def subset_rows(keep, angles, stars, orders, angles_out, stars_out, orders_out):
    """The rows with ``keep`` of a k-vector's data and its per-dimension orders, renumbered: each
    dimension's order stays the order of the kept rows (a sorted sequence minus some of its
    elements is still sorted)."""
    m = keep.shape[0]
    nd = orders.shape[0]
    new = np.empty(m, np.int64)
    w = 0
    for t in range(m):
        new[t] = w
        if keep[t]:
            for dd in range(nd):
                angles_out[w, dd] = angles[t, dd]
                stars_out[w, dd] = stars[t, dd]
            w += 1
    for d in range(nd):
        od = orders[d]
        w = 0
        for p in range(m):
            r = od[p]
            if keep[r]:
                orders_out[d, w] = new[r]
                w += 1


__all__ = [
    "apply_codes3",
    "count_triangles",
    "fill_triangles",
    "fill_triangles_range",
    "sort_rows3",
    "sort_rows3_coded",
    "subset_rows",
    "triangles_per_vertex",
    "triangles_within",
    "vertices_range",
]
