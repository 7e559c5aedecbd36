"""Extend an identification to every centroid: catalogue stars re-projected with the solved attitude."""

from __future__ import annotations

import numpy as np

from startrack.attitude import angular_residuals_arcsec, solve_wahba_svd
from startrack.camera import Camera, pixel_columns
from startrack.catalog import Catalog
from startrack.geometry import ARCSEC_PER_RAD, root_mean_square
from startrack.identify.extend_kernels import _mutual_nearest
from startrack.identify.field import FieldCatalog, stars_in_view_field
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
    field: FieldCatalog | None = None,
) -> None:
    """Identify the remaining centroids by re-projecting catalogue stars with the solved attitude (in place).

    ``camera`` is the camera the attitude refers to (``ident.camera_for(nominal)``);
    ``x_px``, ``y_px`` are all centroids (``ident.hip`` aligned with them) and
    ``catalog`` the stars they may be matched to; ``field``: the same catalogue cut to the
    frame's cone (:func:`startrack.identify.field.field_catalog`; the same answer, faster).

    A centroid takes the catalogue star predicted nearest to it when that star
    is within the tolerance, no other catalogue star is within twice the
    tolerance, and the centroid is also the star's nearest centroid (mutual,
    unambiguous matches only). The tolerance is the larger of ``n_sigma · σ``
    and four times the identified stars' RMS residual. The attitude is refitted
    to all matches, matches beyond the tolerance are dropped, and this repeats.
    Stars identified by the algorithm itself are kept as they are.
    """
    if field is not None and field.catalog is not catalog:
        raise ValueError("field must be cut from catalog")
    cam = camera
    q = pixel_columns(x_px, y_px)
    base = ident.hip >= 0
    if np.count_nonzero(base) < 2:
        return  # nothing to extend from (an audit may have withdrawn the rest)
    row = np.full(base.size, -1, np.int64)  # catalogue rows beside the HIP numbers (no look-ups per iteration)
    row[base] = catalog.rows_of(ident.hip[base])
    if field is not None and cam.is_pinhole:
        done = _extend_compiled(q, base, row, ident, cam, catalog, field, n_sigma * sigma_arcsec, iterations)
        if done is not None:
            return
    _extend_numpy(q, base, row, ident, cam, catalog, field, n_sigma * sigma_arcsec, iterations)


def _extend_compiled(q, base, row, ident, cam, catalog, field, tol_arcsec, iterations):
    """The extension by :func:`startrack.identify.extend_kernels._extend_pinhole` (in place): True when done,
    None when the field's cone stopped covering the view (then :func:`_extend_numpy` does it all)."""
    from startrack.identify.extend_kernels import _extend_pinhole
    from startrack.identify.field import _view_cone_rad

    cone = _view_cone_rad(cam)
    room = field.radius_rad - cone - 1e-6  # field.covers' room and slack
    lo, right, bottom = -0.5 - 3.0, cam.width_px - 0.5 + 3.0, cam.height_px - 0.5 + 3.0  # margin_px=-3
    ax = field.axis_icrs
    view = np.array([np.cos(cone), lo, right, bottom, ax[0], ax[1], ax[2], np.cos(room) if room >= 0 else 2.0])
    n = base.size
    hip, row_out, R, res = np.empty(n, np.int64), np.empty(n, np.int64), np.empty((3, 3)), np.empty(n)
    status = _extend_pinhole(
        q,
        base,
        np.ascontiguousarray(ident.hip, np.int64),
        row,
        field.vectors_icrs,
        field.rows,
        catalog.hip,
        catalog.vectors_icrs,
        np.ascontiguousarray(ident.R_cam_icrs, float),
        np.array(cam.intrinsics[:4], float),
        view,
        np.array([float(tol_arcsec), cam.focal_length_px / ARCSEC_PER_RAD]),
        int(iterations),
        hip,
        row_out,
        R,
        res,
    )
    if status < 0:
        return None
    if status > 0:
        matched = row_out >= 0
        ident.info["extended"] = int(np.count_nonzero(matched) - np.count_nonzero(base))
        ident.hip = hip
        ident.R_cam_icrs = R
        r = res[matched]
        ident.residual_rms_arcsec = root_mean_square(r)
    return True


def _extend_numpy(q, base, row, ident, cam, catalog, field, tol_arcsec, iterations):
    """The extension in numpy (in place): any lens model, a field or the whole catalogue."""
    v_obs = cam.unproject(q)
    hip = ident.hip.copy()
    R = ident.R_cam_icrs
    px_per_arcsec = cam.focal_length_px / ARCSEC_PER_RAD
    sel = np.flatnonzero(base)
    res = angular_residuals_arcsec(R, v_obs[sel], catalog.vectors_icrs[row[sel]])
    nearest = np.empty(len(q), np.int64)
    candidate = np.empty(len(q), np.bool_)
    refit = False
    for _ in range(iterations):
        rows, _, pred = stars_in_view_field(field if field is not None else catalog, R, cam, margin_px=-3.0)
        if rows.size == 0:
            return
        rms = float(np.sqrt(np.mean(res**2))) if sel.size else 0.0
        tol_px = max(tol_arcsec, 4.0 * rms) * px_per_arcsec
        _mutual_nearest(q, np.ascontiguousarray(pred), float(tol_px), nearest, candidate)
        new_row = np.where(base, row, np.where(candidate, rows[nearest], -1))
        new_hip = np.where(base, ident.hip, np.where(candidate, catalog.hip[new_row], -1))
        _, first = np.unique(new_hip, return_index=True)
        dup = np.ones(new_hip.size, bool)
        dup[first] = False
        new_hip[dup & ~base] = -1
        new_row[new_hip < 0] = -1
        sel = np.flatnonzero(new_hip >= 0)
        r_all = catalog.vectors_icrs[new_row[sel]]
        R = solve_wahba_svd(v_obs[sel], r_all)
        res = angular_residuals_arcsec(R, v_obs[sel], r_all)
        drop = (res * px_per_arcsec > tol_px) & ~base[sel]
        new_hip[sel[drop]] = -1
        new_row[sel[drop]] = -1
        hip, row = new_hip, new_row
        refit = bool(np.any(drop))  # R was fitted to more stars than remain
        if refit:
            sel, res = sel[~drop], res[~drop]  # the residuals the next iteration's tolerance takes
    if refit:  # the same stars as the last fit give the same attitude: refit only after a drop
        r_all = catalog.vectors_icrs[row[sel]]
        R = solve_wahba_svd(v_obs[sel], r_all)
        res = angular_residuals_arcsec(R, v_obs[sel], r_all)
    ident.info["extended"] = int(np.count_nonzero(hip >= 0) - np.count_nonzero(base))
    ident.hip = hip
    ident.R_cam_icrs = R
    ident.residual_rms_arcsec = float(np.sqrt(np.mean(res**2)))


__all__ = ["extend_by_projection"]
