"""Compiled pre-check of the robust NDSIA's hypotheses (:mod:`startrack.identify.robust`, step 2).

:func:`_precheck` keeps the (kernel triangle, vertex order, database candidate) triples
whose catalogue triangle has the observed handedness and whose three sides share one focal
scale with the observed sides within the stated focal uncertainty; its loop
(:func:`_precheck_kernel`) is compiled with numba and tests squared chords first, so that
most candidates are rejected before any arctangent.
"""

from __future__ import annotations

import numpy as np

from startrack.compiled import njit
from startrack.identify.ndkv_kernels import _window_sizes
from startrack.identify.triangle_kernels import cosines_and_det


@njit(cache=True, nogil=True)
def _side_rad(v, i, j):
    """Angle (rad) between rows ``i`` and ``j`` of the unit vectors ``v``.

    By the formula of :func:`startrack.identify.robust_verify._sides`.
    """
    cx = v[i, 1] * v[j, 2] - v[i, 2] * v[j, 1]
    cy = v[i, 2] * v[j, 0] - v[i, 0] * v[j, 2]
    cz = v[i, 0] * v[j, 1] - v[i, 1] * v[j, 0]
    return np.arctan2(np.sqrt(cx * cx + cy * cy + cz * cz), v[i, 0] * v[j, 0] + v[i, 1] * v[j, 1] + v[i, 2] * v[j, 2])


@njit(cache=True, nogil=True, inline="always")
def _ratio_ok(so, cs, side_tol, ff):
    """One side: ratio observed / catalogue (``cs`` rad) within ``ff`` plus the side's noise."""
    return abs(so / max(cs, 1e-12) - 1) <= ff + side_tol / max(cs, 1e-9)


@njit(cache=True, nogil=True)
def _common_scale(s0, s1, s2, vec, i0, i1, i2, side_tol, ff):
    """The common-scale test of catalogue triangle ``(i0, i1, i2)`` against the observed sides ``s0, s1, s2``.

    Each side ratio within ``ff`` plus its noise, side by side (most candidates fail
    on the first, so the other sides are rarely computed), then their spread.
    """
    c0 = _side_rad(vec, i0, i1)
    if not _ratio_ok(s0, c0, side_tol, ff):
        return False
    c1 = _side_rad(vec, i0, i2)
    if not _ratio_ok(s1, c1, side_tol, ff):
        return False
    c2 = _side_rad(vec, i1, i2)
    if not _ratio_ok(s2, c2, side_tol, ff):
        return False
    r0, r1, r2 = s0 / max(c0, 1e-12), s1 / max(c1, 1e-12), s2 / max(c2, 1e-12)
    tmax = max(max(side_tol / max(c0, 1e-9), side_tol / max(c1, 1e-9)), side_tol / max(c2, 1e-9))
    return max(max(r0, r1), r2) - min(min(r0, r1), r2) <= 2 * tmax + 0.1 * ff


