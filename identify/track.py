"""Tracking: identify a frame from a predicted attitude (catalogue stars projected, matched to the centroids).

A tracker that knows roughly where the camera points (the previous attitude
propagated with the body rate) needs no pattern search: every catalogue star is
projected with the predicted attitude, each is matched to its nearest centroid
within a window, the attitude is refitted to the matches and the matching is
repeated with a window set by the fit's residuals. This is
:func:`startrack.identify.extend.extend_by_projection` without a seed
identification. The false-match test of the answer is the caller's
(``startrack.app.tracker``). Conventions: docs/architecture.md.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from startrack.attitude import solve_wahba_svd
from startrack.camera import Camera, stars_in_view
from startrack.catalog import Catalog
from startrack.geometry import ARCSEC_PER_RAD
from startrack.identify.result import IDENTIFIED, Identification, centroid_arrays

METHOD = "track"
#: matches needed for an answer (three stars fix an attitude)
MIN_MATCHES = 3
#: the tight window: this many RMS residuals, at least TIGHT_FLOOR_PX
TIGHT_N_SIGMA = 3.0
TIGHT_FLOOR_PX = 1.0
#: reweighting iterations of the refit after the wide pass
ROBUST_ITERATIONS = 4


def _nearest2(tree: cKDTree, points: np.ndarray, n_tree: int):
    """Distances and indices (M, 2) of the two nearest tree points (inf / n_tree where absent)."""
    k = min(2, n_tree)
    d, i = tree.query(points, k=k)
    d = np.asarray(d, float).reshape(len(points), k)
    i = np.asarray(i).reshape(len(points), k)
    if k == 1:
        d = np.column_stack([d, np.full(len(points), np.inf)])
        i = np.column_stack([i, np.full(len(points), n_tree)])
    return d, i


def match_nearest(q_px: np.ndarray, pred_px: np.ndarray, window_px: float) -> np.ndarray:
    """Predicted star matched to each centroid (index into ``pred_px``, -1 when none): mutual, unambiguous.

    Centroid ``i`` takes star ``j`` when ``j`` is its nearest predicted star, at
    most ``window_px`` away; ``i`` is also the nearest centroid of ``j``; no
    other centroid is within ``window_px`` of ``j``; and no other predicted star
    is within ``2 * window_px`` of ``i``.

    Parameters
    ----------
    q_px : (N, 2)
        Centroids (x, y), px.
    pred_px : (M, 2)
        Predicted star pixels, px.
    window_px : float
        Match radius, px.
    """
    n, m = len(q_px), len(pred_px)
    out = np.full(n, -1, dtype=np.int64)
    if n == 0 or m == 0:
        return out
    d_c, j = _nearest2(cKDTree(pred_px), q_px, m)  # per centroid: nearest stars
    d_s, i_back = _nearest2(cKDTree(q_px), pred_px, n)  # per star: nearest centroids
    j0 = j[:, 0]
    ok = (d_c[:, 0] <= window_px) & (d_c[:, 1] > 2.0 * window_px)
    ok &= i_back[j0, 0] == np.arange(n)
    ok &= d_s[j0, 1] > window_px
    out[ok] = j0[ok]
    return out


def wahba_covariance_arcsec2(b_cam, sigma_arcsec: float) -> np.ndarray:
    """Covariance (3, 3), arcsec², of the small rotation (camera axes) of a Wahba fit to unit vectors ``b_cam``.

    Each direction has an isotropic error of ``sigma_arcsec`` per axis normal to
    it, so that the rotation's information is ``Σ (I - b bᵀ) / σ²``.
    """
    b = np.asarray(b_cam, float)
    if b.ndim != 2 or b.shape[1] != 3 or b.shape[0] < 2:
        raise ValueError(f"b_cam must be (N >= 2, 3), got {b.shape}")
    if not sigma_arcsec > 0:
        raise ValueError(f"sigma_arcsec must be > 0, got {sigma_arcsec}")
    info = b.shape[0] * np.eye(3) - b.T @ b
    return sigma_arcsec**2 * np.linalg.pinv(info)


def _match_pass(q, v_obs, catalog: Catalog, R, camera: Camera, window_px: float):
    """One projection + matching pass: hip per centroid and the predicted-star count."""
    rows, _, pred = stars_in_view(catalog, R, camera, margin_px=-window_px)
    j = match_nearest(q, pred, window_px)
    hip = np.where(j >= 0, catalog.hip[rows[np.maximum(j, 0)]] if rows.size else -1, -1).astype(np.int64)
    return hip, int(rows.size)


def _residuals_px(R, b, r, px_per_arcsec: float) -> np.ndarray:
    """Angles between ``b`` and ``R r``, px (from the chord: exact to rounding at these small angles)."""
    chord = np.linalg.norm(b - r @ R.T, axis=1)
    return 2.0 * np.arcsin(np.minimum(chord / 2.0, 1.0)) * ARCSEC_PER_RAD * px_per_arcsec


def _refit(v_obs, hip, catalog: Catalog, px_per_arcsec: float, robust_iterations: int = 0):
    """Attitude refitted to the matches; the residuals, px (in the order of ``hip >= 0``).

    ``robust_iterations`` > 0: when a residual exceeds ``TIGHT_FLOOR_PX``, the fit is iteratively
    reweighted with Cauchy weights ``1 / (1 + (r / c)²)``, ``c`` the robust RMS residual (at least
    ``TIGHT_FLOOR_PX``), so that a false match of the wide window does not pull the attitude (with
    a few stars, one such match moves every residual).
    """
    sel = np.flatnonzero(hip >= 0)
    b, r = v_obs[sel], catalog.vectors_of(hip[sel])
    R = solve_wahba_svd(b, r)
    res_px = _residuals_px(R, b, r, px_per_arcsec)
    if np.max(res_px) <= TIGHT_FLOOR_PX:
        return R, res_px
    for _ in range(robust_iterations):
        c = max(TIGHT_FLOOR_PX, _robust_rms_px(res_px))
        R = solve_wahba_svd(b, r, 1.0 / (1.0 + (res_px / c) ** 2))
        res_px = _residuals_px(R, b, r, px_per_arcsec)
    return R, res_px


def _sky_cone(catalog: Catalog, R, camera: Camera, window_px: float) -> Catalog:
    """The stars of ``catalog`` that can fall on the imager (or within ``2 window_px`` of it) near ``R``.

    The cone is the largest angle from the boresight to an imager corner, through the camera's
    lens model (distortion included), plus the window and half a degree.
    """
    corners = camera.unproject(camera.corners_px())
    half_angle = float(np.max(np.arctan2(np.hypot(corners[:, 0], corners[:, 1]), corners[:, 2])))
    half_angle += 2.0 * window_px / camera.focal_length_px + np.radians(0.5)
    cos_lim = np.cos(min(half_angle, np.pi / 2 - 1e-6))
    return catalog.subset(np.flatnonzero(catalog.vectors_icrs @ np.asarray(R, float)[2] > cos_lim))


def _robust_rms_px(res_px: np.ndarray) -> float:
    """RMS of 2-D pixel residuals, robust to a few false matches: 1.2 × their median.

    For a circular Gaussian of σ per axis the median distance is σ √(2 ln 2) and the RMS σ √2.
    """
    return float(np.sqrt(2.0) / np.sqrt(2.0 * np.log(2.0)) * np.median(res_px)) if res_px.size else 0.0


def _check_inputs(x_px, y_px, R_pred, window_px):
    x, y, _ = centroid_arrays(x_px, y_px)
    R = np.asarray(R_pred, float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)) or not np.max(np.abs(R @ R.T - np.eye(3))) < 1e-6:
        raise ValueError(f"R_pred must be a 3x3 rotation matrix, got {R.tolist() if R.size <= 9 else R.shape}")
    if not (np.isfinite(window_px) and window_px > 0):
        raise ValueError(f"window_px must be a finite number > 0, got {window_px}")
    return x, y, R


def apparent_catalog(catalog: Catalog, velocity_kms) -> Catalog:
    """``catalog`` with its unit vectors replaced by the directions an observer moving at ``velocity_kms``
    (km/s, ICRS axes) sees (:func:`startrack.aberration.aberrate`); ``catalog`` itself when None."""
    if velocity_kms is None:
        return catalog
    from dataclasses import replace

    from startrack.aberration import aberrate

    return replace(catalog, vectors_icrs=aberrate(catalog.vectors_icrs, velocity_kms))


def match_predicted(
    x_px,
    y_px,
    catalog: Catalog,
    R_pred,
    camera: Camera,
    window_px: float,
    sigma_arcsec: float | None = None,
    velocity_kms=None,
) -> Identification:
    """Identify centroids from a predicted attitude (method ``"track"``).

    Catalogue stars are projected with ``R_pred`` through ``camera``
    (:func:`startrack.camera.stars_in_view`, stars up to ``window_px`` outside
    the imager included) and matched to the centroids by :func:`match_nearest`
    within ``window_px``. The attitude is refitted to the matches
    (:func:`startrack.attitude.solve_wahba_svd` on ``camera.unproject`` of the
    centroids against ``catalog.vectors_of``; reweighted, robust to a false match
    the wide window let in), and the matching is repeated
    once with the refitted attitude and a tight window: ``3 ×`` the RMS pixel
    residual of the fit (robust: from the median, so that a false match in the
    wide window does not widen it), at least 1 px and at most ``window_px``. The
    attitude is refitted to that set, matches left beyond the tight window are
    dropped and it is refitted again.

    Parameters
    ----------
    x_px, y_px : (N,) array_like
        Every centroid of the frame, px (the result's ``hip`` is aligned with them).
    catalog : Catalog
        The stars matches are drawn from.
    R_pred : (3, 3)
        Predicted attitude, ICRS → camera.
    camera : Camera
        The camera the prediction refers to (an in-frame fit carried forward, or the nominal one).
    window_px : float
        Match radius of the first pass, px: the prediction's uncertainty.
    sigma_arcsec : float or None
        Floor of the per-axis direction σ used for the attitude covariance (the
        range searches' σ); None: the fit's residuals alone.
    velocity_kms : (3,) or None
        The observer's velocity (km/s, ICRS axes): the stars are projected and fitted at
        their apparent (aberrated) directions, so that ``R_cam_icrs`` stays ICRS → camera
        (:func:`apparent_catalog`); None: catalogue directions.

    Returns
    -------
    Identification
        ``status`` ``"identified"`` with at least three matches (``hip``: HIP per
        centroid, -1 unmatched; ``R_cam_icrs`` the refitted attitude, referring to
        ``camera``; ``attitude_covariance_arcsec2`` from the residuals), else
        ``"failed"`` with the reason. ``info`` holds ``window_px``,
        ``tight_window_px``, ``n_predicted`` and ``matched_first_pass``. No
        false-match test is made here.
    """
    x, y, R = _check_inputs(x_px, y_px, R_pred, window_px)
    q = np.column_stack([x, y])
    info = {"window_px": float(window_px), "tight_window_px": None, "n_predicted": 0, "matched_first_pass": 0}
    if q.shape[0] < MIN_MATCHES:
        return Identification.failed(
            METHOD, q.shape[0], f"{q.shape[0]} centroids, tracking needs {MIN_MATCHES}", info=info
        )
    v_obs = camera.unproject(q)
    # every pass projects these stars only, at their apparent directions
    catalog = apparent_catalog(_sky_cone(catalog, R, camera, window_px), velocity_kms)
    px_per_arcsec = camera.focal_length_px / ARCSEC_PER_RAD
    hip, info["n_predicted"] = _match_pass(q, v_obs, catalog, R, camera, window_px)
    info["matched_first_pass"] = int(np.count_nonzero(hip >= 0))
    if info["matched_first_pass"] < MIN_MATCHES:
        return Identification.failed(
            METHOD,
            q.shape[0],
            f"{info['matched_first_pass']} of {info['n_predicted']} "
            f"predicted stars matched within {window_px:.2f} px (need {MIN_MATCHES})",
            info=info,
        )
    R, res_px = _refit(v_obs, hip, catalog, px_per_arcsec, robust_iterations=ROBUST_ITERATIONS)
    tight = float(min(window_px, max(TIGHT_FLOOR_PX, TIGHT_N_SIGMA * _robust_rms_px(res_px))))
    info["tight_window_px"] = tight
    hip, info["n_predicted"] = _match_pass(q, v_obs, catalog, R, camera, tight)
    for _ in range(2):  # refit; matches the refit leaves beyond the tight window are dropped
        n = int(np.count_nonzero(hip >= 0))
        if n < MIN_MATCHES:
            return Identification.failed(
                METHOD,
                q.shape[0],
                f"{n} stars matched within the tight window {tight:.2f} px (need {MIN_MATCHES})",
                info=info,
            )
        R, res_px = _refit(v_obs, hip, catalog, px_per_arcsec)
        beyond = res_px > tight
        if not np.any(beyond):
            break
        hip[np.flatnonzero(hip >= 0)[beyond]] = -1
    else:
        return Identification.failed(
            METHOD, q.shape[0], f"the matches do not settle within the tight window {tight:.2f} px", info=info
        )
    res_arcsec = res_px / px_per_arcsec
    # per-axis σ of a direction: two components per star, three rotation parameters fitted
    sigma = float(np.sqrt(np.sum(res_arcsec**2) / max(2 * n - 3, 1)))
    if sigma_arcsec is not None:
        sigma = max(sigma, float(sigma_arcsec) / np.sqrt(2.0))
    cov = wahba_covariance_arcsec2(v_obs[hip >= 0], max(sigma, 1e-6))
    return Identification(
        status=IDENTIFIED,
        method=METHOD,
        hip=hip,
        R_cam_icrs=R,
        residual_rms_arcsec=float(np.sqrt(np.mean(res_arcsec**2))),
        info=info,
        attitude_covariance_arcsec2=cov,
    )


__all__ = ["match_predicted", "match_nearest", "wahba_covariance_arcsec2", "apparent_catalog", "METHOD", "MIN_MATCHES"]
