"""Extend an identification to every centroid: catalogue stars re-projected with the solved attitude."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from startrack.attitude import angular_residuals_arcsec, solve_wahba_svd
from startrack.camera import Camera, stars_in_view
from startrack.catalog import Catalog
from startrack.geometry import ARCSEC_PER_RAD
from startrack.identify.result import Identification


def extend_by_projection(
    x_px,
    y_px,
    ident: Identification,
    camera: Camera,
    catalog: Catalog,
    sigma_arcsec: float,
    n_sigma: float = 3.0,
    iterations: int = 2,
) -> None:
    """Identify the remaining centroids by re-projecting catalogue stars with the solved attitude (in place).

    ``camera`` is the camera the attitude refers to (``ident.camera_for(nominal)``);
    ``x_px``, ``y_px`` are all centroids (``ident.hip`` aligned with them) and
    ``catalog`` the stars they may be matched to.

    A centroid takes the catalogue star predicted nearest to it when that star
    is within the tolerance, no other catalogue star is within twice the
    tolerance, and the centroid is also the star's nearest centroid (mutual,
    unambiguous matches only). The tolerance is the larger of ``n_sigma · σ``
    and four times the identified stars' RMS residual. The attitude is refitted
    to all matches, matches beyond the tolerance are dropped, and this repeats.
    Stars identified by the algorithm itself are kept as they are.
    """
    cam = camera
    q = np.column_stack([np.asarray(x_px, float), np.asarray(y_px, float)])
    v_obs = cam.unproject(q)
    base = ident.hip >= 0
    hip = ident.hip.copy()
    R = ident.R_cam_icrs
    px_per_arcsec = cam.focal_length_px / ARCSEC_PER_RAD
    if np.count_nonzero(base) < 2:
        return  # nothing to extend from (an audit may have withdrawn the rest)
    centroid_tree = cKDTree(q)
    for _ in range(iterations):
        rows, _, pred = stars_in_view(catalog, R, cam, margin_px=-3.0)
        if rows.size == 0:
            return
        sel = np.flatnonzero(hip >= 0)
        r_sel = catalog.vectors_of(hip[sel])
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
        r_all = catalog.vectors_of(new_hip[sel])
        R = solve_wahba_svd(v_obs[sel], r_all)
        res = angular_residuals_arcsec(R, v_obs[sel], r_all)
        drop = (res * px_per_arcsec > tol_px) & ~base[sel]
        new_hip[sel[drop]] = -1
        hip = new_hip
    sel = np.flatnonzero(hip >= 0)
    r_all = catalog.vectors_of(hip[sel])
    R = solve_wahba_svd(v_obs[sel], r_all)
    res = angular_residuals_arcsec(R, v_obs[sel], r_all)
    ident.info["extended"] = int(np.count_nonzero(hip >= 0) - np.count_nonzero(base))
    ident.hip = hip
    ident.R_cam_icrs = R
    ident.residual_rms_arcsec = float(np.sqrt(np.mean(res**2)))


__all__ = ["extend_by_projection"]