def _precheck(starts, rows, stars, vec, use, hand_obs, sides_obs, side_tol: float, ff: float, box=None):
    """Hypotheses of a batch: the (triangle, vertex order, candidate) triples that pass the pre-checks.

    Candidates ``starts[t]:starts[t + 1]`` (database rows ``rows``) belong to kernel
    triangle ``t``; for each of its vertex orders ``k`` with ``use[t, k]`` (identity
    first), the candidates whose catalogue triangle has the handedness ``hand_obs[t, k]``
    and whose sides share one focal scale with ``sides_obs[t, k]`` (rad; see
    :func:`_common_scale`). Returns ``(t, k, c)`` arrays, in that order.

    A side passes only if its angle lies in ``[(s - T) / (1 + ff), (s + T) / (1 - ff)]``
    (``s`` the observed side, ``T = side_tol``); that interval as squared chords, widened
    by 1e-7 (far beyond rounding), rejects most candidates before any arctangent.

    ``box``: ``(angles (C, 3), a_sorted (T, 3), eps (T,), max_candidates)``, the k-vector's candidates
    straight from its query: a triangle with more than ``max_candidates`` is skipped and a candidate
    passes only within the L2 ball of Eq. 1, ``|angles - a_sorted[t]| < eps[t] · √3`` (numpy's
    ``sqrt(d0 * d0 + d1 * d1 + d2 * d2)``, the same arithmetic); None: every candidate.
    """
    if box is None:
        ang, a_sorted = np.zeros((rows.shape[0], 3)), np.zeros((starts.shape[0] - 1, 3))
        eps_l2, max_candidates = np.full(starts.shape[0] - 1, np.inf), np.iinfo(np.int64).max
    else:
        ang, a_sorted, eps, max_candidates = box
        eps_l2 = np.asarray(eps, float) * np.sqrt(3)
    lo = np.clip((sides_obs - side_tol) / (1 + ff), 0.0, np.pi)
    hi = np.clip((sides_obs + side_tol) / (1 - ff), 0.0, np.pi) if ff < 1 else np.full_like(sides_obs, np.pi)
    chord2_lo = (2 * np.sin(lo / 2)) ** 2 * (1 - 1e-7)
    chord2_hi = np.where(hi >= np.pi, np.inf, (2 * np.sin(hi / 2)) ** 2 * (1 + 1e-7))
    return _precheck_kernel(
        np.ascontiguousarray(starts, np.int64),
        rows,
        np.ascontiguousarray(ang, float),
        np.ascontiguousarray(a_sorted, float),
        np.ascontiguousarray(eps_l2),
        int(max_candidates),
        stars,
        vec,
        use,
        hand_obs,
        np.ascontiguousarray(sides_obs),
        np.ascontiguousarray(chord2_lo),
        np.ascontiguousarray(chord2_hi),
        side_tol,
        ff,
    )


@njit(cache=True, nogil=True)
def _precheck_kernel(
    starts,
    rows,
    ang,
    a_sorted,
    eps_l2,
    max_candidates,
    stars,
    vec,
    use,
    hand_obs,
    sides_obs,
    chord2_lo,
    chord2_hi,
    side_tol,
    ff,
):
    """The loop of :func:`_precheck`: the L2 ball of each candidate once, then one pass over the candidates'
    stars per vertex order.

    Measured on feb16 frames: ~150 ns per candidate in numpy (gathers of (C, 3, 3)
    temporaries), most of it avoided here by testing the chords first.
    """
    n = rows.shape[0]
    # room for every (triangle, order, candidate) tried: output arrays that never grow (a reassigned
    # output array in the loop made the whole loop 1.6 times slower)
    room = 0
    for t in range(starts.shape[0] - 1):
        if starts[t + 1] - starts[t] <= max_candidates:
            room += (int(use[t, 0]) + int(use[t, 1]) + int(use[t, 2])) * (starts[t + 1] - starts[t])
    out_t = np.empty(room, np.int64)
    out_k = np.empty(room, np.int64)
    out_c = np.empty(room, np.int64)
    inside = np.empty(n, np.bool_)
    m = 0
    for t in range(starts.shape[0] - 1):
        if starts[t + 1] - starts[t] > max_candidates:
            continue
        for c in range(starts[t], starts[t + 1]):  # as numpy: sqrt(d0 * d0 + d1 * d1 + d2 * d2) < eps · √3
            d0, d1, d2 = ang[c, 0] - a_sorted[t, 0], ang[c, 1] - a_sorted[t, 1], ang[c, 2] - a_sorted[t, 2]
            inside[c] = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2) < eps_l2[t]
        for k in range(3):
            if not use[t, k]:
                continue
            lo0, lo1, lo2 = chord2_lo[t, k, 0], chord2_lo[t, k, 1], chord2_lo[t, k, 2]
            hi0, hi1, hi2 = chord2_hi[t, k, 0], chord2_hi[t, k, 1], chord2_hi[t, k, 2]
            for c in range(starts[t], starts[t + 1]):
                if not inside[c]:
                    continue
                r = rows[c]
                i0, i1, i2 = stars[r, 0], stars[r, 1], stars[r, 2]
                ax, ay, az = vec[i0, 0], vec[i0, 1], vec[i0, 2]
                bx, by, bz = vec[i1, 0], vec[i1, 1], vec[i1, 2]
                cx, cy, cz = vec[i2, 0], vec[i2, 1], vec[i2, 2]
                # the squared chords of sides 0-1, 0-2, 1-2 within their bounds (a necessary condition),
                # written out: helper calls per candidate (array arguments) took 1.6 times this loop
                dx, dy, dz = ax - bx, ay - by, az - bz
                if not lo0 <= dx * dx + dy * dy + dz * dz <= hi0:
                    continue
                dx, dy, dz = ax - cx, ay - cy, az - cz
                if not lo1 <= dx * dx + dy * dy + dz * dz <= hi1:
                    continue
                dx, dy, dz = bx - cx, by - cy, bz - cz
                if not lo2 <= dx * dx + dy * dy + dz * dz <= hi2:
                    continue
                det = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
                if (det > 0) != hand_obs[t, k]:
                    continue
                so = sides_obs[t, k]
                if _common_scale(so[0], so[1], so[2], vec, i0, i1, i2, side_tol, ff):
                    out_t[m], out_k[m], out_c[m] = t, k, c
                    m += 1
    return out_t[:m].copy(), out_k[:m].copy(), out_c[:m].copy()


