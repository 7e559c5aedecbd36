"""NDSIA with honest tolerances and hypothesis verification (beyond the paper).

The paper's NDSIA demands that a star triangle match exactly one database
triangle within ε = 3σ. With honest tolerances (see
:mod:`startrack.identify.tolerance`: a vertex angle moves by about σ / side, so
hundreds of arcseconds for a few-degree side) a triangle usually matches a
handful of database triangles. Instead of discarding such triangles, this
variant treats every match as a hypothesis and verifies it on the whole frame:

1. All kernel triangles of the brightest stars, each with its sorted dihedral
   angles and its tolerance from the centroid noise and the stated
   focal-length and optical-axis uncertainty; tried most discriminating first
   (smallest n-dimensional k-vector window), by orthogonal range search.
2. Per candidate: the vertex correspondence from the sorted angles (both
   orders where two angles are within the tolerance), the handedness (triple
   product sign) check, the focal scale from the ratio of the sides (rejected
   outside the stated uncertainty), and the attitude from the three stars.
   All of it for a whole batch of kernel triangles at once (the range
   searches, a compiled pass over the candidates, one screening call), in the
   order of a per-triangle loop, so the first hypothesis that verifies is the
   same.
3. Verification: catalogue stars are predicted on the imager with that
   attitude and scale; observations within the tolerance of a prediction are
   matched (mutually nearest, unambiguous); the scale and attitude are refitted
   to the matches and the matching repeated with a tight tolerance.
4. The hypothesis is accepted when at least ``min_matches`` stars match and
   at least ``min_match_fraction`` of the predicted catalogue stars are seen.
   A wrong hypothesis puts its predictions at random places, where a chance
   match within tens of arcseconds has a probability of ~1e-4 per star, so a
   handful of extra matches is conclusive.

Returns an :class:`~startrack.identify.result.Identification` with
``method="ndsia-robust"`` and ``info["focal_scale"]`` (observed / catalogue
angular scale near the boresight: the true focal length divided by the nominal one).
"""

from __future__ import annotations

import time

import numba
import numpy as np
from scipy.spatial import cKDTree

from startrack.attitude import angular_residuals_arcsec
from startrack.geometry import RAD_PER_ARCSEC
from startrack.identify.dihedral import dihedral_angles
from startrack.identify.kernels import pattern_shifting_array
from startrack.identify.result import IDENTIFIED, Identification
from startrack.identify.tolerance import propagated_epsilon


def _tangent(v):
    """Tangent-plane coordinates (..., 2) of directions ``v`` (..., 3) (z > 0)."""
    return v[..., :2] / v[..., 2:3]


def _from_tangent(t):
    """Unit vectors (..., 3) of tangent-plane coordinates ``t`` (..., 2): ``(x, y, 1) / |(x, y, 1)|``."""
    x, y = t[..., 0], t[..., 1]
    n = np.sqrt(x * x + y * y + 1.0)
    v = np.empty(t.shape[:-1] + (3,))
    np.divide(x, n, out=v[..., 0])
    np.divide(y, n, out=v[..., 1])
    np.divide(1.0, n, out=v[..., 2])
    return v


