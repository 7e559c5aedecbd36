"""The false-match test's arithmetic of one answer for a pinhole camera in one compiled pass (issue 13).

:func:`_false_match_pinhole` computes what ``startrack.app.answer_test.acceptance_at`` and
:func:`startrack.identify.acceptance.false_match_test` compute before the probability's last scalar steps:
the identified stars projected (``r @ Rᵀ``, the same BLAS product as numpy's, then
:func:`startrack.camera_kernels.project_pinhole`), their residuals (px), the centroids on the imager, the
catalogue stars the attitude puts on it (from the field's cone:
:func:`startrack.identify.extend_kernels._in_view_pinhole_v`), the residuals sorted and floored, each
match's chance, and the binomial tails (:func:`startrack.identify.binomial._log10_sf_kernel`) with the
smallest's index: the same floats, without the ~100 µs of array calls between them a model.

Conventions (docs/architecture.md): pixels (x right, y down), ``R`` maps ICRS to camera.
"""

from __future__ import annotations

import numpy as np

from startrack.camera_kernels import project_pinhole
from startrack.compiled import njit
from startrack.identify.binomial import _log10_sf_kernel
from startrack.identify.extend_kernels import _in_view_pinhole_v

#: outcome codes of :func:`_false_match_pinhole`
TEST_DONE, TEST_NOT_FINITE = 0, 1


@njit(cache=True, nogil=True)
def _false_match_pinhole(q, sel, r, R, intr, field_vectors, cos_cone, box, n_free, min_radius_px, area_px2, out):
    """The false-match test's measurements of one answer.

    ``q`` (N, 2): every centroid; ``sel`` (M,): the identified ones' indices; ``r`` (M, 3): their stars'
    (apparent) unit vectors; ``R``, ``intr`` = (fx, fy, cx, cy): the answer's attitude and pinhole;
    ``field_vectors``: the match catalogue's stars in a cone that covers the view; ``cos_cone``, ``box`` =
    (lo, right, bottom): ``stars_in_view``'s cone and imager test; ``n_free``: the matches that built the
    hypothesis; ``min_radius_px``: the residuals' floor; ``area_px2``: the imager's area. Writes ``out`` =
    (M, centroids on the imager, catalogue stars on it, index of the smallest tail or -1, that tail's log10
    or 0, the floored residual there or NaN) and returns :data:`TEST_DONE`, or :data:`TEST_NOT_FINITE` when a
    residual is not finite (``false_match_test`` refuses it).
    """
    n = q.shape[0]
    m = sel.shape[0]
    n_in = 0
    for i in range(n):
        x, y = q[i, 0], q[i, 1]
        if x >= box[0] and x <= box[1] and y >= box[0] and y <= box[2]:
            n_in += 1
    k = field_vectors.shape[0]
    n_cat = _in_view_pinhole_v(
        field_vectors, R, intr, cos_cone, box, np.empty(k, np.int64), np.empty((k, 3)), np.empty((k, 2))
    )
    pred = np.empty((m, 2))
    project_pinhole(r @ R.T, intr, pred)
    resid = np.empty(m)
    for a in range(m):
        dx = pred[a, 0] - q[sel[a], 0]
        dy = pred[a, 1] - q[sel[a], 1]
        resid[a] = np.sqrt(dx * dx + dy * dy)
        if not np.isfinite(resid[a]):
            return TEST_NOT_FINITE
    resid.sort()
    n_observed = max(n_in, m)
    k_cat = max(n_cat, m) - n_free
    out[0] = m
    out[1] = n_in
    out[2] = n_cat
    out[3] = -1.0 if m == 0 else m - 1.0
    out[4] = 0.0
    out[5] = np.nan
    if m == 0:
        return TEST_DONE
    radius = np.empty(m)
    p = np.empty(m)
    for a in range(m):
        radius[a] = max(resid[a], min_radius_px)
        p[a] = min(1.0, n_observed * np.pi * (radius[a] * radius[a]) / area_px2)
    out[5] = radius[m - 1]
    if k_cat <= 0 or m <= n_free:  # no match beyond the free ones
        return TEST_DONE
    beyond = np.empty(m)
    for a in range(m):
        beyond[a] = a + 1.0 - n_free
    logs = np.empty(m)
    _log10_sf_kernel(beyond, np.full(m, float(k_cat)), p, logs)
    best = np.argmin(logs)
    out[3] = best
    out[4] = logs[best]
    out[5] = radius[best]
    return TEST_DONE


__all__ = ["TEST_DONE", "TEST_NOT_FINITE"]
