"""Compiled full verification of one robust-NDSIA hypothesis (:mod:`startrack.identify.robust`, step 4).

:func:`_verify_kernel` is :meth:`startrack.identify.robust_verify._Verifier.verify_numpy` in one
numba pass: the focal scale from the three sides, the three-star attitude, the loose one-to-one
match of every observation (:func:`startrack.identify.robust_kernels._match_obs_kernel`), then
twice the scale and attitude refitted to the matches (:func:`_fit_scale_attitude`) and the tight
match of the predicted catalogue stars (:func:`startrack.identify.robust_kernels._match_kernel`),
and the final checks. The same formulas in the same order; the sums of the scale fit follow
numpy's pairwise summation (:func:`_np_sum_products`), so that the scale is numpy's to the last
bit; the attitudes' small products and SVDs go through BLAS and LAPACK as numpy's do.

Conventions (docs/architecture.md): observations as tangent-plane coordinates ``t`` (N, 2) of the
nominal camera (``x/z, y/z``), catalogue stars as ICRS unit vectors (rows); angles in radians;
``R`` the camera-from-ICRS rotation (``v_cam = R @ v_icrs``).
"""

from __future__ import annotations

import numpy as np

from startrack.compiled import njit
from startrack.geometry import ARCSEC_PER_RAD
from startrack.identify.robust_kernels import _match_kernel, _match_obs_kernel, _side_rad, _unit_of_tangent

_PW_BLOCK = 128  # numpy's pairwise-summation block (loops_utils.h.src: PW_BLOCKSIZE)


