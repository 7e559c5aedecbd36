"""Single-frame camera fit: focal length, principal point and attitude from one frame's identified stars.

The same measurement model as the multi-frame :func:`startrack.calibrate.calibrate_camera`
(:func:`startrack.calibrate.model.residuals_and_jacobian`: mrcal projection and gradients, one
left rotation increment of the attitude), solved by a few Gauss–Newton steps with a Gaussian
prior holding the principal point near the starting one: in one frame the optical axis is
nearly degenerate with the attitude (only the perspective towards the field edge separates
them). This is the in-frame fit of identification (one camera fitter for in-frame and
multi-frame fits, docs/architecture.md).
"""
from __future__ import annotations

import numpy as np

from startrack.calibrate.model import IntrinsicsLayout, projection_residuals
from startrack.camera import Camera
from startrack.geometry import rotation_exp


def fit_frame(px, r_icrs, R_init, camera: Camera, *, fit_principal_point: bool = True,
              prior_pp_px: float | None = None, sigma_px: float = 0.1, iterations: int = 8):
    """Fit focal length, principal point and attitude to one frame's identified stars.

    One focal length ``f`` is fitted (fx = f, fy = f·a with a = fy/fx of ``camera`` kept),
    with cx, cy (optionally) and a small rotation of the attitude; the distortion terms of
    ``camera`` are kept. Pixels follow docs/architecture.md ((x, y), x right, y down, (0, 0)
    the centre of the top-left pixel); attitudes are ``R_cam_icrs`` (ICRS → camera).

    Parameters
    ----------
    px : (M, 2) float
        Pixel coordinates of the identified stars (as read with ``camera``), px.
    r_icrs : (M, 3) float
        Their catalogue unit vectors (ICRS).
    R_init : (3, 3) float
        Starting ``R_cam_icrs``.
    camera : Camera
        The starting (nominal) camera: starting f, cx, cy, the aspect ratio fy/fx and the
        distortion terms, which are kept.
    fit_principal_point : bool
        Fit cx, cy as well as f (needs stars spread over the field).
    prior_pp_px : float, optional
        1σ (px) of a Gaussian prior holding the principal point near the starting one;
        default 5 % of half the imager width.
    sigma_px : float
        1σ centroid error (px) per image axis, weighting the stars against the prior.
    iterations : int
        Gauss–Newton steps at most (stops earlier once the step is negligible).

    Returns
    -------
    camera : Camera
        The fitted camera (same lens model; fx, fy, cx, cy replaced, fy/fx and distortion kept).
    R : (3, 3)
        Fitted ``R_cam_icrs``.
    rms_px : float
        RMS pixel residual of the fit (norm per star), px.

    Raises
    ------
    ValueError
        Bad shapes, non-finite input, fewer than 3 stars, a non-positive ``sigma_px`` or
        ``prior_pp_px``, or a star behind the camera.
    """
    q, r, R = _check_inputs(px, r_icrs, R_init, sigma_px, prior_pp_px)
    prior = float(prior_pp_px) if prior_pp_px is not None else 0.05 * camera.width_px / 2
    layout = IntrinsicsLayout(camera.lensmodel, False, fit_principal_point, camera.fy_px / camera.fx_px,
                              fit_distortion=False)
    base = np.array(camera.intrinsics, float)
    p = layout.pack(base)
    p0 = p.copy()
    P = layout.size
    m = q.shape[0]
    sig = np.full(m, float(sigma_px))
    J = np.zeros((2 * m + (2 if fit_principal_point else 0), P + 3))
    if fit_principal_point:
        J[2 * m, 1] = J[2 * m + 1, 2] = 1.0 / prior
    for _ in range(iterations):
        res, J[:2 * m] = _linearise(layout, base, p, R, q, r, sig)
        if fit_principal_point:
            res = np.concatenate([res, (p[1:3] - p0[1:3]) / prior])
        step = _gauss_newton_step(J, res)
        p = p + step[:P]
        R = rotation_exp(step[P:]) @ R
        if np.max(np.abs(step[:P])) < 1e-6 and np.linalg.norm(step[P:]) < 1e-10:
            break
    res = projection_residuals(layout, layout.unpack(p, base), r @ R.T, q, sig)[0]
    rms_px = float(sigma_px * np.sqrt(2.0 * np.mean(res ** 2)))
    return camera.with_intrinsics(layout.unpack(p, base)), R, rms_px


def _check_inputs(px, r_icrs, R_init, sigma_px, prior_pp_px):
    """Validated (M, 2) pixels, (M, 3) unit vectors and an exact rotation."""
    q = np.asarray(px, float)
    r = np.asarray(r_icrs, float)
    R = np.asarray(R_init, float)
    if q.ndim != 2 or q.shape[1] != 2 or q.shape[0] < 3:
        raise ValueError(f"px must be (M, 2) with M >= 3 stars, got shape {q.shape}")
    if r.shape != (q.shape[0], 3):
        raise ValueError(f"r_icrs must be ({q.shape[0]}, 3) like px, got shape {r.shape}")
    if R.shape != (3, 3):
        raise ValueError(f"R_init must be (3, 3), got shape {R.shape}")
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(r)) and np.all(np.isfinite(R))):
        raise ValueError("px, r_icrs and R_init must be finite")
    if not sigma_px > 0:
        raise ValueError(f"sigma_px must be > 0, got {sigma_px}")
    if prior_pp_px is not None and not prior_pp_px > 0:
        raise ValueError(f"prior_pp_px must be > 0 (or None for the default), got {prior_pp_px}")
    r = r / np.linalg.norm(r, axis=1, keepdims=True)
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    if np.any((r @ R.T)[:, 2] <= 0):
        raise ValueError("a star is behind the camera with R_init (r_icrs · boresight <= 0)")
    return q, r, R


def _linearise(layout: IntrinsicsLayout, base, p, R, q, r, sigma_px):
    """Whitened residuals (2M,) and Jacobian (2M, P + 3) in the free intrinsics and a left rotation increment ω.

    The measurement model of :func:`startrack.calibrate.model.residuals_and_jacobian` at ω = 0
    (``R ← exp([ω×]) R``, so dv/dω = -[v×]), without its per-frame bookkeeping.
    """
    v = r @ R.T
    res, J_intr, dq_dv, w = projection_residuals(layout, layout.unpack(p, base), v, q, sigma_px)
    m = v.shape[0]
    minus_skew_v = np.zeros((m, 3, 3))
    minus_skew_v[:, 0, 1], minus_skew_v[:, 0, 2], minus_skew_v[:, 1, 2] = v[:, 2], -v[:, 1], v[:, 0]
    minus_skew_v[:, 1, 0], minus_skew_v[:, 2, 0], minus_skew_v[:, 2, 1] = -v[:, 2], v[:, 1], -v[:, 0]
    J_rot = (dq_dv @ minus_skew_v) * w[:, None, None]
    return res, np.concatenate([J_intr, J_rot], axis=2).reshape(2 * m, -1)


def _gauss_newton_step(J, res) -> np.ndarray:
    """The least-squares step ``-argmin |J δ + res|`` through column-scaled normal equations.

    Scaling every column to unit norm keeps the normal matrix well conditioned (f in px and the
    rotation in rad differ by ~10⁴); a fraction of lstsq's cost for these few columns.
    """
    scale = np.sqrt(np.einsum("ij,ij->j", J, J))
    scale[scale == 0] = 1.0
    Js = J / scale
    try:
        return -np.linalg.solve(Js.T @ Js, Js.T @ res) / scale
    except np.linalg.LinAlgError:
        return -np.linalg.lstsq(J, res, rcond=None)[0]