@njit(cache=True, nogil=True)
def angle_boxes(a_sorted, eps):
    """The k-vector boxes ``(lo, hi)`` (M, 3) of sorted angles ``a_sorted`` (M, 3) ± their tolerance ``eps`` (M,)
    (rad): numpy's ``a_sorted ∓ eps[:, None]``."""
    m = a_sorted.shape[0]
    lo = np.empty((m, 3))
    hi = np.empty((m, 3))
    for q in range(m):
        for p in range(3):
            lo[q, p] = a_sorted[q, p] - eps[q]
            hi[q, p] = a_sorted[q, p] + eps[q]
    return lo, hi


@njit(cache=True, nogil=True, inline="always")
def _sorted_vertex_angles(x0, y0, x1, y1, x2, y2):
    """Sorted dihedral angles (rad) of the triangle of tangent-plane points ``(x_i, y_i)``.

    The formulas and operation order of :func:`startrack.identify.tolerance._angles_from_tangent`.
    """
    n0 = np.sqrt(x0 * x0 + y0 * y0 + 1.0)
    n1 = np.sqrt(x1 * x1 + y1 * y1 + 1.0)
    n2 = np.sqrt(x2 * x2 + y2 * y2 + 1.0)
    ax, ay, az = x0 / n0, y0 / n0, 1.0 / n0
    bx, by, bz = x1 / n1, y1 / n1, 1.0 / n1
    cx, cy, cz = x2 / n2, y2 / n2, 1.0 / n2
    cos_a = bx * cx + by * cy + bz * cz
    cos_b = ax * cx + ay * cy + az * cz
    cos_c = ax * bx + ay * by + az * bz
    s = abs(ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx))
    a0 = np.arctan2(s, cos_a - cos_b * cos_c)
    a1 = np.arctan2(s, cos_b - cos_a * cos_c)
    a2 = np.arctan2(s, cos_c - cos_a * cos_b)
    lo, hi = min(a0, a1), max(a0, a1)
    return min(lo, a2), max(lo, min(hi, a2)), max(hi, a2)


