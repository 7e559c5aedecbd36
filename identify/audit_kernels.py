"""Compiled (numba) kernel of the ambiguity audit (issue 13): the k nearest catalogue stars in one pass.

:func:`_nearest_in_cone` is the cone test and the top-k scan of
:func:`startrack.identify.audit.nearest_stars` (``v @ axis`` over the deep catalogue, then ``w @ v[rows].T``
and k argmax passes) in one loop over the catalogue, without BLAS calls (whose worker threads a loaded
machine deschedules: each call then waits for one) and without the (N, cone) product: the same rows
(ties of equal dot products: the lower row first, as ``np.argmax``), the same chord distances
(``sqrt(dx² + dy² + dz²)``, as ``np.linalg.norm``), sorted by distance (stable).
"""

from __future__ import annotations

import numpy as np

from startrack.compiled import njit


@njit(cache=True, nogil=True)
def _nearest_in_cone(w, v, axis, cos_cone, d_out, j_out):
    """The ``k`` catalogue vectors of largest dot product with each direction among those in a cone.

    Parameters
    ----------
    w : (N, 3) float
        Unit directions (ICRS).
    v : (M, 3) float
        Unit catalogue vectors (ICRS).
    axis : (3,) float
        The cone's axis (unit).
    cos_cone : float
        Cosine of the cone's half angle: rows with ``v @ axis >= cos_cone`` are scanned (``-inf``: all).
    d_out : (N, k) float, out
        Chord distances (rad) of each direction's ``k`` stars, nearest first (``inf`` where the cone
        holds fewer than ``k``).
    j_out : (N, k) int64, out
        Their rows of ``v`` (0 where the cone holds fewer than ``k``).

    Returns
    -------
    int
        The rows in the cone.
    """
    n = w.shape[0]
    k = d_out.shape[1]
    top = np.full((n, k), -np.inf)  # dot products, largest first
    row = np.full((n, k), -1, np.int64)
    count = 0
    for i in range(v.shape[0]):
        vx = v[i, 0]
        vy = v[i, 1]
        vz = v[i, 2]
        if not vx * axis[0] + vy * axis[1] + vz * axis[2] >= cos_cone:
            continue
        count += 1
        for a in range(n):
            c = w[a, 0] * vx + w[a, 1] * vy + w[a, 2] * vz
            if not c > top[a, k - 1]:
                continue  # an equal dot product ranks after the earlier row (np.argmax's first)
            t = k - 1
            while t > 0 and c > top[a, t - 1]:
                top[a, t] = top[a, t - 1]
                row[a, t] = row[a, t - 1]
                t -= 1
            top[a, t] = c
            row[a, t] = i
    for a in range(n):
        if count < k:
            for t in range(k):
                d_out[a, t] = np.inf
                j_out[a, t] = 0
            continue
        for t in range(k):  # the chord distances, then a stable insertion sort on them
            r = row[a, t]
            dx = w[a, 0] - v[r, 0]
            dy = w[a, 1] - v[r, 1]
            dz = w[a, 2] - v[r, 2]
            d = np.sqrt(dx * dx + dy * dy + dz * dz)
            s = t
            while s > 0 and d < d_out[a, s - 1]:
                d_out[a, s] = d_out[a, s - 1]
                j_out[a, s] = j_out[a, s - 1]
                s -= 1
            d_out[a, s] = d
            j_out[a, s] = r
    return count
