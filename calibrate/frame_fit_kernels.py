"""Compiled (numba) kernels of the single-frame fits for a pinhole camera (issue 13).

:func:`_fit_frame_pinhole` is :func:`startrack.calibrate.frame_fit.fit_frame_model` and
:func:`_fit_camera_pinhole` is :func:`startrack.calibrate.frame_fit.fit_frame` for ``LENSMODEL_PINHOLE``
(``q = (fx x/z + cx, fy y/z + cy)``, fy = a·fx), each in one call: the inputs' checks and normalisation
(:func:`_checked_frame`), the iteratively reweighted Gauss–Newton loop (:func:`_irls_pinhole`: the same
whitened residuals, Jacobian in f (and cx, cy) and a left rotation increment, Huber weights, prior rows,
column-scaled normal equations, Rodrigues update and stopping test as the numpy loop, step for step), and
what the fit reports at its solution, without the per-iteration cost of some forty numpy calls. Other lens
models (and a singular normal matrix, which the numpy path solves by least squares) take the numpy loop of
:mod:`startrack.calibrate.frame_fit`.

Conventions (docs/architecture.md): pixels (x right, y down), ``R`` maps ICRS to
camera (``v = R r``), rotation increments ``R ← exp([ω×]) R`` in rad.
"""

from __future__ import annotations

import numpy as np

from startrack.compiled import njit
from startrack.identify.verify_kernels import _pairwise_sum  # numpy's pairwise order

#: outcome codes of :func:`_irls_pinhole`
IRLS_DONE, IRLS_SINGULAR = 0, 1


@njit(cache=True, nogil=True)
def _pinhole_system(q, r, R, sig, p, aspect, cx0, cy0, fit_pp):
    """Whitened residuals (2M,) and Jacobian (2M, P + 3) at parameters ``p`` ([f] or [f, cx, cy])."""
    m = q.shape[0]
    P = 3 if fit_pp else 1
    fx = p[0]
    fy = p[0] * aspect
    cx = p[1] if fit_pp else cx0
    cy = p[2] if fit_pp else cy0
    res = np.empty(2 * m)
    J = np.zeros((2 * m, P + 3))
    for i in range(m):
        v0 = R[0, 0] * r[i, 0] + R[0, 1] * r[i, 1] + R[0, 2] * r[i, 2]
        v1 = R[1, 0] * r[i, 0] + R[1, 1] * r[i, 1] + R[1, 2] * r[i, 2]
        v2 = R[2, 0] * r[i, 0] + R[2, 1] * r[i, 1] + R[2, 2] * r[i, 2]
        w = 1.0 / sig[i]
        iz = 1.0 / v2
        ux = v0 * iz
        uy = v1 * iz
        res[2 * i] = (fx * ux + cx - q[i, 0]) * w
        res[2 * i + 1] = (fy * uy + cy - q[i, 1]) * w
        # d q / d intrinsics, reduced to the free terms (f drives fx and a·fx)
        J[2 * i, 0] = ux * w
        J[2 * i + 1, 0] = aspect * uy * w
        if fit_pp:
            J[2 * i, 1] = w
            J[2 * i + 1, 2] = w
        # d q / d v times d v / d ω = -[v×]
        a00 = fx * iz
        a02 = -fx * ux * iz
        a11 = fy * iz
        a12 = -fy * uy * iz
        J[2 * i, P + 0] = (a02 * v1) * w
        J[2 * i, P + 1] = (a00 * v2 - a02 * v0) * w
        J[2 * i, P + 2] = (-a00 * v1) * w
        J[2 * i + 1, P + 0] = (-a11 * v2 + a12 * v1) * w
        J[2 * i + 1, P + 1] = (-a12 * v0) * w
        J[2 * i + 1, P + 2] = (a11 * v0) * w
    return res, J