@njit(cache=True, nogil=True)
def _angles_and_jacobian(t, q, u, du, cr, jac):
    """Sorted dihedral angles of triangle ``q`` of the tangent-plane vertices ``t`` (M, 3, 2) and their exact
    derivatives: ``jac[i, 2 k + a]`` = d(sorted angle ``i``) / d(coordinate ``a`` of vertex ``k``), rad/rad.

    The angles by the formulas and operation order of :func:`_sorted_vertex_angles` (the same values: the
    cosines and triple product by :func:`startrack.identify.triangle_kernels.cosines_and_det`); their
    derivatives by the chain rule through the unit vectors, the cosines, the triple product and
    ``atan2`` (d atan2(s, c) = (c ds - s dc) / (s² + c²)), so that no angle is computed twice. ``u`` (3, 3),
    ``du`` (3, 2, 3) and ``cr`` (3, 3) are scratch: the unit vectors, their derivatives, the cross products
    of the other two vertices. A sorted angle takes the derivative of the angle at its place in the sort.
    """
    for k in range(3):
        x, y = t[q, k, 0], t[q, k, 1]
        n = np.sqrt(x * x + y * y + 1.0)
        ux, uy, uz = x / n, y / n, 1.0 / n
        u[k, 0], u[k, 1], u[k, 2] = ux, uy, uz
        # d(p / |p|) / dx = (e_x - u u_x) / |p| for p = (x, y, 1); likewise y
        du[k, 0, 0], du[k, 0, 1], du[k, 0, 2] = (1.0 - ux * ux) / n, -uy * ux / n, -uz * ux / n
        du[k, 1, 0], du[k, 1, 1], du[k, 1, 2] = -ux * uy / n, (1.0 - uy * uy) / n, -uz * uy / n
    for k in range(3):  # cr[k] = u[k + 1] x u[k + 2]: the triple product's gradient in u[k]
        i, j = (k + 1) % 3, (k + 2) % 3
        cr[k, 0] = u[i, 1] * u[j, 2] - u[i, 2] * u[j, 1]
        cr[k, 1] = u[i, 2] * u[j, 0] - u[i, 0] * u[j, 2]
        cr[k, 2] = u[i, 0] * u[j, 1] - u[i, 1] * u[j, 0]
    cos_a, cos_b, cos_c, triple = cosines_and_det(u, 0, 1, 2)  # the triple product is u[0] · cr[0]
    sign = 1.0 if triple >= 0 else -1.0
    s = abs(triple)
    c0, c1, c2 = cos_a - cos_b * cos_c, cos_b - cos_a * cos_c, cos_c - cos_a * cos_b
    a0, a1, a2 = np.arctan2(s, c0), np.arctan2(s, c1), np.arctan2(s, c2)
    # the place of each angle in the sort of _sorted_vertex_angles (min, middle, max)
    i_lo, i_hi = (0, 1) if a0 <= a1 else (1, 0)
    lo, hi = min(a0, a1), max(a0, a1)
    if a2 < lo:
        p0, p1, p2 = 2, i_lo, i_hi
    elif a2 < hi:
        p0, p1, p2 = i_lo, 2, i_hi
    else:
        p0, p1, p2 = i_lo, i_hi, 2
    d0, d1, d2 = s * s + c0 * c0, s * s + c1 * c1, s * s + c2 * c2
    for k in range(3):
        for ax in range(2):
            g = du[k, ax]
            # of the three cosines only the two with vertex k move; u[k]'s partner in each is the other vertex
            dca = 0.0 if k == 0 else g[0] * u[3 - k, 0] + g[1] * u[3 - k, 1] + g[2] * u[3 - k, 2]
            dcb = 0.0 if k == 1 else g[0] * u[2 - k, 0] + g[1] * u[2 - k, 1] + g[2] * u[2 - k, 2]
            dcc = 0.0 if k == 2 else g[0] * u[1 - k, 0] + g[1] * u[1 - k, 1] + g[2] * u[1 - k, 2]
            ds = sign * (g[0] * cr[k, 0] + g[1] * cr[k, 1] + g[2] * cr[k, 2])
            e0 = (c0 * ds - s * (dca - dcb * cos_c - cos_b * dcc)) / d0 if d0 > 0 else 0.0
            e1 = (c1 * ds - s * (dcb - dca * cos_c - cos_a * dcc)) / d1 if d1 > 0 else 0.0
            e2 = (c2 * ds - s * (dcc - dca * cos_b - cos_a * dcb)) / d2 if d2 > 0 else 0.0
            col = 2 * k + ax
            for r, p in enumerate((p0, p1, p2)):
                jac[r, col] = e0 if p == 0 else (e1 if p == 1 else e2)
    return min(lo, a2), max(lo, min(hi, a2)), max(hi, a2)


