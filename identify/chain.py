"""The solve chain: Pyramid first; when it fails, NDSIA; then (optionally) refit the camera.

``method="auto"`` is the paper's recommended combination: the nominal
algorithm (Pyramid) answers while the camera is as believed; when Pyramid
fails or its post-fit checks fail, NDSIA, which tolerates focal-length and
optical-axis errors, takes over.

Beyond the paper (``improved=True``): once NDSIA has identified at least five
stars, a quick in-frame fit of the focal length and optical axis (pinhole,
with the attitude) corrects the camera, the observations are re-read through
the corrected camera, and Pyramid runs again to identify every remaining star.
Its answer is taken only when it agrees with every NDSIA identification.
"""
from __future__ import annotations

import time
from typing import Callable

import numpy as np
from scipy.optimize import least_squares

from startrack.attitude import angular_residuals_arcsec, rotation_from_axis_angle, solve_wahba_svd
from startrack.camera import Camera
from startrack.identify.result import FAILED, Identification

ARCSEC = np.pi / (180.0 * 3600.0)


def _get(db_or_factory):
    return db_or_factory() if callable(db_or_factory) else db_or_factory


def fit_pinhole_in_frame(q_px, r_icrs, R_init, camera: Camera, fit_principal_point: bool = True,
                         prior_pp_px: float | None = None):
    """Fit focal length, principal point and attitude to one frame's identified stars.

    Parameters
    ----------
    q_px : (M, 2)
        Pixel coordinates of the identified stars (as read with ``camera``).
    r_icrs : (M, 3)
        Their catalogue unit vectors.
    R_init : (3, 3)
        Starting ``R_cam_icrs``.
    camera : Camera
        The nominal camera (starting intrinsics; only pinhole terms are fitted).
    fit_principal_point : bool
        Fit cx, cy as well as f (needs stars spread over the field).
    prior_pp_px : float, optional
        1σ of a Gaussian prior holding the principal point near the nominal one;
        default 5 % of the imager's half width.

    Returns
    -------
    camera : Camera
        The corrected camera (same lens model; f, cx, cy replaced; fx = fy scaled together).
    R : (3, 3)
        Fitted attitude.
    rms_px : float
        RMS pixel residual of the fit.
    """
    q = np.asarray(q_px, float)
    r = np.asarray(r_icrs, float)
    f0, cx0, cy0 = camera.focal_length_px, camera.cx_px, camera.cy_px
    aspect = camera.fy_px / camera.fx_px
    prior = prior_pp_px if prior_pp_px is not None else 0.05 * camera.width_px / 2
    scale_px = 0.1  # residual unit, px: keeps the prior term commensurate

    def model(p):
        Rk = rotation_from_axis_angle(p[:3], np.linalg.norm(p[:3])) if np.any(p[:3]) else np.eye(3)
        v = r @ (Rk @ R_init).T
        f = f0 * (1 + p[3])
        cx = cx0 + (p[4] if fit_principal_point else 0.0)
        cy = cy0 + (p[5] if fit_principal_point else 0.0)
        return np.column_stack([f * v[:, 0] / v[:, 2] + cx, f * aspect * v[:, 1] / v[:, 2] + cy]), Rk

    def resid(p):
        pred, _ = model(p)
        res = ((pred - q) / scale_px).ravel()
        if fit_principal_point:
            res = np.concatenate([res, p[4:6] / prior / (scale_px / 0.1)])
        return res

    p0 = np.zeros(6)
    sol = least_squares(resid, p0, x_scale=np.array([1e-3, 1e-3, 1e-3, 1e-3, 1.0, 1.0]), method="lm")
    pred, Rk = model(sol.x)
    rms = float(np.sqrt(np.mean(np.sum((pred - q) ** 2, axis=1))))
    f = f0 * (1 + sol.x[3])
    intr = np.array(camera.intrinsics, float)
    intr[0], intr[1] = f, f * aspect
    if fit_principal_point:
        intr[2], intr[3] = cx0 + sol.x[4], cy0 + sol.x[5]
    return camera.with_intrinsics(intr), Rk @ R_init, rms


