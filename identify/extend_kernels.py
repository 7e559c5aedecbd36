"""Compiled (numba) kernels of the extension (issue 13): its matching, and its whole pass for a pinhole camera.

:func:`_mutual_nearest` is the search :func:`startrack.identify.extend.extend_by_projection`
made with two k-d trees (the predicted stars' two nearest to every centroid, and the centroid
nearest to each predicted star), by brute force over the few hundred points of one frame: the
same Euclidean distances (px), without building trees per iteration.

:func:`_extend_pinhole` is the whole extension (projection of the frame's cone, mutual matching,
Wahba refit, drops, iterated) in one pass for a pinhole camera: the numpy steps of
:func:`startrack.identify.extend._extend_numpy` written out (the same matches; the attitude within
round-off, ~1e-15), without their hundred small array calls.
"""

from __future__ import annotations

import numpy as np

from startrack.camera_kernels import unproject_pinhole as _unproject_pinhole
from startrack.compiled import njit
from startrack.geometry import ARCSEC_PER_RAD
from startrack.identify.pyramid_kernels import _wahba_rows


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


@njit(cache=True, nogil=True)
def _in_view_pinhole(fvec, R, intr, cos_cone, box, idx_out, pred_out):
    """The cone's stars a pinhole camera images at ``R`` (:func:`startrack.identify.field.stars_in_view_field`).

    ``fvec``: (M, 3) ICRS vectors; ``cos_cone``: cosine of the view cone's half angle; ``box``: (lo, right,
    bottom) pixel bounds. Writes the rows of ``fvec`` in view (ascending) and their pixels; returns how many.
    """
    v_scratch = np.empty((idx_out.shape[0], 3))
    return _in_view_pinhole_v(fvec, R, intr, cos_cone, box, idx_out, v_scratch, pred_out)


@njit(cache=True, nogil=True)
def _assign(base, hip0, row, frows, idx, nearest, candidate, cat_hip, new_hip, new_row):
    """The matches of one extension step: the chain's stars kept, each candidate its predicted star's
    row and HIP number, a HIP number met before (a lower index) withdrawn from the candidates."""
    n = base.shape[0]
    for i in range(n):
        if base[i]:
            new_row[i] = row[i]
            new_hip[i] = hip0[i]
        elif candidate[i]:
            r = frows[idx[nearest[i]]]
            new_row[i] = r
            new_hip[i] = cat_hip[r]
        else:
            new_row[i] = -1
            new_hip[i] = -1
    for i in range(n):
        if base[i] or new_hip[i] < 0:
            continue
        for j in range(i):  # a first occurrence is never withdrawn, so the earlier entries still show it
            if new_hip[j] == new_hip[i]:
                new_hip[i] = -1
                new_row[i] = -1
                break


@njit(cache=True, nogil=True)
def _wahba_residuals(v_obs, cat_vec, row, R_out, res_out):
    """Wahba by SVD on the observations with ``row >= 0`` (:func:`startrack.attitude.solve_wahba_svd`,
    unit weights), and their residual angles (arcsec; NaN elsewhere) at it."""
    _wahba_rows(v_obs, cat_vec, row, R_out)
    _residuals(v_obs, cat_vec, row, R_out, res_out)


@njit(cache=True, nogil=True)
def _residuals(v_obs, cat_vec, row, R, res_out):
    """Angles (arcsec) between each observation and its catalogue star rotated by ``R`` (NaN where
    ``row < 0``), as :func:`startrack.attitude.angular_residuals_arcsec` writes them."""
    for x in range(v_obs.shape[0]):
        c = row[x]
        if c < 0:
            res_out[x] = np.nan
            continue
        p0 = cat_vec[c, 0] * R[0, 0] + cat_vec[c, 1] * R[0, 1] + cat_vec[c, 2] * R[0, 2]
        p1 = cat_vec[c, 0] * R[1, 0] + cat_vec[c, 1] * R[1, 1] + cat_vec[c, 2] * R[1, 2]
        p2 = cat_vec[c, 0] * R[2, 0] + cat_vec[c, 1] * R[2, 1] + cat_vec[c, 2] * R[2, 2]
        b0, b1, b2 = v_obs[x, 0], v_obs[x, 1], v_obs[x, 2]
        c0 = b1 * p2 - b2 * p1
        c1 = b2 * p0 - b0 * p2
        c2 = b0 * p1 - b1 * p0
        res_out[x] = np.arctan2(np.sqrt(c0 * c0 + c1 * c1 + c2 * c2), b0 * p0 + b1 * p1 + b2 * p2) * ARCSEC_PER_RAD


@njit(cache=True, nogil=True)
def _rms_of(res, row):
    """RMS of ``res`` where ``row >= 0`` (0 when none)."""
    s = 0.0
    n = 0
    for x in range(res.shape[0]):
        if row[x] >= 0:
            s += res[x] * res[x]
            n += 1
    return np.sqrt(s / n) if n else 0.0