@njit(cache=True, nogil=True)
def _propagated_eps(t, n_sigma_sig, ff, oa, floor):
    """The tolerance of :func:`startrack.identify.tolerance.propagated_epsilon` per triangle (M,), rad.

    ``t`` (M, 3, 2) tangent-plane vertices; ``n_sigma_sig`` = n_sigma · σ (rad); ``ff`` the
    focal fraction, ``oa`` the optical-axis angle (0 disables either). Per sorted angle: the
    noise through its exact Jacobian (:func:`_angles_and_jacobian`), the larger change of the two
    focal scales (computed), the optical axis through the Jacobian of a shift of every vertex.
    """
    m = t.shape[0]
    out = np.empty(m)
    u, du, cr, jac = np.empty((3, 3)), np.empty((3, 2, 3)), np.empty((3, 3)), np.empty((3, 6))
    e = np.empty(3)
    for q in range(m):
        b0, b1, b2 = _angles_and_jacobian(t, q, u, du, cr, jac)
        for r in range(3):
            var = 0.0
            for c in range(6):
                var += jac[r, c] * jac[r, c]
            e[r] = n_sigma_sig * np.sqrt(var)
            if oa > 0:
                e[r] += oa * np.hypot(jac[r, 0] + jac[r, 2] + jac[r, 4], jac[r, 1] + jac[r, 3] + jac[r, 5])
        if ff > 0:
            x0, y0, x1, y1, x2, y2 = t[q, 0, 0], t[q, 0, 1], t[q, 1, 0], t[q, 1, 1], t[q, 2, 0], t[q, 2, 1]
            v, w = 1 + ff, 1 - ff
            a0, a1, a2 = _sorted_vertex_angles(x0 / v, y0 / v, x1 / v, y1 / v, x2 / v, y2 / v)
            c0, c1, c2 = _sorted_vertex_angles(x0 / w, y0 / w, x1 / w, y1 / w, x2 / w, y2 / w)
            e[0] += max(abs(a0 - b0), abs(c0 - b0))
            e[1] += max(abs(a1 - b1), abs(c1 - b1))
            e[2] += max(abs(a2 - b2), abs(c2 - b2))
        out[q] = max(max(max(e[0], e[1]), e[2]), floor)
    return out


@njit(cache=True, nogil=True, inline="always")
def _unit_of_tangent(x, y):
    """``(x, y, 1) / |(x, y, 1)|`` (the formula of :func:`startrack.identify.robust_verify._from_tangent`)."""
    n = np.sqrt(x * x + y * y + 1.0)
    return x / n, y / n, 1.0 / n