def refine_with_camera_fit(vectors_cam, ident: Identification, *, camera: Camera, catalog_vectors_of,
                           pyramid_db, sigma_arcsec: float, pyramid_kwargs: dict | None = None) -> Identification:
    """The "beyond the paper" step: in-frame camera fit, then Pyramid with the corrected camera.

    ``catalog_vectors_of(hip_array) -> (M, 3)`` maps HIP numbers to ICRS vectors.
    Returns a new Identification (``method`` gets a ``+refit`` suffix) or ``ident``
    unchanged when the fit or the second pass does not hold.
    """
    from startrack.identify.pyramid import identify_pyramid
    t0 = time.perf_counter()
    v = np.asarray(vectors_cam, float)
    sel = np.flatnonzero(ident.hip >= 0)
    if sel.size < 5:
        return ident
    q = camera.project(v)
    r = catalog_vectors_of(ident.hip[sel])
    fit_pp = sel.size >= 8
    cam2, R2, rms_px = fit_pinhole_in_frame(q[sel], r, ident.R_cam_icrs, camera, fit_principal_point=fit_pp)
    sigma_px = sigma_arcsec * ARCSEC * camera.focal_length_px
    if not np.isfinite(rms_px) or rms_px > 4 * max(sigma_px, 1e-3):
        ident.info["camera_fit"] = {"rejected": f"in-frame fit RMS {rms_px:.3f} px > 4σ"}
        return ident
    v2 = cam2.unproject(q)
    second = identify_pyramid(v2, _get(pyramid_db), sigma_arcsec=sigma_arcsec, **(pyramid_kwargs or {}))
    fit_info = {"focal_length_px": cam2.focal_length_px, "cx_px": cam2.cx_px, "cy_px": cam2.cy_px,
                "principal_point_fitted": bool(fit_pp), "rms_px": rms_px, "n_stars": int(sel.size)}
    out_hip = ident.hip.copy()
    if second.ok and np.all(second.hip[sel][second.hip[sel] >= 0] == ident.hip[sel][second.hip[sel] >= 0]):
        # Pyramid's ids must not contradict NDSIA's; keep NDSIA's where Pyramid left a star out
        out_hip = np.where(second.hip >= 0, second.hip, ident.hip)
        # a star that NDSIA and Pyramid gave to different observations would be a contradiction
        vals, counts = np.unique(out_hip[out_hip >= 0], return_counts=True)
        if np.any(counts > 1):
            out_hip = ident.hip.copy()
    fit_info["second_pass"] = "pyramid" if second.ok else f"pyramid failed: {second.reason}"
    sel2 = np.flatnonzero(out_hip >= 0)
    r2 = catalog_vectors_of(out_hip[sel2])
    R = solve_wahba_svd(v2[sel2], r2)
    res = angular_residuals_arcsec(R, v2[sel2], r2)
    dt = (time.perf_counter() - t0) * 1e3
    info = dict(ident.info)
    info["camera_fit"] = fit_info
    timings = dict(ident.timings_ms)
    timings["refit"] = dt
    timings["total"] = timings.get("total", 0.0) + dt
    return Identification(status=ident.status, method=ident.method + "+refit", hip=out_hip, R_cam_icrs=R,
                          residual_rms_arcsec=float(np.sqrt(np.mean(res ** 2))), reason="",
                          timings_ms=timings, info=info)


def identify_chain(vectors_cam, *, method: str = "auto", camera: Camera, catalog_vectors_of: Callable,
                   pyramid_db, nd_db, sigma_arcsec: float, improved: bool = True,
                   pyramid_kwargs: dict | None = None, ndsia_kwargs: dict | None = None) -> Identification:
    """Identify unit vectors with ``method`` in ``{"auto", "pyramid", "ndsia"}``.

    ``pyramid_db`` and ``nd_db`` may be databases or zero-argument callables that
    build them on first use (so that a Pyramid success never builds the triangle
    database). The result's ``method`` names the algorithm that answered
    (``"pyramid"``, ``"ndsia"`` or ``"ndsia+refit"``); ``info["chain"]`` lists
    what was tried, with reasons.
    """
    from startrack.identify.ndsia import identify_ndsia
    from startrack.identify.pyramid import identify_pyramid
    v = np.asarray(vectors_cam, float)
    if method not in ("auto", "pyramid", "ndsia"):
        raise ValueError(f"method must be auto, pyramid or ndsia, got {method!r}")
    tried = []
    t0 = time.perf_counter()
    if method in ("auto", "pyramid"):
        res = identify_pyramid(v, _get(pyramid_db), sigma_arcsec=sigma_arcsec, **(pyramid_kwargs or {}))
        tried.append(("pyramid", res.status, res.reason))
        if res.ok or method == "pyramid":
            res.info["chain"] = tried
            return res
    res = identify_ndsia(v, _get(nd_db), sigma_arcsec=sigma_arcsec, **(ndsia_kwargs or {}))
    tried.append(("ndsia", res.status, res.reason))
    if res.ok and improved:
        res = refine_with_camera_fit(v, res, camera=camera, catalog_vectors_of=catalog_vectors_of,
                                     pyramid_db=pyramid_db, sigma_arcsec=sigma_arcsec,
                                     pyramid_kwargs=pyramid_kwargs)
    res.info["chain"] = tried
    if not res.ok and method == "auto":
        res.reason = "; ".join(f"{m}: {r}" for m, s, r in tried if s == FAILED)
    res.timings_ms["chain_total"] = (time.perf_counter() - t0) * 1e3
    return res
