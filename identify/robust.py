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

import numpy as np
from scipy.spatial import cKDTree

from startrack.attitude import angular_residuals_arcsec, solve_wahba_svd
from startrack.geometry import RAD_PER_ARCSEC, angle_between_rad
from startrack.identify.dihedral import dihedral_angles
from startrack.identify.kernels import pattern_shifting_array
from startrack.identify.result import IDENTIFIED, Identification
from startrack.identify.tolerance import propagated_epsilon


def _tangent(v):
    return v[..., :2] / v[..., 2:3]


def _from_tangent(t):
    v = np.concatenate([t, np.ones(t.shape[:-1] + (1,))], axis=-1)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


class _Verifier:
    """Predicts catalogue stars for a hypothesis and matches them to the observations."""

    def __init__(self, db, catalog, t_obs, fov_rad: float, sigma_rad: float, min_matches: int,
                 min_match_fraction: float, focal_fraction: float, oa_rad: float, n_sigma: float):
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

        Per hypothesis: the scale from the sides, the attitude from the three stars
        (batched SVD), every observation rotated into ICRS, and the count of those
        that land within the loose tolerance of a catalogue star. Returns (H,) counts.
        """
        t3 = self.t_obs[obs3]  # (H, 3, 2)
        v3 = _from_tangent(t3)
        r3 = self.r_db[rows3]  # (H, 3, 3)
        ang_c = _sides(r3)
        scale = _sides(v3).sum(axis=1) / ang_c.sum(axis=1)
        mean_side = np.maximum(ang_c.mean(axis=1), 1e-6)
        ok = np.abs(scale - 1) <= self.focal_fraction + 3 * self.sigma * np.sqrt(2) / mean_side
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
        hit = dist.reshape(w.shape[:2]) <= tol
        counts = hit.sum(axis=1)
        counts[~ok] = 0
        return counts

    def verify(self, obs3, rows3):
        """Full verification of the hypothesis obs3 -> rows3; returns (obs, rows, R, scale) or None."""
        t3 = self.t_obs[obs3]
        v3 = _from_tangent(t3)
        r3 = self.r_db[rows3]
        ang_o = angle_between_rad(v3[[0, 0, 1]], v3[[1, 2, 2]])
        ang_c = angle_between_rad(r3[[0, 0, 1]], r3[[1, 2, 2]])
        scale = float(np.sum(ang_o) / np.sum(ang_c))  # ≈ f_true / f_nominal
        margin = 3 * self.sigma * np.sqrt(2) / max(float(np.mean(ang_c)), 1e-6)
        if abs(scale - 1) > self.focal_fraction + margin:
            return None
        R = solve_wahba_svd(_from_tangent(t3 / scale), r3)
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
        if obs.size < self.min_fraction * min(n_pred, len(self.t_obs)) or \
                abs(scale - 1) > self.focal_fraction * 1.5 + 1e-3:
            return None
        return obs, rows, R, scale


def _sides(b):
    """Interstellar angles (M, 3) of triangles (M, 3, 3): sides 0-1, 0-2, 1-2."""
    return angle_between_rad(b[:, [0, 0, 1]], b[:, [1, 2, 2]])


def fit_scale_attitude(t_obs, r_icrs, scale0: float, R0, iterations: int = 3):
    """Alternate Wahba (attitude) and a linear fit of the tangent-plane scale."""
    scale, R = scale0, R0
    for _ in range(iterations):
        R = solve_wahba_svd(_from_tangent(t_obs / scale), r_icrs)
        tc = _tangent(r_icrs @ R.T)
        denom = float(np.sum(tc * tc))
        if denom <= 0:
            break
        scale = float(np.sum(t_obs * tc) / denom)
    return scale, R


def identify_ndsia_robust(vectors_cam, db, *, sigma_arcsec: float = 10.0, focal_fraction: float = 0.03,
                          oa_offset_rad: float = 0.0, n_sigma: float = 3.0, max_stars: int = 16,
                          min_matches: int = 5, min_match_fraction: float = 0.35,
                          max_candidates: int = 20000, max_triangles: int | None = 400,
                          batch: int = 48, max_window: int = 300_000, verify_catalog=None,
                          time_budget_ms: float | None = 3000.0) -> Identification:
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
    n = v.shape[0]
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vectors_cam must be (N, 3), got {v.shape}")
    if n < 3:
        return Identification.failed("ndsia-robust", n, f"{n} stars: at least 3 are needed")
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    if np.any(v[:, 2] <= 0):
        return Identification.failed("ndsia-robust", n, "observations behind the camera")
    t_obs = _tangent(v)
    sig = sigma_arcsec * RAD_PER_ARCSEC
    eps_fn = propagated_epsilon(sigma_arcsec, focal_fraction, oa_offset_rad, n_sigma)
    vcat = db.catalog if verify_catalog is None else verify_catalog
    ver = _Verifier(db, vcat, t_obs, db.fov_rad, sig, min_matches, min_match_fraction, focal_fraction,
                    oa_offset_rad, n_sigma)
    triples = pattern_shifting_array(min(n, max_stars))
    # every kernel triangle's angles and tolerance at once; then the most discriminating
    # first: the smallest per-dimension window of the n-dimensional k-vector (an O(1)
    # upper bound of the candidates), so wide, well-measured triangles lead and tiny
    # ones, which match thousands of database triangles, come last or not at all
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
    tried = hyps = 0
    # growing batches: the first few kernel triangles usually succeed, so search them alone first
    starts = [0]
    size = 4
    while starts[-1] < len(rank):
        starts.append(starts[-1] + size)
        size = min(2 * size, batch)
    for s, e in zip(starts[:-1], starts[1:]):
        if time_budget_ms is not None and (time.perf_counter() - t_start) * 1e3 > time_budget_ms:
            break
        sel = rank[s:e]
        tri = triples[sel]
        a_sorted, eps = a_all[sel], eps_all[sel]
        offsets, rows = db.ndkv.query_many(a_sorted - eps[:, None], a_sorted + eps[:, None])
        triple_obs = np.take_along_axis(tri, order_all[sel], axis=1)
        for q in range(len(tri)):
            tried += 1
            cand = rows[offsets[q]:offsets[q + 1]]
            if cand.size == 0 or cand.size > max_candidates:
                continue
            # the L2 condition of Eq. 1, with this triangle's tolerance
            d = np.linalg.norm(db.angles_rad[cand] - a_sorted[q], axis=1)
            cand = cand[d < eps[q] * np.sqrt(3)]
            perms = [np.array([0, 1, 2])]
            gaps = np.diff(a_sorted[q])
            if gaps[0] < 2 * eps[q]:
                perms.append(np.array([1, 0, 2]))
            if gaps[1] < 2 * eps[q]:
                perms.append(np.array([0, 2, 1]))
            # vectorised pre-checks of every candidate: handedness and one common scale
            rr_all = db.catalog.vectors_icrs[db.stars[cand]]  # (C, 3, 3)
            det_cat = np.linalg.det(rr_all) > 0
            cat_sides = _sides(rr_all)
            hyp_rows, hyp_perm = [], []
            for pi, p in enumerate(perms):
                obs3 = triple_obs[q][p]
                if not np.any(det_cat == (np.linalg.det(v[obs3]) > 0)):
                    continue
                obs_sides = _sides(v[obs3][None])[0]
                ratio = obs_sides / np.maximum(cat_sides, 1e-12)
                tol_r = n_sigma * sig * np.sqrt(2) / np.maximum(cat_sides, 1e-9)
                keep = (det_cat == (np.linalg.det(v[obs3]) > 0)) \
                    & np.all(np.abs(ratio - 1) <= focal_fraction + tol_r, axis=1) \
                    & (np.ptp(ratio, axis=1) <= 2 * np.max(tol_r, axis=1) + 0.1 * focal_fraction)
                hyp_rows.append(cand[keep])
                hyp_perm.append(np.full(int(keep.sum()), pi))
            if not hyp_rows:
                continue
            h_rows = np.concatenate(hyp_rows)
            h_perm = np.concatenate(hyp_perm)
            if h_rows.size == 0:
                continue
            h_obs = np.stack([triple_obs[q][perms[pi]] for pi in h_perm]) if h_perm.size else np.zeros((0, 3), int)
            counts = ver.screen(h_obs, db.stars[h_rows])
            hyps += int(h_rows.size)
            for h in np.argsort(-counts, kind="stable"):
                if counts[h] < min_matches:
                    break
                stars = db.stars[h_rows[h]]
                obs3 = h_obs[h]
                out = ver.verify(obs3, stars)
                if out is None:
                    continue
                obs, crow, R, scale = out
                hip = np.full(n, -1, dtype=np.int64)
                hip[obs] = vcat.hip[crow]
                vv = _from_tangent(t_obs[obs] / scale)
                res = angular_residuals_arcsec(R, vv, vcat.vectors_icrs[crow])
                dt = (time.perf_counter() - t_start) * 1e3
                return Identification(status=IDENTIFIED, method="ndsia-robust", hip=hip, R_cam_icrs=R,
                                      residual_rms_arcsec=float(np.sqrt(np.mean(res ** 2))),
                                      timings_ms={"total": dt},
                                      info={"focal_scale": scale, "kernel": obs3.tolist(),
                                            "triangles_tried": tried, "hypotheses": hyps})
    dt = (time.perf_counter() - t_start) * 1e3
    return Identification.failed("ndsia-robust", n, f"no verified hypothesis in {tried} kernel triangles "
                                 f"({hyps} hypotheses)", timings_ms={"total": dt},
                                 info={"triangles_tried": tried, "hypotheses": hyps})
