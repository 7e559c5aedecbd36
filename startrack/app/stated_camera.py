"""The attitude covariance of a held-camera answer, marginal over the camera's *stated* uncertainty.

The final fit (``Solver._final_fit``, :func:`startrack.calibrate.select_frame_model`) chooses the
camera model with wide priors: the principal point is freed when the stars show that it moved,
which a calibrated camera's small σ would hide (a prior of 0.35 px cannot move 10 px, so a camera
that drifted after its calibration would keep its whole offset). When that choice held camera
terms, the answer's covariance is marginal over them as uncertain as the priors say; for a camera
whose model states its calibrated σ (:mod:`startrack.camera_uncertainty`) this module redoes that
marginalisation with the stated σ instead, so that the σ of an answer on a calibrated camera is the
calibration's, not the 3 % rule's (docs/architecture.md, "the attitude σ of an answer").
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from startrack.calibrate.frame_fit import FrameFit, fit_frame_model, held_attitude_covariance_rad2
from startrack.camera import Camera


def marginal_over_stated(
    fit: FrameFit,
    px,
    r_icrs,
    camera: Camera,
    *,
    sigma_px,
    focal_uncertainty: float,
    oa_uncertainty_px: float,
    rescale: str = "up",
    huber_k: float = 3.0,
) -> FrameFit:
    """``fit`` with its held terms marginalised over ``focal_uncertainty`` and ``oa_uncertainty_px``.

    Parameters
    ----------
    fit : FrameFit
        The chosen model of :func:`startrack.calibrate.select_frame_model` on ``px``, ``r_icrs``.
    px : (M, 2)
        The stars' pixels.
    r_icrs : (M, 3)
        Their catalogue (or apparent) directions.
    camera : Camera
        The camera the fit started from (its terms are the priors' means).
    sigma_px : float or (M,)
        Centroid 1σ per axis, px, as given to the fit.
    focal_uncertainty : float
        1σ of f as a fraction of it.
    oa_uncertainty_px : float
        1σ of cx and cy, px.
    rescale, huber_k
        As given to the fit.

    Returns
    -------
    FrameFit
        ``fit`` itself when every term was fitted (its covariance is the data's), else a copy
        whose ``marginal_rotation_covariance_rad2`` is ``C + Δw Δwᵀ`` of the fit with every term
        free under the stated priors (:func:`startrack.calibrate.frame_fit.held_attitude_covariance_rad2`).
    """
    if fit.marginal_rotation_covariance_rad2 is None:
        return fit
    full = fit_frame_model(
        px,
        r_icrs,
        fit.R_cam_icrs,
        camera,
        sigma_px=sigma_px,
        fit_focal=True,
        fit_principal_point=True,
        prior_pp_px=max(float(oa_uncertainty_px), 1e-3),
        prior_f_px=max(float(focal_uncertainty), 1e-6) * camera.focal_length_px,
        huber_k=huber_k,
        rescale=rescale,
    )
    C = held_attitude_covariance_rad2(np.asarray(fit.R_cam_icrs, float), full)
    return replace(fit, marginal_rotation_covariance_rad2=C)
