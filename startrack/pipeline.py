"""Orchestration: image → centroids → unit vectors → identification (→ calibration).

A :class:`Solver` holds the catalogue and the identification databases for one
nominal camera, so that many frames are identified without rebuilding them.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from startrack.attitude import ARCSEC_PER_RAD
from startrack.camera import Camera
from startrack.catalog import Catalog, load_catalog, load_raw_catalog

METHODS = ("auto", "pyramid", "ndsia")


def default_mag_limit(camera: Camera, stars_per_fov: float = 22.0, lo: float = 4.0, hi: float = 8.0) -> float:
    """Faintest Hp magnitude for which the field of view holds ``stars_per_fov`` catalogue stars on average.

    The identification databases use stars down to this limit. Clipped to ``[lo, hi]``
    and rounded to 0.05 mag.
    """
    fov = camera.fov_deg()
    solid_sr = np.radians(fov["horizontal"]) * np.radians(fov["vertical"])
    n_sky = stars_per_fov * 4 * np.pi / solid_sr
    mags = np.sort(load_raw_catalog()["mag"])
    mag = mags[int(min(n_sky, mags.size - 1))]
    return round(float(np.clip(np.round(mag / 0.05) * 0.05, lo, hi)), 2)


def estimate_triangles(catalog: Catalog, fov_rad: float) -> float:
    """Approximate number of star triangles with all sides <= ``fov_rad`` (for memory planning).

    Each star with ``d`` neighbours closer than the FOV starts ``d(d-1)/2`` pairs of sides,
    of which about 59 % close into a triangle within the FOV (two random points of a disk
    are within its radius of each other with that probability); each triangle is counted
    at its three vertices.
    """
    if len(catalog) < 3:
        return 0.0
    chord = 2 * np.sin(fov_rad / 2)
    deg = catalog.tree.query_ball_point(catalog.vectors_icrs, chord, return_length=True) - 1
    return float(0.59 * np.sum(deg * (deg - 1) / 2.0) / 3.0)


def default_sigma_arcsec(camera: Camera, centroid_error_px: float = 0.25) -> float:
    """A default 1σ direction error for range searches: ``centroid_error_px`` at the camera's plate scale."""
    return float(max(1.0, centroid_error_px * camera.pixel_scale_arcsec()))


@dataclass
class SolverConfig:
    """Options of identification.

    Attributes
    ----------
    method : str
        ``"auto"`` (Pyramid, then NDSIA when Pyramid fails), ``"pyramid"`` or ``"ndsia"``.
    sigma_arcsec : float or None
        1σ direction error assumed by the range searches (ε = 3σ); default from the plate scale.
    mag_limit : float or None
        Catalogue magnitude limit of the Pyramid database; default: ~22 stars per FOV.
    nd_mag_limit : float or None
        Magnitude limit of the non-dimensional (triangle) database; default ``mag_limit``
        when that is given, else ~12 stars per FOV (the database grows with its square).
    max_stars : int
        Brightest centroids passed to identification.
    improved : bool
        The "beyond the paper" chain: NDSIA with per-triangle tolerances and hypotheses
        verified on the frame, then an in-frame camera fit and Pyramid again. False: the
        paper's NDSIA (ε = 3σ, unique triangles).
    focal_uncertainty : float
        How far (fraction) the true focal length may be from the nominal one (improved chain).
    oa_uncertainty_px : float or None
        How far (px) the optical axis may be from the nominal one; default 3 % of half
        the imager's larger side (improved chain).
    epoch_jyear : float
        Epoch of the catalogue positions.
    extend : bool
        After identification, match every other centroid to the catalogue star
        predicted at its position with the solved attitude (and fitted camera).
    extend_mag : float
        That matching uses stars down to ``mag_limit + extend_mag``.
    sigma_ladder : tuple of float
        With the default σ, a failed frame is tried again with σ times each factor.
    time_budget_ms : float or None
        Wall-time limit of the improved NDSIA per attempt (None: none, so that results
        never depend on the machine's load, as ``startrack evaluate`` needs).
    max_triangles : float
        Cap on the triangle database (memory: ~60 bytes a triangle with its k-vector); the
        magnitude limit of that database is lowered (with a message) to stay under it.
    """

    method: str = "auto"
    sigma_arcsec: float | None = None
    mag_limit: float | None = None
    nd_mag_limit: float | None = None
    max_stars: int = 30
    improved: bool = True
    focal_uncertainty: float = 0.03
    oa_uncertainty_px: float | None = None
    epoch_jyear: float = 2025.0
    extend: bool = True
    extend_mag: float = 1.0
    sigma_ladder: tuple = (1.0, 5.0)
    max_triangles: float = 8e6
    time_budget_ms: float | None = 3000.0

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if self.sigma_arcsec is not None and not self.sigma_arcsec > 0:
            raise ValueError(f"sigma_arcsec must be > 0, got {self.sigma_arcsec}")
        if not 0 <= self.focal_uncertainty < 0.5:
            raise ValueError(f"focal_uncertainty must be a fraction in [0, 0.5), got {self.focal_uncertainty}")
        if self.oa_uncertainty_px is not None and self.oa_uncertainty_px < 0:
            raise ValueError(f"oa_uncertainty_px must be >= 0, got {self.oa_uncertainty_px}")
        if self.max_stars < 3:
            raise ValueError(f"max_stars must be >= 3, got {self.max_stars}")