class _Verifier:
    """Predicts catalogue stars for a hypothesis and matches them to the observations."""

    def __init__(
        self,
        db,
        catalog,
        t_obs,
        fov_rad: float,
        sigma_rad: float,
        min_matches: int,
        min_match_fraction: float,
        focal_fraction: float,
        oa_rad: float,
        n_sigma: float,
    ):
        self.db = db
        self.r_db = db.catalog.vectors_icrs
        self.r = catalog.vectors_icrs
        self.t_obs = t_obs
        self.tree = cKDTree(t_obs)
        # catalogue stars near a boresight: a KD-tree on the unit vectors, radius ~ the FOV
        self.cat_tree = catalog.tree  # built once per catalogue, not per frame
        self.chord = 2 * np.sin(min(fov_rad * 0.75, np.pi / 2 - 1e-3) / 2)
        # half extent of the observed field in tangent units (for "in field" predictions)
        self.lo = t_obs.min(axis=0)
        self.hi = t_obs.max(axis=0)
        self.sigma = sigma_rad
        self.min_matches = min_matches
        self.min_fraction = min_match_fraction
        self.focal_fraction = focal_fraction
        self.oa = oa_rad
        self.n_sigma = n_sigma

    def _predict(self, R, scale, tol):
        """Catalogue rows predicted in the observed field and their tangent coordinates."""
        front = np.asarray(self.cat_tree.query_ball_point(R[2], self.chord), dtype=np.int64)
        if front.size == 0:
            return front, np.zeros((0, 2))
        c = self.r[front] @ R.T
        tc = _tangent(c) * scale
        inside = (c[:, 2] > 0) & np.all((tc >= self.lo - tol) & (tc <= self.hi + tol), axis=1)
        return front[inside], tc[inside]

    def _count(self, R, scale, tol) -> int:
        """Cheap pre-check: predictions with an observation within ``tol``."""
        front, tc = self._predict(R, scale, tol)
        if front.size == 0:
            return 0
        d, _ = self.tree.query(tc, k=1, distance_upper_bound=tol)
        return int(np.count_nonzero(np.isfinite(d)))

    def _match(self, R, scale, tol):
        """(obs indices, catalogue rows, n predicted in field): unambiguous one-to-one matches."""
        front, tc = self._predict(R, scale, tol)
        if front.size == 0:
            return np.zeros(0, int), np.zeros(0, int), 0
        k = 2 if len(self.t_obs) > 1 else 1
        d, i = self.tree.query(tc, k=k)
        d = d.reshape(len(tc), k)
        i = i.reshape(len(tc), k)
        ok = d[:, 0] <= tol
        if k > 1:
            ok &= d[:, 1] > 2 * tol  # no second observation near the prediction
        # one observation claimed by two predictions within 2 tol (a close pair): neither
        near = d[:, 0] <= 2 * tol
        claimed = np.bincount(i[near, 0], minlength=len(self.t_obs))
        ok &= claimed[i[:, 0]] == 1
        return i[ok, 0], front[ok], int(front.size)

    def _match_obs(self, R, scale, tol):
        """Observations matched to the catalogue star they land on (within ``tol`` (N,), unambiguous)."""
        w = _from_tangent(self.t_obs / scale) @ R
        d, j = self.cat_tree.query(w, k=2)
        ok = (d[:, 0] <= tol) & (d[:, 1] > 2 * tol)
        claimed = np.bincount(j[ok, 0], minlength=self.r.shape[0])
        ok &= claimed[j[:, 0]] == 1
        return np.flatnonzero(ok), j[ok, 0]

    def screen(self, obs3, rows3) -> np.ndarray:
        """Vectorised pre-check of H hypotheses (H, 3) obs -> (H, 3) database rows.

        Per hypothesis: the scale from the sides (hypotheses outside the stated focal
        uncertainty count 0), the attitude from the three stars (batched SVD), every
        observation rotated into ICRS, and the count of those that land within the
        loose tolerance of a catalogue star. Returns (H,) counts.
        """
        counts = np.zeros(len(obs3), np.int64)
        t3 = self.t_obs[obs3]  # (H, 3, 2)
        r3 = self.r_db[rows3]  # (H, 3, 3)
        ang_c = _sides(r3)
        scale = _sides(_from_tangent(t3)).sum(axis=1) / ang_c.sum(axis=1)
        mean_side = np.maximum(ang_c.mean(axis=1), 1e-6)
        ok = np.flatnonzero(np.abs(scale - 1) <= self.focal_fraction + 3 * self.sigma * np.sqrt(2) / mean_side)
        if ok.size == 0:
            return counts
        t3, r3, scale, mean_side = t3[ok], r3[ok], scale[ok], mean_side[ok]
        b3 = _from_tangent(t3 / scale[:, None, None])
        B = np.einsum("hki,hkj->hij", b3, r3)
        U, _, Vt = np.linalg.svd(B)
        d = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
        U[:, :, 2] *= d[:, None]
        R = U @ Vt  # (H, 3, 3), R_cam_icrs
        w = _from_tangent(self.t_obs[None] / scale[:, None, None]) @ R  # observations in ICRS (H, N, 3)
        # the three-star attitude and scale err by ~σ/side, growing with the distance from the kernel
        far = np.linalg.norm(self.t_obs[None] - t3.mean(axis=1)[:, None, :], axis=2)  # (H, N)
        tol = self.n_sigma * self.sigma * (1.0 + 2.0 * far / mean_side[:, None]) + self.oa * 0.05
        dist, _ = self.cat_tree.query(w.reshape(-1, 3), k=1, distance_upper_bound=float(tol.max()) * 1.001)
        counts[ok] = (dist.reshape(w.shape[:2]) <= tol).sum(axis=1)
        return counts

    def verify(self, obs3, rows3):
        """Full verification of the hypothesis obs3 -> rows3; returns (obs, rows, R, scale) or None."""
        t3 = self.t_obs[obs3]
        v3 = _from_tangent(t3)
        r3 = self.r_db[rows3]
        ang_o = _sides(v3[None])[0]
        ang_c = _sides(r3[None])[0]
        scale = float(np.sum(ang_o) / np.sum(ang_c))  # ≈ f_true / f_nominal
        margin = 3 * self.sigma * np.sqrt(2) / max(float(np.mean(ang_c)), 1e-6)
        if abs(scale - 1) > self.focal_fraction + margin:
            return None
        R = _wahba(_from_tangent(t3 / scale), r3)
        # loose pass, observation by observation: the three-star attitude and scale err
        # by ~σ/side, growing with the distance from the kernel
        far = np.linalg.norm(self.t_obs - t3.mean(axis=0), axis=1)
        tol = self.n_sigma * self.sigma * (1.0 + 2.0 * far / max(float(np.mean(ang_c)), 1e-6)) + self.oa * 0.05
        obs, rows = self._match_obs(R, scale, tol)
        if obs.size < self.min_matches:
            return None
        for _ in range(2):
            scale, R = fit_scale_attitude(self.t_obs[obs], self.r[rows], scale, R)
            tol = self.n_sigma * self.sigma * 1.5
            obs, rows, n_pred = self._match(R, scale, tol)
            if obs.size < self.min_matches:
                return None
        # predicted stars fainter than the observations given cannot all be seen
        if (
            obs.size < self.min_fraction * min(n_pred, len(self.t_obs))
            or abs(scale - 1) > self.focal_fraction * 1.5 + 1e-3
        ):
            return None
        return obs, rows, R, scale


