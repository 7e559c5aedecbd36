"""The solve chain's in-frame camera fit: focal length, principal point and attitude from one frame's stars.

:func:`fit_frame` uses the measurement model of :mod:`startrack.calibrate.frame_fit` (mrcal projection and
gradients, one left rotation increment of the attitude), solved by a few Gauss–Newton steps with a Gaussian
prior holding the principal point near the starting one: in one frame the optical axis is nearly degenerate
with the attitude (only the perspective towards the field edge separates them). Plain least squares with
one σ for every star (the chain's refit before its second Pyramid pass); for a pinhole camera one compiled
call (:func:`startrack.calibrate.frame_fit_kernels._fit_camera_pinhole`).
"""

from __future__ import annotations

import numpy as np

from startrack.calibrate.frame_fit import (
    _check_shapes,
    _compiled_layout,
    _gauss_newton_step,
    _kernel_args,
    _linearise,
    _normalised,
    _refuse,
)
from startrack.calibrate.model import IntrinsicsLayout, projection_residuals
from startrack.camera import Camera
from startrack.geometry import rotation_exp


def fit_frame(
    px,
    r_icrs,
    R_init,
    camera: Camera,
    *,
    fit_principal_point: bool = True,
    prior_pp_px: float | None = None,
    sigma_px: float = 0.1,
    iterations: int = 8,
):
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
    q, r, R = _check_shapes(px, r_icrs, R_init, sigma_px, prior_pp_px)
    prior = float(prior_pp_px) if prior_pp_px is not None else 0.05 * camera.width_px / 2
    layout = IntrinsicsLayout(
        camera.lensmodel, False, fit_principal_point, camera.fy_px / camera.fx_px, fit_distortion=False
    )
    base = np.array(camera.intrinsics, float)
    p = layout.pack(base)
    m = q.shape[0]
    sig = np.full(m, float(sigma_px))
    keep = np.ones(layout.size + 3, bool)
    prior_rows = (prior if fit_principal_point else None, None, True)
    fast = _fit_camera_compiled(layout, base, p, R, q, r, sig, prior_rows, keep, iterations)
    if fast is not None:
        p, R, mean_sq = fast
    else:  # another lens model, or a singular step: the numpy loop
        q, r, R = _normalised(q, r, R)
        p, R = _fit_camera_numpy(layout, base, p, R, q, r, sig, prior, iterations)
        res = projection_residuals(layout, layout.unpack(p, base), r @ R.T, q, sig)[0]
        mean_sq = np.mean(res**2)
    rms_px = float(sigma_px * np.sqrt(2.0 * mean_sq))
    return camera.with_intrinsics(layout.unpack(p, base)), R, rms_px


def _fit_camera_numpy(layout, base, p, R, q, r, sig, prior, iterations):
    """:func:`fit_frame`'s Gauss–Newton steps in numpy (any lens model): ``(p, R)``."""
    fit_pp = layout.fit_principal_point
    p0 = p.copy()
    P = layout.size
    m = q.shape[0]
    J = np.zeros((2 * m + (2 if fit_pp else 0), P + 3))
    if fit_pp:
        J[2 * m, 1] = J[2 * m + 1, 2] = 1.0 / prior
    for _ in range(iterations):
        res, J[: 2 * m] = _linearise(layout, base, p, R, q, r, sig)
        if fit_pp:
            res = np.concatenate([res, (p[1:3] - p0[1:3]) / prior])
        step = _gauss_newton_step(J, res)
        p = p + step[:P]
        R = rotation_exp(step[P:]) @ R
        if np.max(np.abs(step[:P])) < 1e-6 and np.linalg.norm(step[P:]) < 1e-10:
            break
    return p, R


def _fit_camera_compiled(layout, base, p, R, q, r, sig, prior_rows, keep, iterations):
    """:func:`fit_frame` compiled for a pinhole camera in one call
    (:func:`startrack.calibrate.frame_fit_kernels._fit_camera_pinhole`: the inputs' checks, the iterations and
    the residuals' mean square): ``(p, R, mean square)``, or None (another lens model, a singular step).
    Raises ValueError for the inputs :func:`fit_frame` refuses."""
    if not _compiled_layout(layout):
        return None
    from startrack.calibrate.frame_fit_kernels import IRLS_DONE, IRLS_SINGULAR, _fit_camera_pinhole

    m = q.shape[0]
    p_out, R_out = np.empty_like(p), np.empty((3, 3))
    status, mean_sq = _fit_camera_pinhole(
        *_kernel_args(layout, base, p, R, q, r, sig, prior_rows, keep, np.inf, False),
        int(iterations),
        1e-6,
        1e-10,
        np.empty((m, 3)),
        np.empty((3, 3)),
        p_out,
        R_out,
    )
    if status == IRLS_SINGULAR:
        return None
    if status != IRLS_DONE:
        _refuse(status)
    return p_out, R_out, float(mean_sq)


__all__ = ["fit_frame"]