@dataclass
class FrameResult:
    """Everything known about one identified (or not) frame."""

    name: str
    x_px: np.ndarray
    y_px: np.ndarray
    flux: np.ndarray
    identification: object  # startrack.identify.result.Identification
    catalog: Catalog
    camera: Camera
    centroids: object | None = None  # startrack.centroid result when from an image
    timings_ms: dict = field(default_factory=dict)
    error: str = ""
    image: np.ndarray | None = None  # kept only when asked (for logging)

    @property
    def ok(self) -> bool:
        return self.identification is not None and self.identification.ok

    def matched(self):
        """(px (M, 2), r_icrs (M, 3), hip (M,)) of the identified stars."""
        hip = self.identification.hip
        sel = hip >= 0
        rows = self.catalog.rows_of(hip[sel])
        px = np.column_stack([self.x_px[sel], self.y_px[sel]])
        return px, self.catalog.vectors_icrs[rows], hip[sel]


class Solver:
    """Identification for one nominal camera: catalogue and databases built once, reused per frame."""

    def __init__(self, camera: Camera, config: SolverConfig | None = None):
        self.camera = camera
        self.config = config or SolverConfig()
        cfg = self.config
        self.mag_limit = cfg.mag_limit if cfg.mag_limit is not None else default_mag_limit(camera)
        if cfg.nd_mag_limit is not None:
            self.nd_mag_limit = min(cfg.nd_mag_limit, self.mag_limit)
        elif cfg.mag_limit is not None:
            self.nd_mag_limit = self.mag_limit
        else:  # triangles grow as (stars per FOV)²: keep the non-dimensional database smaller
            self.nd_mag_limit = min(default_mag_limit(camera, stars_per_fov=12.0), self.mag_limit)
        self.sigma_arcsec = cfg.sigma_arcsec if cfg.sigma_arcsec is not None else default_sigma_arcsec(camera)
        self.catalog = load_catalog(self.mag_limit, cfg.epoch_jyear)
        self.match_catalog = load_catalog(self.mag_limit + cfg.extend_mag, cfg.epoch_jyear)
        self._deep = None
        self.fov_deg = camera.fov_deg()
        self._pyramid_db = None
        self._nd_db = None

    # databases are built on first use: Pyramid-only runs never pay for the triangle database
    @property
    def pyramid_db(self):
        if self._pyramid_db is None:
            from startrack.identify.pairs import load_or_build_pyramid_database
            self._pyramid_db = load_or_build_pyramid_database(self.catalog, self.fov_deg["diagonal"])
        return self._pyramid_db

    @property
    def nd_db(self):
        if self._nd_db is None:
            from startrack.identify.triangles import build_triangle_database
            fov_rad = np.radians(self.fov_deg["diagonal"])
            limit = self.nd_mag_limit
            while True:
                cat = self.catalog.subset(self.catalog.mag <= limit)
                est = estimate_triangles(cat, fov_rad)
                if est <= self.config.max_triangles or limit <= 3.0:
                    break
                limit = round(limit - 0.25, 2)
            if limit != self.nd_mag_limit:
                print(f"startrack: the triangle database at Hp <= {self.nd_mag_limit:g} would hold ~"
                      f"{estimate_triangles(self.catalog.subset(self.catalog.mag <= self.nd_mag_limit), fov_rad):.3g}"
                      f" triangles (limit {self.config.max_triangles:.3g}); using Hp <= {limit:g}", file=sys.stderr)
                self.nd_mag_limit = limit
            self._nd_db = build_triangle_database(cat, fov_rad)
        return self._nd_db

    @property
    def deep_catalog(self) -> Catalog:
        """Stars 2.5 mag fainter than the databases', for the ambiguity audit."""
        if self._deep is None:
            self._deep = load_catalog(self.mag_limit + 2.5, self.config.epoch_jyear)
        return self._deep

    def catalog_vectors_of(self, hip) -> np.ndarray:
        """ICRS unit vectors (M, 3) of HIP numbers (all must be in the catalogue)."""
        return self.catalog.vectors_icrs[self.catalog.rows_of(hip)]

    def identify_vectors(self, vectors_cam, method: str | None = None):
        """Identify unit vectors (N, 3) in the nominal camera frame, brightest first.

        When σ was not given (``SolverConfig.sigma_arcsec is None``), a failed
        identification is retried with σ widened by the factors of
        ``SolverConfig.sigma_ladder``: the default σ fits well-focused stars, and
        trailed or defocused ones need more (the verification keeps wrong answers out).
        """
        from startrack.identify.chain import identify_chain
        m = method or self.config.method
        ladder = (1.0,) if self.config.sigma_arcsec is not None else tuple(self.config.sigma_ladder)
        t0 = time.perf_counter()
        for k, factor in enumerate(ladder):
            sigma = self.sigma_arcsec * factor
            res = identify_chain(np.asarray(vectors_cam, float), method=m, camera=self.camera,
                                 catalog_vectors_of=self.catalog_vectors_of,
                                 pyramid_db=(lambda: self.pyramid_db), nd_db=(lambda: self.nd_db),
                                 sigma_arcsec=sigma, improved=self.config.improved,
                                 focal_uncertainty=self.config.focal_uncertainty,
                                 oa_uncertainty_px=self.config.oa_uncertainty_px, verify_catalog=self.catalog,
                                 ndsia_kwargs=({"time_budget_ms": self.config.time_budget_ms}
                                               if self.config.improved else None))
            res.info["sigma_arcsec"] = sigma
            if res.ok:
                break
        res.timings_ms["ladder_total"] = (time.perf_counter() - t0) * 1e3
        return res

    def identify_centroids(self, x_px, y_px, flux=None, name: str = "", centroids=None) -> FrameResult:
        """Identify centroids (pixel coordinates, brightest first or sorted here by ``flux``)."""
        x = np.asarray(x_px, float).ravel()
        y = np.asarray(y_px, float).ravel()
        if x.shape != y.shape:
            raise ValueError(f"x and y must have the same length, got {x.size} and {y.size}")
        f = np.ones_like(x) if flux is None else np.asarray(flux, float).ravel()
        if flux is not None:
            order = np.argsort(-f, kind="stable")
            x, y, f = x[order], y[order], f[order]
        t0 = time.perf_counter()
        n = min(x.size, self.config.max_stars)
        v = self.camera.unproject(np.column_stack([x[:n], y[:n]]))
        t1 = time.perf_counter()
        ident = self.identify_vectors(v)
        t2 = time.perf_counter()
        if x.size > n:  # stars beyond max_stars start unidentified
            ident.hip = np.concatenate([ident.hip, np.full(x.size - n, -1, dtype=np.int64)])
        if ident.ok and self.config.extend:
            extend_by_projection(x, y, ident, self.camera, self.match_catalog,
                                 ident.info.get("sigma_arcsec", self.sigma_arcsec))
        if ident.ok:
            audit_identifications(x, y, ident, self.camera, self.deep_catalog, self.match_catalog,
                                  flux=f if flux is not None else None)
        t3 = time.perf_counter()
        timings = {"unproject": (t1 - t0) * 1e3, "identify": (t2 - t1) * 1e3, "extend": (t3 - t2) * 1e3}
        timings.update({f"identify.{k}": v for k, v in ident.timings_ms.items()})
        return FrameResult(name=name, x_px=x, y_px=y, flux=f, identification=ident, catalog=self.match_catalog,
                           camera=self.camera, centroids=centroids, timings_ms=timings)

    def identify_image(self, image_or_path, name: str | None = None, keep_image: bool = False,
                       **centroid_options) -> FrameResult:
        """Centroid and identify one image (array or file path); ``keep_image`` keeps the pixels in the result."""
        from startrack.centroid import extract_centroids
        from startrack.imageio import read_image
        t0 = time.perf_counter()
        if isinstance(image_or_path, (str, Path)):
            name = name or str(image_or_path)
            image = read_image(image_or_path)
        else:
            image = np.asarray(image_or_path)
        t1 = time.perf_counter()
        if image.shape[:2] != (self.camera.height_px, self.camera.width_px):
            raise ValueError(f"{name or 'image'}: size {image.shape[1]}x{image.shape[0]} does not match the camera "
                             f"model's {self.camera.width_px}x{self.camera.height_px}")
        cents = extract_centroids(image, **centroid_options)
        t2 = time.perf_counter()
        res = self.identify_centroids(cents.x, cents.y, cents.flux, name=name or "", centroids=cents)
        res.timings_ms = {"read": (t1 - t0) * 1e3, "centroid": (t2 - t1) * 1e3, **res.timings_ms}
        if keep_image:
            res.image = image
        return res