@njit(cache=True, nogil=True)
def _screen_kernel(t_obs, t3, r3, cat, z_order, z_sorted, focal_fraction, sigma, n_sigma, oa):
    """The counts of :meth:`startrack.identify.robust_verify._Verifier.screen`, one hypothesis at a time.

    ``t_obs`` (N, 2) observed tangent coordinates, ``t3`` (H, 3, 2) and ``r3`` (H, 3, 3) the
    hypotheses' observed and catalogue triangles, ``cat`` (M, 3) the verification catalogue,
    ``z_order`` (M,) its rows by ascending z and ``z_sorted`` (M,) their z.
    Per hypothesis: the focal scale from the sides, the three-star attitude (SVD), each
    observation rotated into ICRS and counted when a catalogue star lies within its
    tolerance (chord). Only catalogue stars near the hypothesis' boresight can be that
    close: the others are skipped by one dot product each, and only those in the boresight's
    band of declination (:func:`_z_band`, a superset of the stars that pass that dot product)
    are read. A count does not depend on the order the stars are tried in.
    """
    h_n = t3.shape[0]
    n = t_obs.shape[0]
    counts = np.zeros(h_n, np.int64)
    v3 = np.empty((3, 3))
    w = np.empty((n, 3))
    tol = np.empty(n)
    near = np.empty(cat.shape[0], np.int64)
    for h in range(h_n):
        for k in range(3):
            v3[k, 0], v3[k, 1], v3[k, 2] = _unit_of_tangent(t3[h, k, 0], t3[h, k, 1])
        c0, c1, c2 = _side_rad(r3[h], 0, 1), _side_rad(r3[h], 0, 2), _side_rad(r3[h], 1, 2)
        o0, o1, o2 = _side_rad(v3, 0, 1), _side_rad(v3, 0, 2), _side_rad(v3, 1, 2)
        scale = (o0 + o1 + o2) / (c0 + c1 + c2)
        mean_side = max((c0 + c1 + c2) / 3, 1e-6)
        if not abs(scale - 1) <= focal_fraction + 3 * sigma * np.sqrt(2) / mean_side:
            continue
        B = np.zeros((3, 3))
        for k in range(3):
            bx, by, bz = _unit_of_tangent(t3[h, k, 0] / scale, t3[h, k, 1] / scale)
            for j in range(3):
                B[0, j] += bx * r3[h, k, j]
                B[1, j] += by * r3[h, k, j]
                B[2, j] += bz * r3[h, k, j]
        U, _, Vt = np.linalg.svd(B)
        d = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
        for i in range(3):
            U[i, 2] *= d
        R = U @ Vt
        mx = (t3[h, 0, 0] + t3[h, 1, 0] + t3[h, 2, 0]) / 3
        my = (t3[h, 0, 1] + t3[h, 1, 1] + t3[h, 2, 1]) / 3
        tol_max = 0.0
        min_z = _rotate_obs_into(t_obs, scale, R, w)
        for i in range(n):
            dx, dy = t_obs[i, 0] - mx, t_obs[i, 1] - my
            tol[i] = n_sigma * sigma * (1.0 + 2.0 * np.sqrt(dx * dx + dy * dy) / mean_side) + oa * 0.05
            tol_max = max(tol_max, tol[i])
        # a star within the chord tol_max of an observation is within the field's radius plus that
        cos_lim = np.cos(min(np.arccos(min(max(min_z, -1.0), 1.0)) + 2 * tol_max + 1e-6, np.pi))
        m = 0
        b0, b1 = _z_band(z_sorted, R[2, 2], cos_lim)
        for u in range(b0, b1):
            c = z_order[u]
            if cat[c, 0] * R[2, 0] + cat[c, 1] * R[2, 1] + cat[c, 2] * R[2, 2] >= cos_lim:
                near[m] = c
                m += 1
        for i in range(n):
            t2 = tol[i] * tol[i]
            for u in range(m):
                c = near[u]
                dx, dy, dz = w[i, 0] - cat[c, 0], w[i, 1] - cat[c, 1], w[i, 2] - cat[c, 2]
                d2 = dx * dx + dy * dy + dz * dz
                if d2 <= t2 * (1 + 1e-9) and np.sqrt(d2) <= tol[i]:
                    counts[h] += 1
                    break
    return counts


_BAND_SLACK_RAD = 1e-5  # widens a declination band far beyond the rounding of the dot-product test it bounds


@njit(cache=True, nogil=True)
def _z_band(z_sorted, bz, cos_lim):
    """``[start, stop)`` of the ascending catalogue z ``z_sorted`` that can lie within the angle
    ``arccos(cos_lim)`` of a unit boresight of z ``bz``: its declination band, widened by
    :data:`_BAND_SLACK_RAD` (every star with ``c · b >= cos_lim`` is inside; the band only saves reads)."""
    theta = np.arccos(min(max(cos_lim, -1.0), 1.0)) + _BAND_SLACK_RAD
    dec = np.arcsin(min(max(bz, -1.0), 1.0))
    z_lo = -2.0 if dec - theta <= -np.pi / 2 else np.sin(dec - theta)
    z_hi = 2.0 if dec + theta >= np.pi / 2 else np.sin(dec + theta)
    return np.searchsorted(z_sorted, z_lo, side="left"), np.searchsorted(z_sorted, z_hi, side="right")


@njit(cache=True, nogil=True)
def _rotate_obs(t_obs, scale, R):
    """Observations ``t_obs`` (N, 2) at ``scale`` in ICRS (N, 3): ``from_tangent(t / scale) @ R``;
    and the smallest z of their camera-frame unit vectors (the widest angle from the boresight)."""
    w = np.empty((t_obs.shape[0], 3))
    return w, _rotate_obs_into(t_obs, scale, R, w)


@njit(cache=True, nogil=True)
def _rotate_obs_into(t_obs, scale, R, w):
    """:func:`_rotate_obs` into ``w`` (N, 3); returns the smallest z."""
    min_z = 1.0
    for i in range(t_obs.shape[0]):
        bx, by, bz = _unit_of_tangent(t_obs[i, 0] / scale, t_obs[i, 1] / scale)
        min_z = min(min_z, bz)
        for j in range(3):
            w[i, j] = bx * R[0, j] + by * R[1, j] + bz * R[2, j]
    return min_z