# vertex pairs of the three sides of a triangle (M, 3, 3): 0-1, 0-2, 1-2
_SIDE_I = np.array([0, 0, 1])
_SIDE_J = np.array([1, 2, 2])
# vertex orders tried for a kernel triangle (rows: identity, swap of the two smallest angles, of the two largest)
_PERMS = np.array([[0, 1, 2], [1, 0, 2], [0, 2, 1]])


def _sides(b):
    """Interstellar angles (M, 3) rad of triangles ``b`` (M, 3, 3) of unit vectors: sides 0-1, 0-2, 1-2.

    ``atan2(|a × b|, a · b)`` written by components (the same values as
    :func:`startrack.geometry.angle_between_rad`, without its per-call overhead).
    """
    x, y, z = b[..., 0], b[..., 1], b[..., 2]  # (M, 3) each
    ax, ay, az = x[:, _SIDE_I], y[:, _SIDE_I], z[:, _SIDE_I]
    bx, by, bz = x[:, _SIDE_J], y[:, _SIDE_J], z[:, _SIDE_J]
    cx = ay * bz - az * by
    cy = az * bx - ax * bz
    cz = ax * by - ay * bx
    return np.arctan2(np.sqrt(cx * cx + cy * cy + cz * cz), ax * bx + ay * by + az * bz)


def _right_handed(b):
    """(M,) bool: triple product ``b0 · (b1 × b2) > 0`` of triangles ``b`` (M, 3, 3)."""
    p, q, r = b[:, 0], b[:, 1], b[:, 2]
    return (
        p[:, 0] * (q[:, 1] * r[:, 2] - q[:, 2] * r[:, 1])
        + p[:, 1] * (q[:, 2] * r[:, 0] - q[:, 0] * r[:, 2])
        + p[:, 2] * (q[:, 0] * r[:, 1] - q[:, 1] * r[:, 0])
    ) > 0


def _wahba(b, r):
    """:func:`startrack.attitude.solve_wahba_svd` with unit weights, without its input checks (same result)."""
    U, _, Vt = np.linalg.svd(b.T @ r)
    U[:, 2] *= np.linalg.det(U) * np.linalg.det(Vt)
    return U @ Vt


def fit_scale_attitude(t_obs, r_icrs, scale0: float, R0, iterations: int = 3):
    """Alternate Wahba (attitude) and a linear fit of the tangent-plane scale."""
    scale, R = scale0, R0
    for _ in range(iterations):
        R = _wahba(_from_tangent(t_obs / scale), r_icrs)
        tc = _tangent(r_icrs @ R.T)
        denom = float(np.sum(tc * tc))
        if denom <= 0:
            break
        scale = float(np.sum(t_obs * tc) / denom)
    return scale, R