def extend_by_projection(x_px, y_px, ident, camera: Camera, catalog: Catalog, sigma_arcsec: float,
                         n_sigma: float = 3.0, iterations: int = 2) -> None:
    """Identify the remaining centroids by re-projecting catalogue stars with the solved attitude (in place).

    A centroid takes the catalogue star predicted nearest to it when that star
    is within the tolerance, no other catalogue star is within twice the
    tolerance, and the centroid is also the star's nearest centroid (mutual,
    unambiguous matches only). The tolerance is the larger of ``n_sigma · σ``
    and four times the identified stars' RMS residual. The attitude is refitted
    to all matches, matches beyond the tolerance are dropped, and this repeats.
    Stars identified by the algorithm itself are kept as they are.
    """
    from scipy.spatial import cKDTree

    from startrack.attitude import angular_residuals_arcsec, solve_wahba_svd
    from startrack.render.vectors import stars_in_view
    cam = solved_camera(camera, ident)
    q = np.column_stack([np.asarray(x_px, float), np.asarray(y_px, float)])
    v_obs = cam.unproject(q)
    base = ident.hip >= 0
    hip = ident.hip.copy()
    R = ident.R_cam_icrs
    px_per_arcsec = cam.focal_length_px / ARCSEC_PER_RAD
    centroid_tree = cKDTree(q)
    for _ in range(iterations):
        rows, _, pred = stars_in_view(catalog, R, cam, margin_px=-3.0)
        if rows.size == 0:
            return
        sel = np.flatnonzero(hip >= 0)
        r_sel = _vectors_of(catalog, hip[sel])
        rms = float(np.sqrt(np.mean(angular_residuals_arcsec(R, v_obs[sel], r_sel) ** 2))) if sel.size else 0.0
        tol_px = max(n_sigma * sigma_arcsec, 4.0 * rms) * px_per_arcsec
        tree = cKDTree(pred)
        k = min(2, rows.size)
        d, idx = tree.query(q, k=k)
        d = d.reshape(len(q), k)
        idx = idx.reshape(len(q), k)
        d2 = d[:, 1] if k == 2 else np.full(len(q), np.inf)
        cand = (d[:, 0] <= tol_px) & (d2 > 2 * tol_px)
        # mutual nearest: the predicted star's nearest centroid must be this centroid
        _, back_i = centroid_tree.query(pred[idx[:, 0]], k=1)
        cand &= back_i == np.arange(len(q))
        new_hip = np.where(base, ident.hip, np.where(cand, catalog.hip[rows[idx[:, 0]]], -1))
        _, first = np.unique(new_hip, return_index=True)
        dup = np.ones(new_hip.size, bool)
        dup[first] = False
        new_hip[dup & ~base] = -1
        sel = np.flatnonzero(new_hip >= 0)
        r_all = _vectors_of(catalog, new_hip[sel])
        R = solve_wahba_svd(v_obs[sel], r_all)
        res = angular_residuals_arcsec(R, v_obs[sel], r_all)
        drop = (res * px_per_arcsec > tol_px) & ~base[sel]
        new_hip[sel[drop]] = -1
        hip = new_hip
    sel = np.flatnonzero(hip >= 0)
    r_all = _vectors_of(catalog, hip[sel])
    R = solve_wahba_svd(v_obs[sel], r_all)
    res = angular_residuals_arcsec(R, v_obs[sel], r_all)
    ident.info["extended"] = int(np.count_nonzero(hip >= 0) - np.count_nonzero(base))
    ident.hip = hip
    ident.R_cam_icrs = R
    ident.residual_rms_arcsec = float(np.sqrt(np.mean(res ** 2)))