@njit(cache=True, nogil=True)
def _match_obs_kernel(t_obs, scale, R, tol, cat):
    """:meth:`startrack.identify.robust_verify._Verifier._match_obs` (the KD-tree's k=2 query by a scan).

    Observations whose nearest catalogue star (chord) is within ``tol`` (N,) and whose
    second nearest is beyond ``2 tol``, keeping only catalogue stars claimed once.
    Only the stars near the boresight can be that close; the rest are skipped.
    Returns ``(obs, rows)``.
    """
    n = t_obs.shape[0]
    w, min_z = _rotate_obs(t_obs, scale, R)
    tol_max = 0.0
    for i in range(n):
        tol_max = max(tol_max, tol[i])
    cos_lim = np.cos(min(np.arccos(min(max(min_z, -1.0), 1.0)) + 2.02 * tol_max + 1e-6, np.pi))
    near = np.empty(cat.shape[0], np.int64)
    m = 0
    for c in range(cat.shape[0]):
        if cat[c, 0] * R[2, 0] + cat[c, 1] * R[2, 1] + cat[c, 2] * R[2, 2] >= cos_lim:
            near[m] = c
            m += 1
    j0 = np.full(n, -1, np.int64)
    ok = np.zeros(n, np.bool_)
    for i in range(n):
        d0 = np.inf
        d1 = np.inf
        for u in range(m):
            c = near[u]
            dx, dy, dz = w[i, 0] - cat[c, 0], w[i, 1] - cat[c, 1], w[i, 2] - cat[c, 2]
            d = np.sqrt(dx * dx + dy * dy + dz * dz)
            if d < d0:
                d1 = d0
                d0 = d
                j0[i] = c
            elif d < d1:
                d1 = d
        ok[i] = d0 <= tol[i] and d1 > 2 * tol[i]
    claimed = np.zeros(cat.shape[0], np.int64)
    for i in range(n):
        if ok[i]:
            claimed[j0[i]] += 1
    k = 0
    for i in range(n):
        ok[i] = ok[i] and claimed[j0[i]] == 1
        k += ok[i]
    obs = np.empty(k, np.int64)
    rows = np.empty(k, np.int64)
    k = 0
    for i in range(n):
        if ok[i]:
            obs[k] = i
            rows[k] = j0[i]
            k += 1
    return obs, rows


@njit(cache=True, nogil=True)
def _match_kernel(t_obs, lo, hi, chord, scale, R, tol, cat):
    """:meth:`startrack.identify.robust_verify._Verifier._match` (KD-tree queries by scans).

    Catalogue stars within ``chord`` of the boresight ``R[2]`` predicted inside the observed
    field (``lo``, ``hi`` (2,) tangent bounds, widened by ``tol``), each matched to its nearest
    observation within ``tol`` when the second nearest is beyond ``2 tol`` and no other
    prediction within ``2 tol`` claims it. Returns ``(obs, rows, n_predicted)``; the matches
    in ascending catalogue row.
    """
    n = t_obs.shape[0]
    m_cat = cat.shape[0]
    pred = np.empty(m_cat, np.int64)
    tcx = np.empty(m_cat)
    tcy = np.empty(m_cat)
    n_pred = 0
    for c in range(m_cat):
        dx, dy, dz = cat[c, 0] - R[2, 0], cat[c, 1] - R[2, 1], cat[c, 2] - R[2, 2]
        if not np.sqrt(dx * dx + dy * dy + dz * dz) <= chord:
            continue
        p0 = cat[c, 0] * R[0, 0] + cat[c, 1] * R[0, 1] + cat[c, 2] * R[0, 2]
        p1 = cat[c, 0] * R[1, 0] + cat[c, 1] * R[1, 1] + cat[c, 2] * R[1, 2]
        p2 = cat[c, 0] * R[2, 0] + cat[c, 1] * R[2, 1] + cat[c, 2] * R[2, 2]
        x = p0 / p2 * scale
        y = p1 / p2 * scale
        if p2 > 0 and lo[0] - tol <= x <= hi[0] + tol and lo[1] - tol <= y <= hi[1] + tol:
            pred[n_pred] = c
            tcx[n_pred] = x
            tcy[n_pred] = y
            n_pred += 1
    i0 = np.empty(n_pred, np.int64)
    d0s = np.empty(n_pred)
    d1s = np.empty(n_pred)
    for p in range(n_pred):
        d0 = np.inf
        d1 = np.inf
        best = 0
        for i in range(n):
            dx, dy = tcx[p] - t_obs[i, 0], tcy[p] - t_obs[i, 1]
            d = np.sqrt(dx * dx + dy * dy)
            if d < d0:
                d1 = d0
                d0 = d
                best = i
            elif d < d1:
                d1 = d
        i0[p], d0s[p], d1s[p] = best, d0, d1
    claimed = np.zeros(n, np.int64)
    for p in range(n_pred):
        if d0s[p] <= 2 * tol:
            claimed[i0[p]] += 1
    k = 0
    ok = np.zeros(n_pred, np.bool_)
    for p in range(n_pred):
        ok[p] = d0s[p] <= tol and (n < 2 or d1s[p] > 2 * tol) and claimed[i0[p]] == 1
        k += ok[p]
    obs = np.empty(k, np.int64)
    rows = np.empty(k, np.int64)
    k = 0
    for p in range(n_pred):
        if ok[p]:
            obs[k] = i0[p]
            rows[k] = pred[p]
            k += 1
    return obs, rows, n_pred