class _Kernels:
    """Kernel triangles in the order they are tried (see :func:`_kernel_triangles`)."""

    def __init__(self, rank, triple_obs, a_sorted, eps):
        self.rank = rank  # (K,) rows of the arrays below, most discriminating first
        self.triple_obs = triple_obs  # (M, 3) observation indices, ordered by ascending dihedral angle
        self.a_sorted = a_sorted  # (M, 3) sorted dihedral angles, rad
        self.eps = eps  # (M,) tolerance, rad


def _kernel_triangles(v, db, eps_fn, max_stars: int, max_window: int, max_triangles: int | None) -> _Kernels:
    """Every kernel triangle of the brightest ``max_stars`` observations ``v`` (N, 3), ranked.

    Each triangle's sorted dihedral angles and tolerance at once; then the most
    discriminating first: the smallest per-dimension window of the n-dimensional
    k-vector (an O(1) upper bound of the candidates), so wide, well-measured
    triangles lead and tiny ones, which match thousands of database triangles,
    come last or not at all (windows above ``max_window`` rows are dropped).
    """
    triples = pattern_shifting_array(min(v.shape[0], max_stars))
    b_all = v[triples]
    ang_all = dihedral_angles(b_all[:, 0], b_all[:, 1], b_all[:, 2])
    order_all = np.argsort(ang_all, axis=1)
    a_all = np.take_along_axis(ang_all, order_all, axis=1)
    eps_all = eps_fn(b_all, ang_all)
    window = db.ndkv.window_sizes(a_all - eps_all[:, None], a_all + eps_all[:, None]).min(axis=1)
    rank = np.argsort(window, kind="stable")
    rank = rank[window[rank] <= max_window]
    if max_triangles is not None:
        rank = rank[:max_triangles]
    return _Kernels(rank, np.take_along_axis(triples, order_all, axis=1), a_all, eps_all)


def _batch_bounds(n: int, batch: int) -> list[tuple[int, int]]:
    """``(start, stop)`` of the kernel-triangle batches: 4, 8, 16, ... up to ``batch`` per step.

    The first few kernel triangles usually succeed, so they are searched alone first.
    """
    starts = [0]
    size = 4
    while starts[-1] < n:
        starts.append(starts[-1] + size)
        size = min(2 * size, batch)
    return list(zip(starts[:-1], starts[1:]))


class _PreCheck:
    """Database candidates of a batch of kernel triangles and their vectorised pre-checks.

    Parameters
    ----------
    db : TriangleDatabase
    v : (N, 3)
        Observed unit vectors (nominal camera frame).
    side_sigma_rad : float
        Tolerance of an interstellar angle (``n_sigma · σ · √2``, rad).
    focal_fraction : float
        Stated focal-length uncertainty (fraction).
    max_candidates : int
        Kernel triangles with more database matches than this are skipped.
    """

    def __init__(self, db, v, side_sigma_rad: float, focal_fraction: float, max_candidates: int):
        self.db = db
        self.v = v
        self.side_tol = side_sigma_rad
        self.ff = focal_fraction
        self.max_candidates = max_candidates

    def candidates(self, a_sorted, eps):
        """``(q, rows)``: database triangles within each kernel triangle's box and the L2 condition of Eq. 1.

        ``q`` (C,) is the kernel triangle (row of ``a_sorted``) of each candidate, ascending.
        """
        offsets, rows, ang = self.db.ndkv.query_many_values(a_sorted - eps[:, None], a_sorted + eps[:, None])
        sizes = np.diff(offsets)
        q = np.repeat(np.arange(len(a_sorted)), sizes)
        if np.any(sizes > self.max_candidates):
            keep = (sizes <= self.max_candidates)[q]
            q, rows, ang = q[keep], rows[keep], ang[keep]
        d = ang - a_sorted[q]
        d0, d1, d2 = d[:, 0], d[:, 1], d[:, 2]
        keep = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2) < eps[q] * np.sqrt(3)
        return q[keep], rows[keep]

    def hypotheses(self, triple_obs, a_sorted, eps):
        """Hypotheses ``(q (H,), obs3 (H, 3), rows (H,))`` of a batch of kernel triangles.

        Per kernel triangle ``q``: the vertex orders (both where two sorted angles are
        within 2 ε), then per order its candidates that pass the handedness check and
        one common focal scale of the three sides (each side's ratio within the focal
        uncertainty plus its noise, tested side by side on the survivors, then their
        spread). Ordered by kernel triangle, then vertex order, then candidate, as the
        per-triangle loop they replace.
        """
        q, rows = self.candidates(a_sorted, eps)
        gaps = np.diff(a_sorted, axis=1)
        use = np.column_stack([np.ones(len(eps), bool), gaps[:, 0] < 2 * eps, gaps[:, 1] < 2 * eps])  # (B, 3)
        obs_p = triple_obs[:, _PERMS]  # (B, 3 orders, 3)
        b_obs = self.v[obs_p.reshape(-1, 3)]
        hand_obs = _right_handed(b_obs).reshape(-1, 3)
        sides_obs = _sides(b_obs).reshape(-1, 3, 3)
        starts = np.searchsorted(q, np.arange(len(eps) + 1))
        h_q, h_k, h_c = _precheck(
            starts, rows, self.db.stars, self.db.catalog.vectors_icrs, use, hand_obs, sides_obs, self.side_tol, self.ff
        )
        return h_q, obs_p[h_q, h_k], rows[h_c]