def audit_identifications(x_px, y_px, ident, camera: Camera, deep: Catalog, catalog: Catalog,
                          flux=None, photometric_margin_mag: float = 1.0) -> int:
    """Withdraw identifications that a fainter catalogue star explains better (in place).

    With the final attitude (and fitted camera), a centroid keeps its HIP number
    only if no other star of the deeper catalogue ``deep`` is predicted closer to
    it than the assigned star plus twice the residual scatter (or σ): a neighbour
    that close (a faint companion a few pixels from a bright star, or a close
    double such as ν Dra at 62″) may be what was detected, and an identification
    must never be wrong. When
    ``flux`` is given, the photometry can save the assignment: the centroid's
    magnitude (its flux on the zero point of the identified stars) must then be
    closer to the neighbour's than to the assigned star's plus
    ``photometric_margin_mag`` for the identification to be withdrawn. The attitude
    is refitted to the stars that remain. Returns how many were withdrawn.
    """
    from startrack.attitude import angular_residuals_arcsec, solve_wahba_svd
    sel = np.flatnonzero(ident.hip >= 0)
    if sel.size == 0:
        return 0
    cam = solved_camera(camera, ident)
    q = np.column_stack([np.asarray(x_px, float)[sel], np.asarray(y_px, float)[sel]])
    v_obs = cam.unproject(q)
    R = np.asarray(ident.R_cam_icrs)
    w = v_obs @ R  # observed directions in ICRS
    assigned = _vectors_of(catalog, ident.hip[sel])
    d_assigned = np.linalg.norm(w - assigned, axis=1)
    d, j = deep.tree.query(w, k=3)
    # a neighbour within the measurement scatter of the assigned star competes with it
    res_rad = np.linalg.norm(w - assigned, axis=1)
    margin = 2.0 * max(float(np.sqrt(np.mean(res_rad ** 2))), float(ident.info.get("sigma_arcsec", 0.0)) / ARCSEC_PER_RAD)
    m_obs = None
    if flux is not None:
        f = np.asarray(flux, float)[sel]
        good = f > 0
        if np.count_nonzero(good) >= 3 and np.ptp(f[good]) > 0:
            m_inst = np.where(good, -2.5 * np.log10(np.where(good, f, 1.0)), np.nan)
            zp = np.nanmedian(_mags_of(catalog, ident.hip[sel])[good] - m_inst[good])
            m_obs = m_inst + zp
    m_assigned = _mags_of(catalog, ident.hip[sel])
    other_closer = np.zeros(sel.size, bool)
    for col in range(d.shape[1]):
        closer = (deep.hip[j[:, col]] != ident.hip[sel]) & (d[:, col] < d_assigned + margin)
        if m_obs is not None:
            photometry_keeps = np.isfinite(m_obs) & (
                np.abs(m_obs - m_assigned) + photometric_margin_mag < np.abs(m_obs - deep.mag[j[:, col]]))
            closer &= ~photometry_keeps
        other_closer |= closer
    if not np.any(other_closer):
        return 0
    ident.hip[sel[other_closer]] = -1
    keep = sel[~other_closer]
    ident.info["audit_withdrawn"] = int(other_closer.sum())
    if keep.size >= 3:
        r = _vectors_of(catalog, ident.hip[keep])
        vk = cam.unproject(np.column_stack([np.asarray(x_px, float)[keep], np.asarray(y_px, float)[keep]]))
        ident.R_cam_icrs = solve_wahba_svd(vk, r)
        res = angular_residuals_arcsec(ident.R_cam_icrs, vk, r)
        ident.residual_rms_arcsec = float(np.sqrt(np.mean(res ** 2)))
    return int(other_closer.sum())