@njit(cache=True, nogil=True)
def _block_sum(a, lo, n):
    """``a[lo:lo + n]``, n <= 128, summed as numpy's pairwise summation does a block: 8 partial sums."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    stop = lo + n - n % 8
    for i in range(lo + 8, stop, 8):
        r0 += a[i]
        r1 += a[i + 1]
        r2 += a[i + 2]
        r3 += a[i + 3]
        r4 += a[i + 4]
        r5 += a[i + 5]
        r6 += a[i + 6]
        r7 += a[i + 7]
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    for i in range(stop, lo + n):
        res += a[i]
    return res


@njit(cache=True, nogil=True)
def _pairwise_sum(a, lo, n):
    """``a[lo:lo + n]`` (1-D float64) summed as numpy's pairwise summation does: blocks of at most 128
    (:func:`_block_sum`), longer runs split in two (the first half a multiple of 8) and the halves'
    sums added. The splits are walked with an explicit stack (a recursive kernel is not cached safely)."""
    if n <= _PW_BLOCK:
        return _block_sum(a, lo, n)
    s_lo = np.empty(64, np.int64)
    s_n = np.empty(64, np.int64)
    s_stage = np.empty(64, np.int64)
    vals = np.empty(64)
    s_lo[0], s_n[0], s_stage[0] = lo, n, 0
    sp, vp = 1, 0
    while sp > 0:
        top = sp - 1
        m = s_n[top]
        if m <= _PW_BLOCK:
            vals[vp] = _block_sum(a, s_lo[top], m)
            vp += 1
            sp -= 1
            continue
        n2 = m // 2
        n2 -= n2 % 8
        if s_stage[top] == 0:  # the first half next
            s_stage[top] = 1
            s_lo[sp], s_n[sp], s_stage[sp] = s_lo[top], n2, 0
            sp += 1
        elif s_stage[top] == 1:  # then the second
            s_stage[top] = 2
            s_lo[sp], s_n[sp], s_stage[sp] = s_lo[top] + n2, m - n2, 0
            sp += 1
        else:  # both summed: their sum replaces them
            vals[vp - 2] = vals[vp - 2] + vals[vp - 1]
            vp -= 1
            sp -= 1
    return vals[0]


@njit(cache=True, nogil=True)
def _np_sum_products(a, b):
    """``np.sum(a * b)`` of two C-contiguous (M, 2) arrays: the products, then numpy's pairwise sum of
    them as one run of 2M values (a contiguous product's reduction)."""
    p = (a * b).ravel()
    return _pairwise_sum(p, 0, p.size)


@njit(cache=True, nogil=True)
def _wahba(b, r):
    """:func:`startrack.identify.robust_verify._wahba`: the unit-weight Wahba rotation of ``b`` (M, 3)
    camera-frame unit vectors onto ``r`` (M, 3) ICRS ones, ``R = U Vt`` with U's last column scaled by
    ``det(U) det(Vt)``."""
    U, _, Vt = np.linalg.svd(np.dot(np.ascontiguousarray(b.T), r))
    d = np.linalg.det(U) * np.linalg.det(Vt)
    for i in range(3):
        U[i, 2] *= d
    return np.dot(U, Vt)


@njit(cache=True, nogil=True)
def _units(t, scale):
    """Unit vectors (M, 3) of tangent coordinates ``t / scale`` (M, 2)."""
    m = t.shape[0]
    out = np.empty((m, 3))
    for i in range(m):
        out[i, 0], out[i, 1], out[i, 2] = _unit_of_tangent(t[i, 0] / scale, t[i, 1] / scale)
    return out


@njit(cache=True, nogil=True)
def _fit_scale_attitude(t_obs, r_icrs, scale, R, iterations):
    """:func:`startrack.identify.robust_verify.fit_scale_attitude`: Wahba and the linear scale fit, alternated."""
    for _ in range(iterations):
        R = _wahba(_units(t_obs, scale), r_icrs)
        c = np.dot(r_icrs, np.ascontiguousarray(R.T))
        tc = np.empty((c.shape[0], 2))
        for i in range(c.shape[0]):
            tc[i, 0] = c[i, 0] / c[i, 2]
            tc[i, 1] = c[i, 1] / c[i, 2]
        denom = _np_sum_products(tc, tc)
        if denom <= 0:
            break
        scale = _np_sum_products(t_obs, tc) / denom
    return scale, R


@njit(cache=True, nogil=True)
def _rows_of(a, idx):
    out = np.empty((idx.size, a.shape[1]))
    for i in range(idx.size):
        for j in range(a.shape[1]):
            out[i, j] = a[idx[i], j]
    return out


@njit(cache=True, nogil=True)
def _verify_kernel(t_obs, lo, hi, chord, t3, r3, cat, sigma, n_sigma, oa, focal_fraction, min_matches, min_fraction):
    """The verification of hypothesis ``t3`` (3, 2) observed -> ``r3`` (3, 3) catalogue (see the module).

    ``t_obs`` (N, 2) every observation, ``lo``, ``hi`` (2,) their tangent bounds, ``chord`` the
    prediction cone's chord about the boresight, ``cat`` (M, 3) the verification catalogue;
    ``sigma`` (rad), ``n_sigma``, ``oa`` (rad), ``focal_fraction``, ``min_matches`` and
    ``min_fraction`` as :class:`startrack.identify.robust_verify._Verifier` holds them. Returns
    ``(ok, obs, rows, R, scale)``; ``obs``, ``rows`` empty when not ``ok``.
    """
    none = np.zeros(0, np.int64)
    eye = np.eye(3)
    v3 = _units(t3, 1.0)
    o0, o1, o2 = _side_rad(v3, 0, 1), _side_rad(v3, 0, 2), _side_rad(v3, 1, 2)
    c0, c1, c2 = _side_rad(r3, 0, 1), _side_rad(r3, 0, 2), _side_rad(r3, 1, 2)
    scale = ((o0 + o1) + o2) / ((c0 + c1) + c2)
    mean_c = max(((c0 + c1) + c2) / 3, 1e-6)
    if abs(scale - 1) > focal_fraction + 3 * sigma * np.sqrt(2) / mean_c:
        return False, none, none, eye, scale
    R = _wahba(_units(t3, scale), r3)
    mx = ((t3[0, 0] + t3[1, 0]) + t3[2, 0]) / 3
    my = ((t3[0, 1] + t3[1, 1]) + t3[2, 1]) / 3
    n = t_obs.shape[0]
    tol = np.empty(n)
    for i in range(n):
        dx, dy = t_obs[i, 0] - mx, t_obs[i, 1] - my
        tol[i] = n_sigma * sigma * (1.0 + 2.0 * np.sqrt(dx * dx + dy * dy) / mean_c) + oa * 0.05
    obs, rows = _match_obs_kernel(t_obs, scale, R, tol, cat)
    if obs.size < min_matches:
        return False, none, none, R, scale
    n_pred = 0
    for _ in range(2):
        scale, R = _fit_scale_attitude(_rows_of(t_obs, obs), _rows_of(cat, rows), scale, R, 3)
        obs, rows, n_pred = _match_kernel(t_obs, lo, hi, chord, scale, R, n_sigma * sigma * 1.5, cat)
        if obs.size < min_matches:
            return False, none, none, R, scale
    if obs.size < min_fraction * min(n_pred, n) or abs(scale - 1) > focal_fraction * 1.5 + 1e-3:
        return False, none, none, R, scale
    return True, obs, rows, R, scale


@njit(cache=True, nogil=True)
def _answer_rms_arcsec(t_obs, obs, scale, cat, rows, R):
    """RMS (arcsec) of the residual angles of a verified answer: observation ``obs[i]`` (tangent coordinates
    ``t_obs`` divided by ``scale``, as :func:`startrack.identify.robust_verify._from_tangent` makes them unit
    vectors) against catalogue star ``cat[rows[i]]`` rotated by ``R``, as
    :func:`startrack.attitude.angular_residuals_arcsec` takes the angle (``atan2(|b × p|, b · p)``)."""
    m = obs.shape[0]
    s = 0.0
    for i in range(m):
        b0, b1, b2 = _unit_of_tangent(t_obs[obs[i], 0] / scale, t_obs[obs[i], 1] / scale)
        c = rows[i]
        p0 = cat[c, 0] * R[0, 0] + cat[c, 1] * R[0, 1] + cat[c, 2] * R[0, 2]
        p1 = cat[c, 0] * R[1, 0] + cat[c, 1] * R[1, 1] + cat[c, 2] * R[1, 2]
        p2 = cat[c, 0] * R[2, 0] + cat[c, 1] * R[2, 1] + cat[c, 2] * R[2, 2]
        x0 = b1 * p2 - b2 * p1
        x1 = b2 * p0 - b0 * p2
        x2 = b0 * p1 - b1 * p0
        a = np.arctan2(np.sqrt(x0 * x0 + x1 * x1 + x2 * x2), b0 * p0 + b1 * p1 + b2 * p2) * ARCSEC_PER_RAD
        s += a * a
    return np.sqrt(s / m) if m else 0.0
