"""The attitude error of an answer against the Cramér–Rao bound its stars allow, and against its own σ.

For a record with an answer, the bound is
:func:`startrack.calibrate.covariance.attitude_bound` for the identified observations
that are truly stars (the truth says which; their true directions), at the true
(actual) camera and attitude, with the run's centroid σ per image axis. Two bounds are
recorded: with f, cx and cy free beside the rotation (the camera unknown, as the issue
defines the bound) and with the camera known (rotation only). The boresight (camera
+z) moves under rotations about the camera x and y axes, so its 1σ is
``sqrt(C_xx + C_yy)`` (:func:`~startrack.calibrate.covariance.boresight_bound_arcsec`).
Fields added to a record (None where there is no answer, fewer than 3 true stars or
no σ):

``boresight_bound_arcsec``, ``boresight_bound_known_camera_arcsec``
    1σ of the boresight the stars allow, camera free / known (arcsec).
``boresight_error_over_bound``, ``boresight_error_over_known_camera_bound``
    The record's boresight error over those bounds.
``boresight_error_over_sigma``
    The boresight error over the answer's own 1σ, from
    ``Identification.attitude_covariance_arcsec2`` (None when the algorithm gives none).
``bound_n_stars``, ``bound_sigma_px``
    The true stars the bound used and their (median) centroid σ per axis (px); with the scene's
    ``[optics] position_scatter_px`` added in quadrature where it has one.
"""

from __future__ import annotations

import math

import numpy as np

from startrack.app.truth import MATCH_RADIUS_PX, nearest_true_hip, truth_star_trails

BOUND_KEYS = (
    "boresight_bound_arcsec",
    "boresight_bound_known_camera_arcsec",
    "boresight_error_over_bound",
    "boresight_error_over_known_camera_bound",
    "boresight_error_over_sigma",
    "bound_n_stars",
    "bound_sigma_px",
)


def empty_fields() -> dict:
    """Every bound field, None."""
    return dict.fromkeys(BOUND_KEYS)


def bounds_arcsec(camera, R_true, r_icrs, sigma_px, cache: dict | None = None) -> tuple[float, float] | None:
    """``(free-camera, known-camera)`` boresight bounds (arcsec) of stars ``r_icrs`` (M, 3), or None.

    None when fewer than 3 stars or σ is not positive. ``cache`` (a dict, one per run)
    keeps the bounds of a star set already seen (several algorithms often answer with the
    same stars); the key is the stars' vectors and σ.
    """
    from startrack.calibrate.covariance import attitude_bound, boresight_bound_arcsec

    r = np.asarray(r_icrs, float).reshape(-1, 3)
    sig = np.broadcast_to(np.asarray(sigma_px, float), (r.shape[0],))
    if r.shape[0] < 3 or not np.all(np.isfinite(sig) & (sig > 0)):
        return None
    order = np.lexsort(r.T)
    key = (r[order].tobytes(), np.ascontiguousarray(sig[order]).tobytes())
    if cache is not None and key in cache:
        return cache[key]
    free = boresight_bound_arcsec(attitude_bound(camera, R_true, r, sig, fit_focal=True, fit_principal_point=True))
    known = boresight_bound_arcsec(attitude_bound(camera, R_true, r, sig, fit_focal=False, fit_principal_point=False))
    out = (free, known)
    if cache is not None:
        cache[key] = out
    return out


def _ratio(a, b):
    return float(a / b) if a is not None and b is not None and b > 0 and math.isfinite(b) else None


def own_sigma_arcsec(cov_arcsec2) -> float | None:
    """The answer's boresight 1σ, ``sqrt(C_xx + C_yy)`` (arcsec), from its (3, 3) covariance (arcsec²), or None."""
    if cov_arcsec2 is None:
        return None
    C = np.asarray(cov_arcsec2, float)
    if C.shape != (3, 3) or not np.all(np.isfinite(C[:2, :2])):
        return None
    v = C[0, 0] + C[1, 1]
    return float(np.sqrt(v)) if v > 0 else None