def solved_camera(camera: Camera, ident) -> Camera:
    """The camera an identification's attitude refers to: ``camera``, or its in-frame fit when one was made."""
    from startrack.wcs import camera_with_fit
    return camera_with_fit(camera, ident.info.get("camera_fit"))


def _mags_of(catalog: Catalog, hip) -> np.ndarray:
    return catalog.mag[catalog.rows_of(hip)]


def _vectors_of(catalog: Catalog, hip) -> np.ndarray:
    return catalog.vectors_icrs[catalog.rows_of(hip)]


__all__ = ["Solver", "SolverConfig", "FrameResult", "default_mag_limit", "default_sigma_arcsec", "METHODS",
           "ARCSEC_PER_RAD"]


def frame_result_to_dict(res: FrameResult) -> dict:
    """The JSON object of one identified frame (see README, "Output formats")."""
    from startrack.attitude import quaternion_from_matrix, radec_roll_from_R
    ident = res.identification
    hips = ident.hip if ident is not None else np.full(res.x_px.size, -1)
    mags = {}
    if ident is not None and ident.ok:
        ids = hips[hips >= 0]
        mags = dict(zip(ids.tolist(), res.catalog.mag[res.catalog.rows_of(ids)].tolist()))
    stars = [{"x": float(x), "y": float(y), "flux": float(f), "hip": (int(h) if h >= 0 else None),
              **({"mag": mags[int(h)]} if h >= 0 and int(h) in mags else {})}
             for x, y, f, h in zip(res.x_px, res.y_px, res.flux, hips)]
    d = {"image": res.name, "status": ident.status if ident is not None else "failed",
         "reason": (ident.reason if ident is not None else res.error), "method": ident.method if ident else None,
         "n_identified": int(np.count_nonzero(hips >= 0)) if ident is not None and ident.ok else 0,
         "stars": stars, "attitude": None, "residual_rms_arcsec": None,
         "camera": {"focal_length_px": res.camera.focal_length_px, "cx_px": res.camera.cx_px,
                    "cy_px": res.camera.cy_px, "fov_deg": res.camera.fov_deg()}}
    if ident is not None and ident.ok:
        R = ident.R_cam_icrs
        ra, dec, roll = radec_roll_from_R(R)
        cam = solved_camera(res.camera, ident)
        from startrack.catalog import vectors_to_radec
        centre = np.asarray(R).T @ cam.unproject(np.array(cam.center_px))
        cra, cdec = vectors_to_radec(centre)
        d["attitude"] = {"R_cam_icrs": np.asarray(R).tolist(), "quaternion_wxyz": quaternion_from_matrix(R).tolist(),
                         "ra_deg": ra, "dec_deg": dec, "roll_deg": roll,
                         "center_ra_deg": float(np.degrees(cra)), "center_dec_deg": float(np.degrees(cdec)),
                         "fov_deg": cam.fov_deg()["horizontal"]}
        d["residual_rms_arcsec"] = float(ident.residual_rms_arcsec)
        if "camera_fit" in ident.info:
            d["camera_fit"] = ident.info["camera_fit"]
    t = dict(res.timings_ms)
    t["total"] = float(sum(v for k, v in t.items() if "." not in k))
    d["timings_ms"] = {k: round(float(v), 3) for k, v in t.items()}
    return d


