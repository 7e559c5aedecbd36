"""Compiled (numba) kernel of the extension's matching (issue 13): mutual, unambiguous nearest neighbours.

:func:`_mutual_nearest` is the search :func:`startrack.identify.extend.extend_by_projection`
made with two k-d trees (the predicted stars' two nearest to every centroid, and the centroid
nearest to each predicted star), by brute force over the few hundred points of one frame: the
same Euclidean distances (px), without building trees per iteration.
"""

from __future__ import annotations

import numpy as np

from startrack.compiled import njit


@njit(cache=True, nogil=True)
def _mutual_nearest(q, pred, tol_px, nearest, candidate):
    """Each centroid's nearest predicted star, and whether the match is mutual and unambiguous.

    Parameters
    ----------
    q : (N, 2) float
        Centroids, px (a non-finite one matches nothing).
    pred : (K, 2) float
        Predicted pixels of catalogue stars, px.
    tol_px : float
        Match tolerance, px.
    nearest : (N,) int64, out
        Row in ``pred`` of each centroid's nearest star (-1 when none).
    candidate : (N,) bool, out
        The nearest star is within ``tol_px``, the second nearest beyond ``2 tol_px``, and the
        centroid is the nearest centroid of that star (ties: the first).
    """
    n = q.shape[0]
    k = pred.shape[0]
    for i in range(n):
        s1 = np.inf  # squared distances in the loops, the distances themselves compared with the tolerance
        s2 = np.inf
        j1 = -1
        for j in range(k):
            dx = q[i, 0] - pred[j, 0]
            dy = q[i, 1] - pred[j, 1]
            d = dx * dx + dy * dy
            if d < s1:
                s2 = s1
                s1 = d
                j1 = j
            elif d < s2:
                s2 = d
        nearest[i] = j1
        candidate[i] = j1 >= 0 and np.sqrt(s1) <= tol_px and np.sqrt(s2) > 2.0 * tol_px
    for i in range(n):
        if not candidate[i]:
            continue
        j1 = nearest[i]
        dx = q[i, 0] - pred[j1, 0]
        dy = q[i, 1] - pred[j1, 1]
        own = dx * dx + dy * dy
        for m in range(n):  # another centroid nearer the star (or as near and first) takes it
            if m == i:
                continue
            dx = q[m, 0] - pred[j1, 0]
            dy = q[m, 1] - pred[j1, 1]
            d = dx * dx + dy * dy
            if d < own or (d == own and m < i):
                candidate[i] = False
                break
