"""Compiled (numba) kernels of the ambiguity audit (issue 13): the k nearest catalogue stars in one pass,
and which identified stars a nearer deep star competes for (:func:`_competitors`).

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
from startrack.identify.verify_kernels import _pairwise_sum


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
            _place_by_distance(w, a, v, row[a, t], row[a, t], t, d_out, j_out)
    return count


@njit(cache=True, nogil=True, inline="always")
def _place_by_distance(w, a, v, r, label, t, d_out, j_out):
    """Put the chord distance ``sqrt(dx² + dy² + dz²)`` of ``w[a]`` and ``v[r]`` (as ``np.linalg.norm``) in
    ``d_out[a, :t + 1]``, sorted so far over ``:t``, after those it does not undercut (a stable insertion),
    with ``label`` beside it in ``j_out``."""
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
    j_out[a, s] = label


@njit(cache=True, nogil=True)
def _mean_sq_sum(a):
    """``np.sum(a**2)`` of a 1-D array, in numpy's pairwise order
    (:func:`startrack.identify.verify_kernels._pairwise_sum`)."""
    return _pairwise_sum(a * a, 0, a.size)


@njit(cache=True, nogil=True)
def _competitors(w, assigned, hip, deep_hip, deep_mag, m_assigned, flux, sigma_rad, phot_margin_mag, d, j):
    """Which identified stars a deeper catalogue star competes for (the audit's first test).

    See :func:`startrack.identify.audit.audit_identifications`. ``w`` (M, 3) the observed directions
    in ICRS, ``assigned`` (M, 3) their assigned stars' vectors, ``hip`` (M,) their HIP numbers,
    ``m_assigned`` (M,) magnitudes; ``deep_*`` the deeper catalogue; ``flux`` (M,) or empty (no
    photometry); ``d``, ``j`` (M, 3) the three nearest deep stars of each direction
    (:func:`startrack.identify.audit.nearest_stars`). Returns (M,) bool: another deep star lies closer
    than the assigned one plus the margin (twice the residual RMS, at least σ) and the photometry does
    not keep the assignment. The same formulas and order of operations as
    :func:`startrack.identify.audit.competitors_numpy`, the reference it is tested against.
    """
    n = w.shape[0]
    d_assigned = np.empty(n)
    for i in range(n):
        dx, dy, dz = w[i, 0] - assigned[i, 0], w[i, 1] - assigned[i, 1], w[i, 2] - assigned[i, 2]
        d_assigned[i] = np.sqrt(dx * dx + dy * dy + dz * dz)
    margin = 2.0 * max(np.sqrt(_mean_sq_sum(d_assigned) / n), sigma_rad)
    k = d.shape[1]
    closer = np.zeros((n, k), np.bool_)
    for i in range(n):
        for t in range(k):
            closer[i, t] = deep_hip[j[i, t]] != hip[i] and d[i, t] < d_assigned[i] + margin
    if flux.size:
        _photometry_keeps(closer, m_assigned, flux, deep_mag, j, phot_margin_mag)
    out = np.zeros(n, np.bool_)
    for i in range(n):
        for t in range(k):
            out[i] = out[i] or closer[i, t]
    return out


@njit(cache=True, nogil=True)
def _photometry_keeps(closer, m_assigned, flux, deep_mag, j, phot_margin_mag):
    """Clear ``closer[i, t]`` (in place) where star i's magnitude on the identified stars' zero point is
    nearer its assigned star's than the competitor's by more than ``phot_margin_mag`` (at least three
    positive fluxes, not all equal)."""
    n, k = closer.shape
    n_good = 0
    f_lo, f_hi = np.inf, -np.inf
    for i in range(n):
        if flux[i] > 0:
            n_good += 1
            f_lo, f_hi = min(f_lo, flux[i]), max(f_hi, flux[i])
    if n_good < 3 or not f_hi > f_lo:
        return
    m_inst = np.full(n, np.nan)
    diff = np.empty(n_good)
    g = 0
    for i in range(n):
        if flux[i] > 0:
            m_inst[i] = -2.5 * np.log10(flux[i])
            diff[g] = m_assigned[i] - m_inst[i]
            g += 1
    finite = diff[~np.isnan(diff)]  # np.nanmedian's: the median of the values that are not NaN
    zero = np.median(finite) if finite.size else np.nan
    for i in range(n):
        m_obs = m_inst[i] + zero
        if not np.isfinite(m_obs):
            continue
        keep_at = abs(m_obs - m_assigned[i]) + phot_margin_mag
        for t in range(k):
            if keep_at < abs(m_obs - deep_mag[j[i, t]]):
                closer[i, t] = False


@njit(cache=True, nogil=True)
def _loo_max_px(q, p):
    """The largest of :func:`startrack.identify.audit.loo_residuals_px` (px) of centroids ``q`` (N, 2) and their
    predictions ``p`` (N, 2): the similarity ``q ≈ a p + b`` (complex ``a``) fitted to all, each residual
    over ``1 - h``. By real components, in the numpy version's order of terms (its complex sums' pairing
    aside: the last bits may differ, which only a residual within ~1e-13 px of a threshold would show)."""
    n = q.shape[0]
    qmx = qmy = pmx = pmy = 0.0
    for i in range(n):
        qmx += q[i, 0]
        qmy += q[i, 1]
        pmx += p[i, 0]
        pmy += p[i, 1]
    qmx, qmy, pmx, pmy = qmx / n, qmy / n, pmx / n, pmy / n
    var = 0.0
    ar = ai = 0.0
    for i in range(n):
        dx, dy = p[i, 0] - pmx, p[i, 1] - pmy
        var += dx * dx + dy * dy
        ux, uy = q[i, 0] - qmx, q[i, 1] - qmy
        ar += ux * dx + uy * dy  # (u)(conj d), real part
        ai += uy * dx - ux * dy
    var = max(var, 1e-300)
    ar, ai = ar / var, ai / var
    worst = 0.0
    for i in range(n):
        dx, dy = p[i, 0] - pmx, p[i, 1] - pmy
        h = 1.0 / n + (dx * dx + dy * dy) / var
        rx = q[i, 0] - qmx - (ar * dx - ai * dy)
        ry = q[i, 1] - qmy - (ar * dy + ai * dx)
        worst = max(worst, np.hypot(rx, ry) / max(1.0 - h, 1e-12))
    return worst