# ---- truth scoring --------------------------------------------------------
def score_against_truth(x_px, y_px, hip, truth: dict, match_radius_px: float = 1.5) -> dict:
    """Compare identified HIP numbers with a simulate truth record (``frame_NNNN.json``).

    An identified centroid is *correct* when the nearest truth star within
    ``match_radius_px`` has that HIP number; otherwise (another star, a spike or
    nothing) it is *wrong*. ``recall`` is correct / truth stars that were detected
    (a centroid within the radius).
    """
    from scipy.spatial import cKDTree
    stars = truth.get("stars", [])
    tx = np.array([[s["x"], s["y"]] for s in stars], float).reshape(-1, 2)
    th = np.array([s["hip"] for s in stars], np.int64)
    q = np.column_stack([np.asarray(x_px, float), np.asarray(y_px, float)])
    hip = np.asarray(hip, np.int64)
    out = {"identified": int(np.count_nonzero(hip >= 0)), "correct": 0, "wrong": 0, "detected_truth": 0}
    if tx.shape[0] == 0:
        out["wrong"] = out["identified"]
        return out
    tree = cKDTree(tx)
    d, idx = tree.query(q, k=1) if q.shape[0] else (np.zeros(0), np.zeros(0, int))
    near = d <= match_radius_px
    ident = hip >= 0
    good = ident & near & (th[np.minimum(idx, th.size - 1)] == hip)
    out["correct"] = int(np.count_nonzero(good))
    out["wrong"] = int(np.count_nonzero(ident & ~good))
    out["detected_truth"] = int(np.unique(idx[near]).size)
    return out