@njit(cache=True, nogil=True)
def _huber(res, k, adaptive, min_scale):
    """Per-star Huber weights of whitened residuals (see ``frame_fit._huber_weights``)."""
    m = res.shape[0] // 2
    e = np.empty(m)
    for i in range(m):
        e[i] = np.sqrt(res[2 * i] ** 2 + res[2 * i + 1] ** 2)
    if adaptive and m > 0:
        s = np.sqrt(np.median(e**2) / 1.386)
        k = k * min(max(s, min_scale), 1.0)
    out = np.empty(m)
    for i in range(m):
        out[i] = 1.0 if e[i] <= k else k / max(e[i], 1e-300)
    return out


# one flat loop keeps numba's code simple (the steps mirror fit_frame_model's numpy loop)
@njit(cache=True, nogil=True)
def _irls_pinhole(  # noqa: C901
    q,
    r,
    R0,
    sig,
    p0,
    aspect,
    cx0,
    cy0,
    fit_pp,
    keep,
    prior_pp,
    prior_f,
    huber_k,
    adaptive,
    min_scale,
    iterations,
    tol_p,
    tol_w,
    p_out,
    R_out,
):
    """The Gauss–Newton iterations of ``fit_frame_model`` for a pinhole camera.

    ``p0``: starting free intrinsics ([f] or [f, cx, cy], px); ``keep``: the solved columns
    (P + 3,); ``prior_pp``, ``prior_f``: prior 1σ (px), ≤ 0 for none (``prior_f`` only with f
    kept); the loop stops once a step moves every intrinsic by less than ``tol_p`` (px) and turns by
    less than ``tol_w`` (rad). Writes the parameters into ``p_out`` and ``R_out``; returns :data:`IRLS_DONE`, or
    :data:`IRLS_SINGULAR` when a normal matrix could not be solved (the caller then runs the
    numpy loop, which falls back to least squares).
    """
    P = p0.shape[0]
    nk = 0
    for c in range(P + 3):
        if keep[c]:
            nk += 1
    cols = np.empty(nk, np.int64)
    j = 0
    for c in range(P + 3):
        if keep[c]:
            cols[j] = c
            j += 1
    f_free = keep[0]
    i0 = 1 if f_free else 0
    n_prior = (1 if prior_f > 0 else 0) + (2 if prior_pp > 0 else 0)
    p = p0.copy()
    R = R0.copy()
    for _ in range(iterations):
        res, J = _pinhole_system(q, r, R, sig, p, aspect, cx0, cy0, fit_pp)
        wts = _huber(res, huber_k, adaptive, min_scale)
        n = res.shape[0]
        A = np.zeros((n + n_prior, nk))
        b = np.empty(n + n_prior)
        for i in range(n):
            sw = np.sqrt(wts[i // 2])
            b[i] = res[i] * sw
            for jj in range(nk):
                A[i, jj] = J[i, cols[jj]] * sw
        row = n
        if prior_f > 0:
            A[row, 0] = 1.0 / prior_f
            b[row] = (p[0] - p0[0]) / prior_f
            row += 1
        if prior_pp > 0:
            for kk in range(2):
                A[row, i0 + kk] = 1.0 / prior_pp
                b[row] = (p[1 + kk] - p0[1 + kk]) / prior_pp
                row += 1
        # column-scaled normal equations (frame_fit._gauss_newton_step)
        scale = np.empty(nk)
        for jj in range(nk):
            s2 = 0.0
            for i in range(n + n_prior):
                s2 += A[i, jj] * A[i, jj]
            scale[jj] = np.sqrt(s2) if s2 != 0.0 else 1.0
        As = A / scale
        N = As.T @ As
        g = As.T @ b
        try:
            x = np.linalg.solve(N, g)
        except Exception:  # noqa: BLE001 - a singular matrix: the numpy loop handles it
            return IRLS_SINGULAR
        step = np.zeros(P + 3)
        for jj in range(nk):
            step[cols[jj]] = -x[jj] / scale[jj]
        dp = 0.0
        for c in range(P):
            p[c] += step[c]
            dp = max(dp, abs(step[c]))
        w0 = step[P]
        w1 = step[P + 1]
        w2 = step[P + 2]
        th = np.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        if th == 0.0:
            sa = 1.0
            sb = 0.5
        else:
            h = 0.5 * th
            sa = np.sin(th) / th
            sb = 0.5 * (np.sin(h) / h) ** 2
        K = np.zeros((3, 3))
        K[0, 1] = -w2
        K[0, 2] = w1
        K[1, 2] = -w0
        K[1, 0] = w2
        K[2, 0] = -w1
        K[2, 1] = w0
        E = np.eye(3) + sa * K + sb * (K @ K)
        R = E @ R
        if dp < tol_p and th < tol_w:
            break
    p_out[:] = p
    R_out[:, :] = R
    return IRLS_DONE


@njit(cache=True, nogil=True)
def _pinhole_final(
    q,
    r,
    R,
    sig,
    p,
    aspect,
    cx0,
    cy0,
    fit_pp,
    keep,
    prior_pp,
    prior_f,
    huber_k,
    adaptive,
    min_scale,
    res_out,
    wts_out,
    cov_out,
):
    """What ``fit_frame_model`` computes at its solution for a pinhole camera, compiled.

    Writes the whitened residuals (2M,) into ``res_out``, the Huber weights (M,) into ``wts_out``
    and the unscaled covariance ``(JᵀJ)⁺`` of the kept columns (the weighted Jacobian with the prior
    rows, through unit-norm columns, symmetrised: ``frame_fit._covariance``) into ``cov_out``;
    returns χ² of the weighted residuals (prior terms excluded). Arguments as :func:`_irls_pinhole`.
    """
    res, J = _pinhole_system(q, r, R, sig, p, aspect, cx0, cy0, fit_pp)
    wts = _huber(res, huber_k, adaptive, min_scale)
    cols = np.flatnonzero(keep)
    nk = cols.shape[0]
    i0 = 1 if keep[0] else 0
    n = res.shape[0]
    n_prior = (1 if prior_f > 0 else 0) + (2 if prior_pp > 0 else 0)
    A = np.zeros((n + n_prior, nk))
    chi2 = 0.0
    for i in range(n):
        sw = np.sqrt(wts[i // 2])
        chi2 += (res[i] * sw) ** 2
        for jj in range(nk):
            A[i, jj] = J[i, cols[jj]] * sw
    row = n
    if prior_f > 0:
        A[row, 0] = 1.0 / prior_f
        row += 1
    if prior_pp > 0:
        for kk in range(2):
            A[row, i0 + kk] = 1.0 / prior_pp
            row += 1
    col = np.empty(nk)
    for jj in range(nk):
        s2 = 0.0
        for i in range(n + n_prior):
            s2 += A[i, jj] * A[i, jj]
        col[jj] = np.sqrt(s2) if s2 != 0.0 else 1.0
    As = A / col
    C = np.linalg.pinv(As.T @ As)
    for a in range(nk):
        for b in range(nk):
            C[a, b] /= col[a] * col[b]
    res_out[:] = res
    wts_out[:] = wts
    for a in range(nk):
        for b in range(nk):
            cov_out[a, b] = 0.5 * (C[a, b] + C[b, a])
    return chi2


@njit(cache=True, nogil=True)
def _fit_pinhole(
    q,
    r,
    R0,
    sig,
    p0,
    aspect,
    cx0,
    cy0,
    fit_pp,
    keep,
    prior_pp,
    prior_f,
    huber_k,
    adaptive,
    min_scale,
    iterations,
    tol_p,
    tol_w,
    p_out,
    R_out,
    res_out,
    wts_out,
    cov_out,
):
    """:func:`_irls_pinhole`, then :func:`_pinhole_final` at its solution, in one call (a call of a compiled
    function with some twenty arguments costs ~10 µs of conversions). Returns ``(status, χ²)``; χ² is NaN and
    the final outputs are left as they are when the status is not :data:`IRLS_DONE`."""
    status = _irls_pinhole(
        q,
        r,
        R0,
        sig,
        p0,
        aspect,
        cx0,
        cy0,
        fit_pp,
        keep,
        prior_pp,
        prior_f,
        huber_k,
        adaptive,
        min_scale,
        iterations,
        tol_p,
        tol_w,
        p_out,
        R_out,
    )
    if status != IRLS_DONE:
        return status, np.nan
    chi2 = _pinhole_final(
        q,
        r,
        R_out,
        sig,
        p_out,
        aspect,
        cx0,
        cy0,
        fit_pp,
        keep,
        prior_pp,
        prior_f,
        huber_k,
        adaptive,
        min_scale,
        res_out,
        wts_out,
        cov_out,
    )
    return status, chi2


#: further outcome codes of :func:`_fit_frame_pinhole`: inputs ``fit_frame_model`` refuses (it raises)
FIT_NOT_FINITE, FIT_BEHIND, FIT_BAD_SIGMA = 2, 3, 4
#: ``rescale`` of ``fit_frame_model`` as :func:`_fit_frame_pinhole` takes it
RESCALE_UP, RESCALE_BOTH, RESCALE_SHRINK = 0, 1, 2
RESCALE_CODES = {"up": RESCALE_UP, "both": RESCALE_BOTH, "shrink": RESCALE_SHRINK}


@njit(cache=True, nogil=True)
def _checked_frame(q, r, R, sig, r_out, R_out):
    """``frame_fit._normalised``'s arithmetic and ``fit_frame_model``'s σ check: finite pixels, vectors
    and rotation, the vectors to unit norm into ``r_out``, the nearest rotation ``U Vᵀ`` into ``R_out``,
    no star behind the camera, every σ finite and > 0. Returns :data:`IRLS_DONE` or the first failure's
    code (:data:`FIT_NOT_FINITE`, :data:`FIT_BEHIND`, :data:`FIT_BAD_SIGMA`)."""
    m = q.shape[0]
    for i in range(m):
        if not (np.isfinite(q[i, 0]) and np.isfinite(q[i, 1])):
            return FIT_NOT_FINITE
    for i in range(m):
        for k in range(3):
            if not np.isfinite(r[i, k]):
                return FIT_NOT_FINITE
    for i in range(3):
        for k in range(3):
            if not np.isfinite(R[i, k]):
                return FIT_NOT_FINITE
    for i in range(m):
        n = np.sqrt(r[i, 0] * r[i, 0] + r[i, 1] * r[i, 1] + r[i, 2] * r[i, 2])
        for k in range(3):
            r_out[i, k] = r[i, k] / n
    U, _, Vt = np.linalg.svd(R)
    R_out[:, :] = U @ Vt
    for i in range(m):
        if r_out[i, 0] * R_out[2, 0] + r_out[i, 1] * R_out[2, 1] + r_out[i, 2] * R_out[2, 2] <= 0.0:
            return FIT_BEHIND
    for i in range(m):
        if not (np.isfinite(sig[i]) and sig[i] > 0.0):
            return FIT_BAD_SIGMA
    return IRLS_DONE


@njit(cache=True, nogil=True)
def _fit_frame_pinhole(  # noqa: C901
    q,
    r,
    R_init,
    sig,
    p0,
    aspect,
    cx0,
    cy0,
    fit_pp,
    keep,
    prior_pp,
    prior_f,
    huber_k,
    adaptive,
    min_scale,
    iterations,
    tol_p,
    tol_w,
    rescale,
    shrink_dof,
    r_out,
    R0_out,
    p_out,
    R_out,
    res_out,
    wts_out,
    cov_out,
    stats_out,
):
    """``fit_frame_model`` for a pinhole camera in one call: :func:`_checked_frame`, :func:`_fit_pinhole`,
    then the degrees of freedom, the covariance's scale (``rescale``: :data:`RESCALE_UP`, ``_BOTH`` or
    ``_SHRINK`` with ``shrink_dof`` prior degrees of freedom) applied to ``cov_out``, and the RMS pixel
    residual, the same operations in the same order. Writes ``stats_out`` = (χ², scale, rms px, dof).
    Returns :data:`IRLS_DONE`, a refusal of :func:`_checked_frame` (nothing fitted), or
    :data:`IRLS_SINGULAR` (``r_out`` and ``R0_out`` hold the checked inputs for the numpy loop)."""
    code = _checked_frame(q, r, R_init, sig, r_out, R0_out)
    if code != IRLS_DONE:
        return code
    status, chi2 = _fit_pinhole(
        q,
        r_out,
        R0_out,
        sig,
        p0,
        aspect,
        cx0,
        cy0,
        fit_pp,
        keep,
        prior_pp,
        prior_f,
        huber_k,
        adaptive,
        min_scale,
        iterations,
        tol_p,
        tol_w,
        p_out,
        R_out,
        res_out,
        wts_out,
        cov_out,
    )
    if status != IRLS_DONE:
        return status
    m = q.shape[0]
    nk = 0
    for c in range(keep.shape[0]):
        if keep[c]:
            nk += 1
    dof = max(2 * m - nk, 1)
    scale = np.sqrt(chi2 / dof)
    if rescale == RESCALE_UP:
        if not scale > 1.0:  # max(1.0, scale), as Python takes it
            scale = 1.0
    elif rescale == RESCALE_SHRINK:
        scale = np.sqrt((chi2 + shrink_dof) / (dof + shrink_dof))
    s2 = scale * scale
    for a in range(nk):
        for b in range(nk):
            cov_out[a, b] *= s2
    d2 = np.empty(m)
    for i in range(m):
        dx = res_out[2 * i] * sig[i]
        dy = res_out[2 * i + 1] * sig[i]
        d2[i] = dx * dx + dy * dy
    stats_out[0] = chi2
    stats_out[1] = scale
    stats_out[2] = np.sqrt(_pairwise_sum(d2, 0, m) / m)
    stats_out[3] = dof
    return IRLS_DONE


@njit(cache=True, nogil=True)
def _fit_camera_pinhole(
    q,
    r,
    R_init,
    sig,
    p0,
    aspect,
    cx0,
    cy0,
    fit_pp,
    keep,
    prior_pp,
    prior_f,
    huber_k,
    adaptive,
    min_scale,
    iterations,
    tol_p,
    tol_w,
    r_out,
    R0_out,
    p_out,
    R_out,
):
    """``fit_frame`` for a pinhole camera in one call: :func:`_checked_frame`, :func:`_irls_pinhole`, then the
    mean square of the whitened residuals at the solution as ``fit_frame`` takes it (``r @ Rᵀ``, mrcal's
    projection ``x · (1/z) · fx + cx``, ``(q' − q) · (1/σ)``, numpy's pairwise sum of the 2M squares over 2M).
    Returns ``(status, mean square)``: :data:`IRLS_DONE`, a refusal of :func:`_checked_frame`, or
    :data:`IRLS_SINGULAR` (the numpy loop then runs); the mean square is NaN unless done."""
    code = _checked_frame(q, r, R_init, sig, r_out, R0_out)
    if code != IRLS_DONE:
        return code, np.nan
    status = _irls_pinhole(
        q,
        r_out,
        R0_out,
        sig,
        p0,
        aspect,
        cx0,
        cy0,
        fit_pp,
        keep,
        prior_pp,
        prior_f,
        huber_k,
        adaptive,
        min_scale,
        iterations,
        tol_p,
        tol_w,
        p_out,
        R_out,
    )
    if status != IRLS_DONE:
        return status, np.nan
    m = q.shape[0]
    fx = p_out[0]
    fy = p_out[0] * aspect
    cx = p_out[1] if fit_pp else cx0
    cy = p_out[2] if fit_pp else cy0
    v = r_out @ R_out.T
    sq = np.empty(2 * m)
    for i in range(m):
        w = 1.0 / sig[i]
        inv_z = 1.0 / v[i, 2]
        ex = (v[i, 0] * inv_z * fx + cx - q[i, 0]) * w
        ey = (v[i, 1] * inv_z * fy + cy - q[i, 1]) * w
        sq[2 * i] = ex * ex
        sq[2 * i + 1] = ey * ey
    return IRLS_DONE, _pairwise_sum(sq, 0, 2 * m) / (2 * m)