@numba.njit(cache=True, nogil=True)
def _side_rad(v, i, j):
    """Angle (rad) between rows ``i`` and ``j`` of the unit vectors ``v``, by the formula of :func:`_sides`."""
    cx = v[i, 1] * v[j, 2] - v[i, 2] * v[j, 1]
    cy = v[i, 2] * v[j, 0] - v[i, 0] * v[j, 2]
    cz = v[i, 0] * v[j, 1] - v[i, 1] * v[j, 0]
    return np.arctan2(np.sqrt(cx * cx + cy * cy + cz * cz), v[i, 0] * v[j, 0] + v[i, 1] * v[j, 1] + v[i, 2] * v[j, 2])


@numba.njit(cache=True, nogil=True, inline="always")
def _ratio_ok(so, cs, side_tol, ff):
    """One side: ratio observed / catalogue (``cs`` rad) within ``ff`` plus the side's noise."""
    return abs(so / max(cs, 1e-12) - 1) <= ff + side_tol / max(cs, 1e-9)


@numba.njit(cache=True, nogil=True)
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


def _precheck(starts, rows, stars, vec, use, hand_obs, sides_obs, side_tol: float, ff: float):
    """Hypotheses of a batch: the (triangle, vertex order, candidate) triples that pass the pre-checks.

    Candidates ``starts[t]:starts[t + 1]`` (database rows ``rows``) belong to kernel
    triangle ``t``; for each of its vertex orders ``k`` with ``use[t, k]`` (identity
    first), the candidates whose catalogue triangle has the handedness ``hand_obs[t, k]``
    and whose sides share one focal scale with ``sides_obs[t, k]`` (rad; see
    :func:`_common_scale`). Returns ``(t, k, c)`` arrays, in that order.

    A side passes only if its angle lies in ``[(s - T) / (1 + ff), (s + T) / (1 - ff)]``
    (``s`` the observed side, ``T = side_tol``); that interval as squared chords, widened
    by 1e-7 (far beyond rounding), rejects most candidates before any arctangent.
    """
    lo = np.clip((sides_obs - side_tol) / (1 + ff), 0.0, np.pi)
    hi = np.clip((sides_obs + side_tol) / (1 - ff), 0.0, np.pi) if ff < 1 else np.full_like(sides_obs, np.pi)
    chord2_lo = (2 * np.sin(lo / 2)) ** 2 * (1 - 1e-7)
    chord2_hi = np.where(hi >= np.pi, np.inf, (2 * np.sin(hi / 2)) ** 2 * (1 + 1e-7))
    return _precheck_kernel(
        starts,
        rows,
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


@numba.njit(cache=True, nogil=True, inline="always")
def _chord2(vec, i, j):
    dx, dy, dz = vec[i, 0] - vec[j, 0], vec[i, 1] - vec[j, 1], vec[i, 2] - vec[j, 2]
    return dx * dx + dy * dy + dz * dz


@numba.njit(cache=True, nogil=True, inline="always")
def _chords_ok(vec, i0, i1, i2, lo, hi):
    """The squared chords of sides 0-1, 0-2, 1-2 within ``lo``, ``hi`` (3,) (a necessary condition)."""
    c0, c1, c2 = _chord2(vec, i0, i1), _chord2(vec, i0, i2), _chord2(vec, i1, i2)
    return lo[0] <= c0 <= hi[0] and lo[1] <= c1 <= hi[1] and lo[2] <= c2 <= hi[2]


@numba.njit(cache=True, nogil=True)
def _precheck_kernel(starts, rows, stars, vec, use, hand_obs, sides_obs, chord2_lo, chord2_hi, side_tol, ff):
    """The loop of :func:`_precheck`: one pass over the candidates' stars per vertex order.

    Measured on feb16 frames: ~150 ns per candidate in numpy (gathers of (C, 3, 3)
    temporaries), most of it avoided here by testing the chords first.
    """
    n = rows.shape[0]
    out_t = np.empty(n, np.int64)
    out_k = np.empty(n, np.int64)
    out_c = np.empty(n, np.int64)
    m = 0
    for t in range(starts.shape[0] - 1):
        for k in range(3):
            if not use[t, k]:
                continue
            lo, hi, so = chord2_lo[t, k], chord2_hi[t, k], sides_obs[t, k]
            for c in range(starts[t], starts[t + 1]):
                i0, i1, i2 = stars[rows[c], 0], stars[rows[c], 1], stars[rows[c], 2]
                if not _chords_ok(vec, i0, i1, i2, lo, hi):
                    continue
                det = (
                    vec[i0, 0] * (vec[i1, 1] * vec[i2, 2] - vec[i1, 2] * vec[i2, 1])
                    + vec[i0, 1] * (vec[i1, 2] * vec[i2, 0] - vec[i1, 0] * vec[i2, 2])
                    + vec[i0, 2] * (vec[i1, 0] * vec[i2, 1] - vec[i1, 1] * vec[i2, 0])
                )
                if (det > 0) != hand_obs[t, k]:
                    continue
                if _common_scale(so[0], so[1], so[2], vec, i0, i1, i2, side_tol, ff):
                    if m == out_t.shape[0]:  # more hypotheses than candidates (several orders): grow
                        out_t, out_k, out_c = _grow(out_t), _grow(out_k), _grow(out_c)
                    out_t[m], out_k[m], out_c[m] = t, k, c
                    m += 1
    return out_t[:m].copy(), out_k[:m].copy(), out_c[:m].copy()


@numba.njit(cache=True, nogil=True)
def _grow(a):
    b = np.empty(2 * a.shape[0] + 1, a.dtype)
    b[: a.shape[0]] = a
    return b


def _verify_batch(ver, h_q, h_obs, h_stars, counts, min_matches: int):
    """First hypothesis that verifies: kernel triangles in order, each one's by descending screen count.

    Returns ``(h, verify output)`` (``h`` the hypothesis) or None.
    """
    if h_q.size == 0:
        return None
    bounds = np.flatnonzero(np.diff(h_q)) + 1
    starts = np.concatenate([[0], bounds])
    stops = np.concatenate([bounds, [h_q.size]])
    best = np.maximum.reduceat(counts, starts)
    for s, e in zip(starts[best >= min_matches], stops[best >= min_matches]):
        for h in s + np.argsort(-counts[s:e], kind="stable"):
            if counts[h] < min_matches:
                break
            out = ver.verify(h_obs[h], h_stars[h])
            if out is not None:
                return int(h), out
    return None


def _identified(out, kernel, n: int, t_obs, vcat, tried: int, hyps: int, t_start: float):
    """The :class:`Identification` of a verified hypothesis ``out = (obs, rows, R, scale)`` of ``kernel`` (3,)."""
    obs, crow, R, scale = out
    hip = np.full(n, -1, dtype=np.int64)
    hip[obs] = vcat.hip[crow]
    vv = _from_tangent(t_obs[obs] / scale)
    res = angular_residuals_arcsec(R, vv, vcat.vectors_icrs[crow])
    dt = (time.perf_counter() - t_start) * 1e3
    return Identification(
        status=IDENTIFIED,
        method="ndsia-robust",
        hip=hip,
        R_cam_icrs=R,
        residual_rms_arcsec=float(np.sqrt(np.mean(res**2))),
        timings_ms={"total": dt},
        info={"focal_scale": scale, "kernel": kernel.tolist(), "triangles_tried": tried, "hypotheses": hyps},
    )


def identify_ndsia_robust(
    vectors_cam,
    db,
    *,
    sigma_arcsec: float = 10.0,
    focal_fraction: float = 0.03,
    oa_offset_rad: float = 0.0,
    n_sigma: float = 3.0,
    max_stars: int = 16,
    min_matches: int = 5,
    min_match_fraction: float = 0.35,
    max_candidates: int = 20000,
    max_triangles: int | None = 400,
    batch: int = 48,
    max_window: int = 300_000,
    verify_catalog=None,
    time_budget_ms: float | None = 3000.0,
) -> Identification:
    """Identify observed stars by NDSIA hypotheses verified on the whole frame.

    Parameters
    ----------
    vectors_cam : (N, 3)
        Observed unit vectors in the nominal camera frame, brightest first.
    db : TriangleDatabase
        The non-dimensional database (:mod:`startrack.identify.triangles`).
    sigma_arcsec : float
        1σ direction error of an observed star.
    focal_fraction : float
        Stated uncertainty of the focal length (fraction): widens the triangle
        tolerance and bounds the accepted focal scale.
    oa_offset_rad : float
        Stated optical-axis uncertainty as an angle (offset_px / f_px).
    n_sigma : float
        Tolerance multiple of the propagated noise.
    max_stars : int
        Kernel triangles are formed from the brightest ``max_stars`` observations.
    min_matches : int
        Fewest matched stars (kernel included) to accept a hypothesis.
    min_match_fraction : float
        Fewest matched stars as a fraction of the catalogue stars predicted in the
        observed field.
    max_candidates : int
        Database matches per kernel triangle beyond which the triangle is skipped.
    max_triangles : int or None
        Kernel triangles tried at most (the most discriminating ones: see the code).
    batch : int
        Kernel triangles searched per vectorised step.
    max_window : int
        Kernel triangles whose smallest k-vector window (rows scanned) exceeds this
        are not searched: too slow and too ambiguous.
    time_budget_ms : float or None
        Give up after this much wall time (checked between kernel-triangle batches).
    verify_catalog : Catalog, optional
        Stars predicted and matched in the verification (default the database's own).
        A deeper catalogue than the triangle database's helps sparse fields: the
        triangles need only three database stars, the verification counts them all.
    """
    t_start = time.perf_counter()
    v = np.asarray(vectors_cam, float)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vectors_cam must be (N, 3), got {v.shape}")
    n = v.shape[0]
    if n < 3:
        return Identification.failed("ndsia-robust", n, f"{n} stars: at least 3 are needed")
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    if np.any(v[:, 2] <= 0):
        return Identification.failed("ndsia-robust", n, "observations behind the camera")
    t_obs = _tangent(v)
    sig = sigma_arcsec * RAD_PER_ARCSEC
    vcat = db.catalog if verify_catalog is None else verify_catalog
    ver = _Verifier(
        db, vcat, t_obs, db.fov_rad, sig, min_matches, min_match_fraction, focal_fraction, oa_offset_rad, n_sigma
    )
    kern = _kernel_triangles(
        v,
        db,
        propagated_epsilon(sigma_arcsec, focal_fraction, oa_offset_rad, n_sigma),
        max_stars,
        max_window,
        max_triangles,
    )
    checks = _PreCheck(db, v, n_sigma * sig * np.sqrt(2), focal_fraction, max_candidates)
    tried = hyps = 0
    for s, e in _batch_bounds(len(kern.rank), batch):
        if time_budget_ms is not None and (time.perf_counter() - t_start) * 1e3 > time_budget_ms:
            break
        sel = kern.rank[s:e]
        h_q, h_obs, h_rows = checks.hypotheses(kern.triple_obs[sel], kern.a_sorted[sel], kern.eps[sel])
        counts = ver.screen(h_obs, db.stars[h_rows])
        found = _verify_batch(ver, h_q, h_obs, db.stars[h_rows], counts, min_matches)
        if found is not None:
            h, out = found
            q = h_q[h]
            return _identified(
                out, h_obs[h], n, t_obs, vcat, tried + int(q) + 1, hyps + int(np.count_nonzero(h_q <= q)), t_start
            )
        tried += len(sel)
        hyps += int(h_q.size)
    dt = (time.perf_counter() - t_start) * 1e3
    return Identification.failed(
        "ndsia-robust",
        n,
        f"no verified hypothesis in {tried} kernel triangles ({hyps} hypotheses)",
        timings_ms={"total": dt},
        info={"triangles_tried": tried, "hypotheses": hyps},
    )