# ---- calibrate a folder ---------------------------------------------------
IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".fits", ".fit", ".fts", ".jpg", ".jpeg")


def list_images(folder) -> list[Path]:
    """Image files of a folder (sorted by name; hidden files skipped)."""
    folder = Path(folder)
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."))


def _camera_line(label: str, cam: Camera, sig: dict | None = None) -> str:
    s = sig or {}
    pm = lambda k: f" ± {s[k]:.3g}" if s.get(k) else ""
    return (f"{label:<11} f = {cam.focal_length_px:10.3f}{pm('f')} px   cx = {cam.cx_px:8.3f}{pm('cx')}   "
            f"cy = {cam.cy_px:8.3f}{pm('cy')}" + (f"   dist = {np.round(cam.distortion, 6).tolist()}"
                                                  if cam.distortion.size else ""))


def calibrate_folder(folder, camera_path, output, *, model: str = "pinhole", fit_fxfy_separately: bool = False,
                     sigma_arcsec: float | None = None, mag_limit: float | None = None, max_stars: int = 30,
                     report_path=None, viz=None, progress: bool = True) -> dict:
    """Centroid and identify every image of ``folder``, calibrate, write ``output``, re-identify.

    Returns the report (also written as JSON to ``report_path`` when given). The
    camera file is written only when the estimate is determined; ``report["written"]``
    says whether it was. Unreadable images and frames where nothing is identified
    are reported and skipped.
    """
    from tqdm import tqdm

    from startrack import viz as vizmod
    from startrack.calibrate import CalibrationError, FrameMatches, calibrate_camera
    from startrack.io_util import atomic_write_json, to_jsonable
    folder = Path(folder)
    v = viz or vizmod.disabled()
    images = list_images(folder)
    if not images:
        raise ValueError(f"{folder}: no images (looked for {', '.join(IMAGE_SUFFIXES)})")
    nominal = Camera.read(camera_path)
    solver = Solver(nominal, SolverConfig(sigma_arcsec=sigma_arcsec, mag_limit=mag_limit, max_stars=max_stars))
    results, errors, matches = [], [], []
    for i, path in enumerate(tqdm(images, desc="identify", unit="frame", disable=not progress, leave=False)):
        try:
            res = solver.identify_image(path, name=path.name, keep_image=v.enabled)
        except (OSError, ValueError) as exc:
            errors.append({"image": path.name, "error": str(exc)})
            print(f"startrack calibrate: skipping {path.name}: {exc}", file=sys.stderr)
            continue
        results.append(res)
        vizmod.log_identification(v, i, res)
        res.image = None
        if res.ok and res.identification.n_identified >= 4:
            px, r, hip = res.matched()
            matches.append(FrameMatches(name=path.name, px=px, r_icrs=r, R_init=res.identification.R_cam_icrs,
                                        hip=hip))
    report = {"folder": str(folder), "nominal_camera": nominal.to_dict(), "images": len(images),
              "unreadable": errors, "identified_before": {}, "written": False, "output": str(output)}
    n_pyr_before = sum(1 for r in results if r.ok and r.identification.method == "pyramid")
    report["identified_before"] = {"frames": len(results), "any_method": sum(r.ok for r in results),
                                   "pyramid": n_pyr_before,
                                   "methods": {m: sum(1 for r in results if r.ok and r.identification.method == m)
                                               for m in sorted({r.identification.method for r in results if r.ok})}}
    lines = [f"{folder}: {len(images)} images, {len(results)} read, {sum(r.ok for r in results)} identified "
             f"({n_pyr_before} by Pyramid with the nominal camera)"]
    if not matches:
        report["error"] = "no frame was identified: nothing to calibrate"
        report["calibration"] = {"reasons": [report["error"]]}
        report["summary_text"] = "\n".join(lines + [report["error"]])
        if report_path:
            atomic_write_json(report_path, to_jsonable(report))
        return report
    try:
        cal = calibrate_camera(matches, nominal, model=model, fit_fxfy_separately=fit_fxfy_separately)
    except CalibrationError as exc:
        report["error"] = str(exc)
        report["calibration"] = {"reasons": [str(exc)]}
        report["summary_text"] = "\n".join(lines + [f"calibration failed: {exc}"])
        if report_path:
            atomic_write_json(report_path, to_jsonable(report))
        return report
    report["calibration"] = cal.to_dict()
    vizmod.log_calibration(v, cal, matches)
    cam = cal.camera
    lines.append(_camera_line("nominal", nominal))
    lines.append(_camera_line("calibrated", cam, cal.sigma if "f" in cal.sigma else
                              {**cal.sigma, "f": cal.sigma_of("f")}))
    actual_path = folder / "actual.cameramodel"
    if actual_path.is_file():
        actual = Camera.read(actual_path)
        lines.append(_camera_line("actual", actual))
        err = {"f_px": cam.focal_length_px - actual.focal_length_px, "cx_px": cam.cx_px - actual.cx_px,
               "cy_px": cam.cy_px - actual.cy_px}
        sig = {"f_px": cal.sigma_of("f"), "cx_px": cal.sigma_of("cx"), "cy_px": cal.sigma_of("cy")}
        report["truth"] = {"actual_camera": actual.to_dict(), "error": err,
                           "error_in_sigma": {k: (err[k] / sig[k] if sig[k] else None) for k in err},
                           "f_relative_error": err["f_px"] / actual.focal_length_px}
        lines.append("error vs actual: " + ", ".join(
            f"{k} {err[k]:+.3f} px ({err[k] / sig[k]:+.1f}σ)" if sig[k] else f"{k} {err[k]:+.3f} px" for k in err)
            + f", |Δf|/f = {abs(err['f_px']) / actual.focal_length_px:.2e}")
    lines.append(f"RMS reprojection error: {cal.rms_before_px:.3f} px before, {cal.rms_after_px:.3f} px after; "
                 f"{cal.n_frames_used}/{len(matches)} frames and {cal.n_stars_used} stars used, "
                 f"{cal.n_stars_rejected} stars rejected")
    if cal.determined:
        note = (f"startrack calibrate from {len(matches)} frames of {folder}: "
                + ", ".join(f"{k} sigma {cal.sigma_of(k):.3g}" for k in ("f", "cx", "cy")))
        cal.write_camera(output, note=note)
        report["written"] = True
        lines.append(f"wrote {output}")
    else:
        lines.append(f"not determined: {'; '.join(cal.reasons)}")
    # re-identify with the calibrated camera: does Pyramid work again?
    after = Solver(cam, SolverConfig(method="pyramid", sigma_arcsec=solver.sigma_arcsec, mag_limit=solver.mag_limit,
                                     max_stars=max_stars))
    n_after = 0
    for res in tqdm(results, desc="re-identify", unit="frame", disable=not progress, leave=False):
        r2 = after.identify_centroids(res.x_px, res.y_px, res.flux, name=res.name)
        n_after += int(r2.ok)
    report["identified_after"] = {"frames": len(results), "pyramid": n_after}
    lines.append(f"Pyramid identifies {n_pyr_before}/{len(results)} frames with the nominal camera, "
                 f"{n_after}/{len(results)} with the calibrated one")
    report["summary_text"] = "\n".join(lines)
    if report_path:
        atomic_write_json(report_path, to_jsonable(report))
    return report
