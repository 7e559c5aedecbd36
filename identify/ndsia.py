"""The Non-Dimensional Star-ID Algorithm, NDSIA (Leake, Arnas & Mortari; paper Section 2.2).

Stars are recognised by the dihedral (vertex) angles of the spherical triangles
they form. Those angles barely change when the focal length or the optical
axis of the camera drifts, unlike the interstellar angles that Pyramid uses.

Steps (paper sections):

2.2.1  Unique star triangle: for a triple from the pattern-shifting kernel
       generator, the sorted dihedral angles ``±ε`` define a box; the triangle
       is *unique* when the n-dimensional k-vector finds exactly one database
       triangle in it and the L2 distance of Eq. 1 is below ``ε``.
2.2.2  First reference star ``r``: ``{r,i,j}, {r,i,k}, {r,j,k}`` unique and
       consistent with the catalogue stars of ``i, j, k``.
2.2.3  Second reference star ``r2``: the six triangles with ``i, j, k, r``.
2.2.4  Remaining stars: three unique triangles with ``i, j, k`` each.
2.2.5  Final check: no two identified stars farther apart than the FOV.

Beyond the paper, for safety (never assign a wrong HIP):

* *Vertex correspondence and mirror images.* Dihedral angles do not change
  under reflection, and two nearly equal angles can sort differently in the
  camera and in the database. A matched triangle's vertices are therefore
  assigned by trying the six permutations and keeping those whose angles meet
  Eq. 1 *and* whose handedness (sign of the triple product) equals the camera
  triangle's; the match counts only when exactly one permutation survives.
  Near-collinear camera triangles (handedness within noise) are not used.
* *Post-fit residual check* (``max_residual_deg``): a star whose residual after
  the Wahba fit exceeds the bound is dropped; if a star of the verified
  five-star core exceeds it the identification fails.
* *Close doubles* (Albireo, ε Lyrae, ...) are left out of the database
  (:func:`~startrack.identify.triangles.build_triangle_database`,
  ``min_separation_rad``): an observation of one matches its companion too.

On the tolerance: the paper's rule ε = 3σ (30" for σ = 10") is much tighter
than the noise of a dihedral angle, which is about σ divided by the adjacent
sides in radians (a 10° side turns 10" of centroid noise into ~60" at the
vertex). With it only the largest triangles match, and NDSIA identifies fewer
frames than the paper reports; ``epsilon_rad`` can be set wider, or per
triangle (a callable), and ``benchmarks/bench_ndsia.py`` measures both.

Implementation: the whole search (kernel triples, reference stars, remaining
stars) runs in numba (:mod:`startrack.identify.ndsia_kernels`) over a per-frame
memo table, so each camera triangle is looked up in the database at most once.
This module checks the input, sets up the tolerances and the memo, and fits and
checks the attitude.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from itertools import combinations

import numpy as np

from startrack.geometry import ARCSEC_PER_DEG, RAD_PER_ARCSEC, root_mean_square
from startrack.identify.dihedral import dihedral_angles
from startrack.identify.kernels import pattern_shifting_array
from startrack.identify.ndsia_kernels import _NOT_DONE, _lookup, _search, _unique_many
from startrack.identify.result import IDENTIFIED, Identification, fit_attitude
from startrack.identify.triangles import TriangleDatabase

METHOD = "ndsia"

EpsilonFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def match_triangles(db: TriangleDatabase, angles_sorted_rad, epsilon_rad, max_keep: int = 1):
    """Orthogonal range search of sorted dihedral angles (Q, 3) with half-width ``epsilon_rad``.

    Parameters
    ----------
    db : TriangleDatabase
    angles_sorted_rad : (Q, 3) array_like
        Camera-frame dihedral angles, each row sorted ascending (radians).
    epsilon_rad : float, (Q,) or (Q, 3) array_like
        Tolerance per triangle, or per sorted angle (radians): box half-width and
        the Eq. 1 bound (``Σ ((A - A_d) / ε)² < 1``, the paper's L2 < ε for one ε).
    max_keep : int
        How many matching rows to return per query.

    Returns
    -------
    counts : (Q,) int64
        Database triangles inside each box.
    rows : (Q, max_keep) int64
        The first matching database rows (-1 padded).
    within_l2 : (Q, max_keep) bool
        Whether each returned row also meets Eq. 1.
    """
    a = np.atleast_2d(np.asarray(angles_sorted_rad, float))
    eps = _per_angle(epsilon_rad, a.shape[0])
    counts, rows = db.ndkv.count_many(a - eps, a + eps, max_keep=max_keep)
    d = (db.angles_rad[np.maximum(rows, 0)] - a[:, None, :]) / eps[:, None, :]
    within = (rows >= 0) & (np.sum(d * d, axis=-1) < 1.0)
    return counts, rows, within


def match_triangle(db: TriangleDatabase, angles_rad, epsilon_rad: float) -> np.ndarray:
    """Database rows whose sorted angles are within ``±ε`` of ``angles_rad`` (3,) and meet Eq. 1.

    ``angles_rad`` may be in any order (it is sorted here). Returns the
    candidate rows (possibly empty); a *unique* triangle is one with exactly one
    row in the box (see :func:`match_triangles`) that meets Eq. 1.
    """
    a = np.sort(np.asarray(angles_rad, float).ravel())
    if a.shape != (3,):
        raise ValueError(f"angles_rad must hold 3 angles, got {np.shape(angles_rad)}")
    eps = float(epsilon_rad)
    if not (np.isfinite(eps) and eps > 0):
        raise ValueError(f"epsilon_rad must be finite and > 0, got {epsilon_rad!r}")
    rows = db.ndkv.query(a - eps, a + eps)
    d = db.angles_rad[rows] - a
    return np.sort(rows[np.sqrt(np.sum(d * d, axis=1)) < eps])


def _per_angle(eps, m: int) -> np.ndarray:
    """Tolerances as a C-contiguous (m, 3) array from a scalar, (m,) (per triangle) or (m, 3) (per angle)."""
    e = np.asarray(eps, dtype=np.float64)
    if e.ndim == 1:
        e = e[:, None]
    try:
        e = np.array(np.broadcast_to(e, (m, 3)), order="C")  # a writable copy: one kernel signature for all
    except ValueError:
        raise ValueError(f"epsilon_rad must be a scalar, (M,) or (M, 3) with M = {m}, got shape {e.shape}") from None
    if np.any(~np.isfinite(e)) or np.any(e <= 0):
        raise ValueError("epsilon_rad must be finite and > 0")
    return e


def unique_triangle_stars(
    db: TriangleDatabase, b, epsilon_rad, *, sigma_arcsec: float = 10.0, handedness_margin: float = 30.0
) -> np.ndarray:
    """Catalogue rows of the vertices of camera triangles that are unique star triangles.

    Parameters
    ----------
    db : TriangleDatabase
    b : (M, 3, 3) array_like
        Camera-frame unit vectors of M triangles (vertex, xyz).
    epsilon_rad : float, (M,) or (M, 3) array_like
        Tolerance per triangle, or per vertex angle (in the vertex order of ``b``), radians.
    sigma_arcsec, handedness_margin : float
        See :func:`identify_ndsia`.

    Returns
    -------
    (M, 3) int64
        ``rows[m, v]`` is the catalogue row of vertex ``v`` of triangle ``m``, or -1 in all
        three places when the triangle is not unique or its vertex correspondence is not.
    """
    b = np.ascontiguousarray(np.asarray(b, dtype=np.float64))
    if b.ndim != 3 or b.shape[1:] != (3, 3):
        raise ValueError(f"b must be (M, 3, 3) triangle vectors, got shape {b.shape}")
    eps = _per_angle(epsilon_rad, b.shape[0])
    k = db.ndkv
    det_min = float(handedness_margin) * sigma_arcsec * RAD_PER_ARCSEC
    return _unique_many(
        b,
        eps,
        det_min,
        k.data,
        k.entries,
        k.values,
        k.fence,
        k.kvs,
        k.z0,
        k.inv_h,
        k.n_bins,
        db.stars,
        np.ascontiguousarray(db.catalog.vectors_icrs, dtype=np.float64),
    )


class _FrameTriangles:
    """Memoised unique-triangle look-ups for the observed stars of one frame.

    ``lookup(triples)`` returns for each observed triple the catalogue row of
    each of its vertices (in the triple's order), or -1 in all three places when
    the triple is not a unique star triangle with a unique vertex correspondence.
    A callable tolerance is evaluated up front for every possible triple (``eps_table``).
    """

    def __init__(self, db: TriangleDatabase, vectors: np.ndarray, epsilon: float | EpsilonFn, det_min: float):
        self.db = db
        self.v = np.ascontiguousarray(vectors, dtype=np.float64)
        n = self.n = vectors.shape[0]
        self.table = np.full((n**3, 3), _NOT_DONE, dtype=np.int32)
        if callable(epsilon):
            self.eps_table = np.ones((n**3, 3))
            if n >= 3:
                a, b, c = np.array(list(combinations(range(n), 3)), dtype=np.int64).T
                vec = self.v[np.stack([a, b, c], axis=1)]
                e = epsilon(vec, dihedral_angles(vec[:, 0], vec[:, 1], vec[:, 2]))
                try:
                    self.eps_table[(a * n + b) * n + c] = _per_angle(e, a.size)
                except ValueError as exc:
                    raise ValueError(
                        f"epsilon_rad(b, angles) must return finite positive tolerances, (M,) or "
                        f"(M, 3) for M = {a.size} triangles: {exc}"
                    ) from None
        else:
            self.eps_table = np.full((1, 3), float(epsilon))  # one value for every triple
        self.stats = np.zeros(2, np.int64)  # triangles tested, unique
        k = db.ndkv
        self.args = (
            self.v,
            float(det_min),
            k.data,
            k.entries,
            k.values,
            k.fence,
            k.kvs,
            k.z0,
            k.inv_h,
            k.n_bins,
            db.stars,
            np.ascontiguousarray(db.catalog.vectors_icrs, dtype=np.float64),
        )

    @property
    def n_queries(self) -> int:
        return int(self.stats[0])

    @property
    def n_unique(self) -> int:
        return int(self.stats[1])

    def lookup(self, triples: np.ndarray) -> np.ndarray:
        t = np.ascontiguousarray(np.atleast_2d(triples), dtype=np.int64)
        if t.shape[1:] != (3,) or t.min(initial=0) < 0 or t.max(initial=0) >= self.n:
            raise ValueError(f"triples must be (M, 3) indices below {self.n}")
        return _lookup(self.table, self.eps_table, self.v, t, *self.args[1:], self.stats)

    def search(self, kernel: np.ndarray):
        """Run 2.2.1-2.2.4 over ``kernel`` triples; returns ``(obs, rows, core, n_kernel, n_unique_ijk)``."""
        cand_obs = np.empty(self.n, np.int64)
        cand_cat = np.empty(self.n, np.int64)
        L, core, ijk, n_done, n_ijk = _search(
            np.ascontiguousarray(kernel, dtype=np.int64),
            self.table,
            self.eps_table,
            *self.args,
            self.stats,
            cand_obs,
            cand_cat,
        )
        if L < 0:
            return None, None, None, int(n_done), int(n_ijk)
        obs = np.concatenate([core[:3], cand_obs[:L]])
        rows = np.concatenate([ijk, cand_cat[:L]])
        return obs, rows, tuple(int(x) for x in core), int(n_done), int(n_ijk)


def _check_input(vectors_cam, sigma_arcsec, epsilon_rad):
    """Unit vectors (N, 3) and the tolerance (radians, or the callable) of :func:`identify_ndsia`; ValueError
    for bad input."""
    v = np.asarray(vectors_cam, dtype=float)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vectors_cam must be (N, 3), got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("vectors_cam must be finite (NaN or inf found)")
    norms = np.linalg.norm(v, axis=1)
    if np.any(norms < 1e-12):
        raise ValueError("vectors_cam contains a zero vector")
    v = v / norms[:, None]
    if not (np.isfinite(sigma_arcsec) and sigma_arcsec > 0):
        raise ValueError(f"sigma_arcsec must be > 0, got {sigma_arcsec!r}")
    eps = 3.0 * sigma_arcsec * RAD_PER_ARCSEC if epsilon_rad is None else epsilon_rad
    if not callable(eps) and not (np.isfinite(eps) and eps > 0):
        raise ValueError(f"epsilon_rad must be > 0 radians or a callable, got {epsilon_rad!r}")
    return v, eps


def _usable_stars(v: np.ndarray, min_sep_rad: float, max_stars: int | None, info: dict) -> np.ndarray:
    """Indices of the observations the search uses: resolved (no other observation within ``min_sep_rad``;
    the unresolved count goes to ``info``), then the first ``max_stars`` of them."""
    usable = np.arange(v.shape[0])
    if min_sep_rad > 0:
        cosines = v @ v.T
        np.fill_diagonal(cosines, -1.0)
        crowded = cosines.max(axis=1) > np.cos(min_sep_rad)
        usable = np.flatnonzero(~crowded)
        info["n_unresolved"] = int(crowded.sum())
    if max_stars is not None:
        if int(max_stars) < 5:
            raise ValueError(f"max_stars must be >= 5 (or None), got {max_stars!r}")
        usable = usable[: int(max_stars)]
    return usable


def _drop_shared(obs: np.ndarray, rows: np.ndarray, core: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Drop both observations of a catalogue star claimed twice (ambiguous); the core never collides."""
    uniq, cnt = np.unique(rows, return_counts=True)
    keep = ~np.isin(rows, uniq[cnt > 1]) | np.isin(obs, core)
    return obs[keep], rows[keep]


def _fit_with_residual_check(
    v, db: TriangleDatabase, per_obs: np.ndarray, core: tuple, max_residual_deg: float | None, info: dict
):
    """Wahba fit; stars whose residual exceeds ``max_residual_deg`` are dropped (``per_obs`` edited in place) and
    the fit repeated. Returns ``(R, residuals_arcsec, "")``, or ``(None, None, reason)`` when a core star is off."""
    R, res = fit_attitude(v, db.catalog.vectors_icrs, per_obs)
    if max_residual_deg is None:
        return R, res, ""
    bad = res > max_residual_deg * ARCSEC_PER_DEG
    if not bad.any():
        return R, res, ""
    ident = np.flatnonzero(per_obs >= 0)
    if np.isin(ident[bad], core).any():
        return None, None, f"post-fit check failed: a core star's residual exceeds {max_residual_deg} deg"
    per_obs[ident[bad]] = -1
    info["n_dropped_residual"] = int(bad.sum())
    R, res = fit_attitude(v, db.catalog.vectors_icrs, per_obs)
    return R, res, ""


def identify_ndsia(
    vectors_cam,
    db: TriangleDatabase,
    *,
    sigma_arcsec: float = 10.0,
    epsilon_rad: float | EpsilonFn | None = None,
    fov_rad: float | None = None,
    max_residual_deg: float | None = 1.0,
    handedness_margin: float = 30.0,
    min_separation_rad: float | None = None,
    max_stars: int | None = 60,
    max_kernel_triples: int | None = None,
) -> Identification:
    """Identify observed stars with NDSIA.

    Parameters
    ----------
    vectors_cam : (N, 3) array_like
        Observed unit vectors in the (nominal) camera frame, brightest first.
    db : TriangleDatabase
        The non-dimensional database (:func:`~startrack.identify.triangles.build_triangle_database`).
    sigma_arcsec : float
        1σ centroid error; sets the default tolerance.
    epsilon_rad : float or callable, optional
        Range-search half-width and Eq. 1 bound, radians. Default ``3 σ`` (the
        paper's rule). A callable ``epsilon_rad(b, angles)`` receives every
        triangle of the frame, vectors (M, 3, 3) and vertex angles (M, 3), and
        returns a tolerance per triangle (M,) or per vertex angle (M, 3); with
        per-angle tolerances the box is anisotropic and Eq. 1 becomes
        ``Σ ((A - A_d) / ε_A)² < 1``.
    fov_rad : float, optional
        Largest allowed separation of two identified stars (final check,
        2.2.5); default ``db.fov_rad``.
    max_residual_deg : float or None
        Post-fit residual bound (see the module notes); ``None`` disables it.
    handedness_margin : float
        Camera triangles with ``|triple product| <= margin × σ × longest chord``
        are not used (their handedness is within noise).
    min_separation_rad : float, optional
        Observations closer than this to another observation are not used and
        stay unidentified: such a pair is one unresolved source (a close double,
        or a false star on top of a star), like the close doubles the database
        leaves out. Default ``db.min_separation_rad``.
    max_stars : int or None
        Use only the first (brightest) ``max_stars`` observations; the others
        stay unidentified. The per-frame memo table grows as N³, so this bounds
        memory and time on crowded frames (the paper's frames have at most ~45).
    max_kernel_triples : int, optional
        Stop after this many kernel triples (default: all of them).

    Returns
    -------
    Identification
        ``method="ndsia"``; ``info`` holds ``core`` (the i, j, k, r, r2
        observation indices), ``n_kernel_triples``, ``n_queries``,
        ``n_unique_triangles``, ``epsilon_rad``.
    """
    t0 = time.perf_counter()
    v, eps = _check_input(vectors_cam, sigma_arcsec, epsilon_rad)
    n = v.shape[0]
    fov = db.fov_rad if fov_rad is None else float(fov_rad)
    info = {"epsilon_rad": None if callable(eps) else float(eps), "n_kernel_triples": 0}

    timings = {}

    def done(result: Identification) -> Identification:
        result.timings_ms.update(timings)
        result.timings_ms["total"] = (time.perf_counter() - t0) * 1e3
        return result

    if n < 5:
        return done(Identification.failed(METHOD, n, f"NDSIA needs at least 5 stars, got {n}", info=info))

    min_sep = db.min_separation_rad if min_separation_rad is None else float(min_separation_rad)
    usable = _usable_stars(v, min_sep, max_stars, info)
    if usable.size < 5:
        return done(
            Identification.failed(
                METHOD, n, f"NDSIA needs at least 5 resolved stars, got {usable.size} of {n}", info=info
            )
        )

    frame = _FrameTriangles(db, v[usable], eps, handedness_margin * sigma_arcsec * RAD_PER_ARCSEC)
    triples = pattern_shifting_array(usable.size)
    if max_kernel_triples is not None:
        triples = triples[: int(max_kernel_triples)]
    t_search = time.perf_counter()
    obs, rows, core, n_done, n_unique_ijk = frame.search(triples)
    timings["search"] = (time.perf_counter() - t_search) * 1e3
    info.update(
        n_kernel_triples=n_done,
        n_queries=frame.n_queries,
        n_unique_triangles=frame.n_unique,
        n_unique_kernel_triangles=n_unique_ijk,
    )
    if obs is None:
        reason = (
            "no unique star triangle"
            if n_unique_ijk == 0
            else "no unique star triangle was confirmed by two reference stars"
        )
        return done(Identification.failed(METHOD, n, reason, info=info))
    obs = usable[obs]
    core = tuple(int(usable[c]) for c in core)
    info["core"] = list(core)
    obs, rows = _drop_shared(obs, rows, core)
    cat_v = db.catalog.vectors_icrs[rows]
    cosines = np.clip(cat_v @ cat_v.T, -1.0, 1.0)
    if np.min(cosines) < np.cos(fov):
        return done(
            Identification.failed(
                METHOD, n, "final check failed: two identified stars are farther apart than the FOV", info=info
            )
        )

    per_obs = np.full(n, -1, dtype=np.int64)
    per_obs[obs] = rows
    R, res, reason = _fit_with_residual_check(v, db, per_obs, core, max_residual_deg, info)
    if reason:
        return done(Identification.failed(METHOD, n, reason, info=info))
    hip = np.where(per_obs >= 0, db.catalog.hip[np.maximum(per_obs, 0)], -1).astype(np.int64)
    info["catalog_rows"] = per_obs
    return done(
        Identification(
            status=IDENTIFIED,
            method=METHOD,
            hip=hip,
            R_cam_icrs=R,
            residual_rms_arcsec=root_mean_square(res),
            info=info,
        )
    )


__all__ = ["identify_ndsia", "match_triangle", "match_triangles", "unique_triangle_stars", "METHOD"]