@njit(cache=True, nogil=True)
def _covers(R, axis, cos_room):
    """:func:`startrack.identify.field.covers` with ``cos_room`` the cosine of the room it computes
    (> 1 when there is none)."""
    b0, b1, b2 = R[2, 0], R[2, 1], R[2, 2]
    return b0 * axis[0] + b1 * axis[1] + b2 * axis[2] >= cos_room * np.sqrt(b0 * b0 + b1 * b1 + b2 * b2)


@njit(cache=True, nogil=True)
def _extend_pinhole(
    q, base, hip0, row0, fvec, frows, cat_hip, cat_vec, R0, intr, view, tol, iterations, hip_out, row_out, R, res
):
    """:func:`startrack.identify.extend.extend_by_projection` for a pinhole camera and a field cone, compiled.

    ``view``: (cos of the view cone, lo, right, bottom pixel bounds, the cone's axis x, y, z, cos of its
    room); ``tol``: (n_sigma σ in arcsec, px per arcsec); out: ``hip_out``, ``row_out`` (N,), ``R`` (3, 3)
    and ``res`` (N,) (arcsec, NaN where unmatched) of the answer. Returns 1 when done, 0 when no star is
    in view (nothing to change), -1 when the cone stops covering the view (the caller starts again over
    the whole catalogue).
    """
    n = q.shape[0]
    v_obs = np.empty((n, 3))
    _unproject_pinhole(q, intr, v_obs)
    R[:, :] = R0
    hip_out[:] = hip0
    row = row0.copy()
    _residuals(v_obs, cat_vec, row, R, res)
    nearest = np.empty(n, np.int64)
    candidate = np.empty(n, np.bool_)
    idx = np.empty(fvec.shape[0], np.int64)
    pred = np.empty((fvec.shape[0], 2))
    new_hip = np.empty(n, np.int64)
    new_row = np.empty(n, np.int64)
    R_fit = np.empty((3, 3))
    axis = view[4:7]
    refit = False
    for _ in range(iterations):
        if not _covers(R, axis, view[7]):
            return -1
        k = _in_view_pinhole(fvec, R, intr, view[0], view[1:4], idx, pred)
        if k == 0:
            return 0
        tol_px = max(tol[0], 4.0 * _rms_of(res, row)) * tol[1]
        _mutual_nearest(q, pred[:k], tol_px, nearest, candidate)
        _assign(base, hip0, row, frows, idx, nearest, candidate, cat_hip, new_hip, new_row)
        _wahba_residuals(v_obs, cat_vec, new_row, R_fit, res)
        R[:, :] = R_fit
        refit = False
        for x in range(n):
            if new_row[x] >= 0 and not base[x] and res[x] * tol[1] > tol_px:
                new_hip[x] = -1
                new_row[x] = -1
                res[x] = np.nan
                refit = True
        row[:] = new_row
        hip_out[:] = new_hip
    if refit:  # the same stars as the last fit give the same attitude: refit only after a drop
        _wahba_residuals(v_obs, cat_vec, row, R_fit, res)
        R[:, :] = R_fit
    row_out[:] = row
    return 1


@njit(cache=True, nogil=True)
def _cone_rows(V, axis, cos_radius, rows_out):
    """Rows (ascending) of the unit vectors ``V`` (M, 3) within the cone ``V · axis >= cos_radius``; returns
    how many. The dot product by components, as :func:`startrack.identify.field.field_catalog` writes it."""
    c = 0
    for i in range(V.shape[0]):
        if V[i, 0] * axis[0] + V[i, 1] * axis[1] + V[i, 2] * axis[2] >= cos_radius:
            rows_out[c] = i
            c += 1
    return c


@njit(cache=True, nogil=True)
def _in_view_pinhole_v(fvec, R, intr, cos_cone, box, idx_out, v_out, pred_out):
    """:func:`_in_view_pinhole` with the stars' camera-frame vectors (``v_out``) as well."""
    c = 0
    for i in range(fvec.shape[0]):
        z = fvec[i, 0] * R[2, 0] + fvec[i, 1] * R[2, 1] + fvec[i, 2] * R[2, 2]
        if not z > cos_cone:
            continue
        x = fvec[i, 0] * R[0, 0] + fvec[i, 1] * R[0, 1] + fvec[i, 2] * R[0, 2]
        y = fvec[i, 0] * R[1, 0] + fvec[i, 1] * R[1, 1] + fvec[i, 2] * R[1, 2]
        iz = 1.0 / z
        px = x * iz * intr[0] + intr[2]
        py = y * iz * intr[1] + intr[3]
        if px >= box[0] and px <= box[1] and py >= box[0] and py <= box[2]:
            idx_out[c] = i
            v_out[c, 0] = x
            v_out[c, 1] = y
            v_out[c, 2] = z
            pred_out[c, 0] = px
            pred_out[c, 1] = py
            c += 1
    return c
