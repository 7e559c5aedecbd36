"""Hypothesis verification of the robust NDSIA (:mod:`startrack.identify.robust`, steps 3–4).

A hypothesis (three observed stars -> three catalogue stars) gives a focal scale and an
attitude; :class:`_Verifier` screens batches of them (how many observations land near a
catalogue star) and fully verifies the promising ones: catalogue stars predicted on the
imager, matched one-to-one and unambiguously, scale and attitude refitted
(:func:`fit_scale_attitude`) and matched again with a tight tolerance. Also the triangle
geometry the robust NDSIA shares (tangent-plane coordinates, sides, handedness, the
unit-weight Wahba solution).
"""

from __future__ import annotations

import functools
import weakref

import numpy as np

_Z_INDEX = {}  # id of a catalogue's (M, 3) vectors -> (weak reference to them, rows by ascending z, those z)


def _z_index(r):
    """Rows of the unit vectors ``r`` (M, 3) by ascending z and their z (M,): the screen's declination
    bands (:func:`startrack.identify.robust_kernels._z_band`); sorted once per catalogue array."""
    hit = _Z_INDEX.get(id(r))
    if hit is not None and hit[0]() is r:
        return hit[1], hit[2]
    order = np.argsort(r[:, 2], kind="stable").astype(np.int64)
    z = np.ascontiguousarray(r[order, 2])
    for k in [k for k, v in _Z_INDEX.items() if v[0]() is None]:
        del _Z_INDEX[k]
    _Z_INDEX[id(r)] = (weakref.ref(r), order, z)
    return order, z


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
        self.r = np.ascontiguousarray(catalog.vectors_icrs, dtype=np.float64)
        self.t_obs = np.ascontiguousarray(t_obs, dtype=np.float64)
        self._catalog = catalog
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

    @functools.cached_property
    def tree(self):
        """A k-d tree of the observations (the numpy reference methods only: scipy.spatial costs
        ~0.2 s to import, so the compiled path never asks for it)."""
        from scipy.spatial import cKDTree

        return cKDTree(self.t_obs)

    @property
    def cat_tree(self):
        """The catalogue's k-d tree (built once per catalogue, not per frame; reference methods only)."""
        return self._catalog.tree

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
        """(obs indices, catalogue rows, n predicted in field): unambiguous one-to-one matches.

        Compiled (:func:`startrack.identify.robust_kernels._match_kernel`); :meth:`_match_numpy`
        is the KD-tree version it is tested against.
        """
        from startrack.identify.robust_kernels import _match_kernel

        return _match_kernel(self.t_obs, self.lo, self.hi, self.chord, float(scale), R, float(tol), self.r)

    def _match_obs(self, R, scale, tol):
        """Observations matched to the catalogue star they land on (within ``tol`` (N,), unambiguous).

        Compiled (:func:`startrack.identify.robust_kernels._match_obs_kernel`); :meth:`_match_obs_numpy`
        is the KD-tree version it is tested against.
        """
        from startrack.identify.robust_kernels import _match_obs_kernel

        return _match_obs_kernel(self.t_obs, float(scale), R, np.ascontiguousarray(tol, dtype=np.float64), self.r)

    def _match_numpy(self, R, scale, tol):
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

    def _match_obs_numpy(self, R, scale, tol):
        """Observations matched to the catalogue star they land on (within ``tol`` (N,), unambiguous)."""
        w = _from_tangent(self.t_obs / scale) @ R
        d, j = self.cat_tree.query(w, k=2)
        ok = (d[:, 0] <= tol) & (d[:, 1] > 2 * tol)
        claimed = np.bincount(j[ok, 0], minlength=self.r.shape[0])
        ok &= claimed[j[:, 0]] == 1
        return np.flatnonzero(ok), j[ok, 0]

    def screen(self, obs3, rows3) -> np.ndarray:
        """Pre-check of H hypotheses (H, 3) obs -> (H, 3) database rows; returns (H,) counts.

        Per hypothesis: the scale from the sides (hypotheses outside the stated focal
        uncertainty count 0), the attitude from the three stars, every observation rotated
        into ICRS, and the count of those that land within the loose tolerance of a
        catalogue star (compiled: :func:`startrack.identify.robust_kernels._screen_kernel`;
        :meth:`screen_numpy` is the array version it is tested against).
        """
        from startrack.identify.robust_kernels import _screen_kernel

        if len(obs3) == 0:
            return np.zeros(0, np.int64)
        t3 = np.ascontiguousarray(self.t_obs[obs3])
        r3 = np.ascontiguousarray(self.r_db[rows3])
        z_order, z_sorted = _z_index(self.r)
        return _screen_kernel(
            self.t_obs,
            t3,
            r3,
            self.r,
            z_order,
            z_sorted,
            self.focal_fraction,
            self.sigma,
            float(self.n_sigma),
            float(self.oa),
        )

    def screen_numpy(self, obs3, rows3) -> np.ndarray:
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
        """Full verification of the hypothesis obs3 -> rows3; returns (obs, rows, R, scale) or None.

        Compiled (:func:`startrack.identify.verify_kernels._verify_kernel`, one pass); :meth:`verify_numpy`
        is the version it is tested against.
        """
        from startrack.identify.verify_kernels import _verify_kernel

        ok, obs, rows, R, scale = _verify_kernel(
            self.t_obs,
            self.lo,
            self.hi,
            float(self.chord),
            np.ascontiguousarray(self.t_obs[obs3]),
            np.ascontiguousarray(self.r_db[rows3], dtype=np.float64),
            self.r,
            float(self.sigma),
            float(self.n_sigma),
            float(self.oa),
            float(self.focal_fraction),
            int(self.min_matches),
            float(self.min_fraction),
        )
        return (obs, rows, R, float(scale)) if ok else None

    def verify_numpy(self, obs3, rows3):
        """:meth:`verify` in numpy and the matching kernels: returns (obs, rows, R, scale) or None."""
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