def bound_fields(record: dict, camera, R_true, r_icrs, sigma_px, cov_arcsec2=None, cache=None) -> dict:
    """The bound fields (see the module) of a record with boresight error ``record["boresight_error_arcsec"]``."""
    out = empty_fields()
    err = record.get("boresight_error_arcsec")
    if not record.get("ok") or err is None:
        return out
    out["boresight_error_over_sigma"] = _ratio(err, own_sigma_arcsec(cov_arcsec2))
    r = np.asarray(r_icrs, float).reshape(-1, 3)
    b = bounds_arcsec(camera, R_true, r, sigma_px, cache)
    if b is None:
        return out
    out.update(
        boresight_bound_arcsec=b[0],
        boresight_bound_known_camera_arcsec=b[1],
        boresight_error_over_bound=_ratio(err, b[0]),
        boresight_error_over_known_camera_bound=_ratio(err, b[1]),
        bound_n_stars=int(r.shape[0]),
        bound_sigma_px=float(np.median(sigma_px)),
    )
    return out


def true_stars_of_image(
    qx, qy, hip, truth: dict, actual, R_true, centroids=None, nearest_star=None, radius_px: float = MATCH_RADIUS_PX
):
    """The true directions and centroid σ of a frame's identified centroids that are truly stars.

    Parameters
    ----------
    qx, qy : (N,)
        Centroids (px) the answer refers to; ``hip`` (N,) their HIP (-1: not identified).
    truth : dict
        The frame's truth record (``stars``: ``x``, ``y`` in px, projected by the actual camera).
    actual : Camera
        The actual camera; ``R_true`` the true attitude.
    centroids : (x (K,), y (K,), sigma_px (K,)) or None
        Every centroid of the frame with the centroider's per-star σ (px per axis), when it gives one.
    nearest_star : (N,) int or None
        Each of ``qx, qy``'s nearest truth star (row of ``stars``, -1: none) when already known
        (:attr:`startrack.app.truth.TruthMatch.nearest_star`); None: found here.
    radius_px : float
        The truth match radius (:func:`startrack.app.truth.match_radius_px`).

    Returns
    -------
    r_icrs : (M, 3)
        The true ICRS directions of the truth stars nearest (within ``radius_px`` of
        their positions, or of their trails on a trailed frame) to identified centroids (each
        truth star once).
    sigma_px : (M,) or float or None
        The centroider's σ of those centroids (a centroid within 0.5 px of the identified one), else
        the measured scatter of the centroids about the truth positions, per axis (RMS over both
        axes); None when no star matched.
    """
    from scipy.spatial import cKDTree

    stars = truth.get("stars", [])
    ident = np.asarray(hip) >= 0
    q = np.column_stack([np.asarray(qx, float), np.asarray(qy, float)])[ident]
    if not stars or q.shape[0] == 0:
        return np.zeros((0, 3)), None
    tx = np.array([[s["x"], s["y"]] for s in stars], float)
    if nearest_star is not None:
        idx = np.asarray(nearest_star, np.int64)[ident]
    else:  # trails too
        idx = nearest_true_hip(q, tx, np.arange(len(stars)), radius_px, truth_star_trails(truth))
    near = idx >= 0
    idx, keep = np.unique(idx[near], return_index=True)
    q = q[near][keep]
    r = actual.unproject(tx[idx]) @ np.asarray(R_true, float)  # camera → ICRS
    sig = None
    if centroids is not None and centroids[2] is not None and len(centroids[0]):
        cx, cy, cs = (np.asarray(a, float) for a in centroids)
        dc, ic = cKDTree(np.column_stack([cx, cy])).query(q, k=1)
        if np.all(dc <= 0.5) and np.all(np.isfinite(cs[ic]) & (cs[ic] > 0)):
            sig = cs[ic]
    if sig is None and q.shape[0]:
        sig = float(np.sqrt(np.mean((q - tx[idx]) ** 2)))
    return r, sig