@njit(cache=True, nogil=True)
def _kernel_triangle_terms(
    v, triples, n_sigma_sig, ff, oa, floor, kvs, z0s, inv_hs, nb, a_out, tri_out, eps_out, window_out
):
    """What :func:`startrack.identify.robust._kernel_triangles` ranks, for every triple of observations at once.

    ``v`` (N, 3) unit vectors, ``triples`` (M, 3) their indices; ``n_sigma_sig`` … ``floor``: the
    tolerance's terms (:func:`_propagated_eps`); ``kvs`` … ``nb``: the n-dimensional k-vector's
    (``startrack.identify.ndkv_kernels._window_sizes``). Writes each triangle's dihedral angles sorted (``a_out``, the
    operations of :func:`startrack.identify.dihedral.dihedral_angles`; equal angles keep their vertex order,
    as numpy's sort of three does), its vertices in that order (``tri_out``), its tolerance (``eps_out``,
    rad; from the unsorted vertices' tangent-plane points, as ``propagated_epsilon`` takes them) and the
    smallest per-dimension window of its box ``a ± ε`` (``window_out``)."""
    m = triples.shape[0]
    t = np.empty((m, 3, 2))
    ang = np.empty(3)
    idx = np.empty(3, np.int64)
    for q in range(m):
        i, j, k = triples[q, 0], triples[q, 1], triples[q, 2]
        cos_a, cos_b, cos_c, det = cosines_and_det(v, i, j, k)
        s = abs(det)
        ang[0] = np.arctan2(s, cos_a - cos_b * cos_c)
        ang[1] = np.arctan2(s, cos_b - cos_a * cos_c)
        ang[2] = np.arctan2(s, cos_c - cos_a * cos_b)
        idx[0], idx[1], idx[2] = 0, 1, 2
        for p in range(1, 3):  # insertion sort: stable
            r = p
            while r > 0 and ang[idx[r]] < ang[idx[r - 1]]:
                idx[r], idx[r - 1] = idx[r - 1], idx[r]
                r -= 1
        for p in range(3):
            a_out[q, p] = ang[idx[p]]
            tri_out[q, p] = triples[q, idx[p]]
        for p in range(3):
            r = triples[q, p]
            t[q, p, 0], t[q, p, 1] = v[r, 0] / v[r, 2], v[r, 1] / v[r, 2]
    eps_out[:] = _propagated_eps(t, n_sigma_sig, ff, oa, floor)
    lo, hi = angle_boxes(a_out, eps_out)
    w = _window_sizes(kvs, z0s, inv_hs, nb, lo, hi)
    for q in range(m):
        window_out[q] = min(min(w[q, 0], w[q, 1]), w[q, 2])
