"""Outlier rejection of :func:`startrack.calibrate.solver.calibrate_camera`.

Annealing (robust rounds with the loss scale shrinking to the residual scale until it settles),
then rounds that set aside stars whose residual exceeds the robust (MAD) threshold, re-admit
those that fit again, and drop frames left with too few inliers; and the check that enough of
the final inlier set is left to fit.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from startrack.calibrate.matches import CalibrationError
from startrack.calibrate.model import StackedStars

if TYPE_CHECKING:
    from startrack.calibrate.lsq import _Fit

_MAD_TO_SIGMA = 1.4826


@dataclass(frozen=True)
class _Rejection:
    """Outlier-rejection thresholds (see :func:`calibrate_camera`)."""

    outlier_sigma: float
    max_residual_px: float
    min_stars_per_frame: int
    min_inlier_fraction: float
    min_dof: int


def _anneal(fit: _Fit, p, R_ref, max_rounds: int):
    """Robust rounds with the loss scale shrinking to the residual scale until it settles.

    The initial residuals are dominated by the wrong camera and attitudes, not by noise:
    no star is judged before this settles. Returns p, R_ref, the scale, the in-front mask
    and the last round number.
    """
    active = np.ones(fit.stars.n_frames, bool)
    res_w, _, front = fit.residuals(p, R_ref)
    inlier = front.copy()
    if not inlier.any():
        raise CalibrationError("no matched star is in front of the camera with the initial attitudes (R_init)")
    scale = _robust_scale(res_w[inlier])
    rnd = 0
    for rnd in range(max_rounds):
        fit.prior_scale = max(scale, 1e-6)
        p, R_ref = fit.solve(p, R_ref, inlier, active, fit.loss, max(scale, 1e-6), rnd, "robust")
        res_w, _, front = fit.residuals(p, R_ref)
        inlier = front
        new_scale = _robust_scale(res_w[inlier]) if inlier.any() else scale
        settled = new_scale > 0.7 * scale
        scale = new_scale
        if settled:
            break
    return p, R_ref, scale, front, rnd


def _reject_frames(stars: StackedStars, new_inlier, active, frame_reason, rej: _Rejection):
    """Frames left with too few inliers (or too small an inlier fraction) are deactivated, with a reason."""
    new_active = active.copy()
    for k in np.flatnonzero(active):
        sel = stars.frame == k
        n_in, n = int(new_inlier[sel].sum()), int(sel.sum())
        if n_in < rej.min_stars_per_frame:
            new_active[k], frame_reason[k] = (
                False,
                (f"only {n_in} of {n} stars fit the camera (need >= {rej.min_stars_per_frame})"),
            )
        elif n_in < rej.min_inlier_fraction * n:
            new_active[k], frame_reason[k] = (
                False,
                (f"only {n_in} of {n} stars fit the camera (< {rej.min_inlier_fraction:.0%}): misidentified?"),
            )
    return new_active


def _reject_outliers(fit: _Fit, rej: _Rejection, p, R_ref, scale, front, rnd: int, max_rounds: int):
    """Reject stars (re-admitting those that fit again) and frames left with too few, re-solve, repeat.

    Returns p, R_ref, the stars used (M,) bool, the active frames (K,) bool and each frame's rejection reason.
    """
    stars, P = fit.stars, fit.layout.size
    active = np.ones(stars.n_frames, bool)
    frame_reason = [""] * stars.n_frames
    inlier = front
    res_w, res_px, front = fit.residuals(p, R_ref)
    for rnd in range(rnd + 1, rnd + 1 + max_rounds):  # noqa: B020 (continues the round count of _anneal)
        use = inlier & active[stars.frame]
        n_used, k_used = int(use.sum()), int(np.unique(stars.frame[use]).size)
        dof_round = 2 * n_used - P - 3 * k_used
        if dof_round < rej.min_dof:
            break  # too few residual degrees of freedom to tell outliers from noise
        # the fitted residuals are smaller than the noise by sqrt(dof / m): undo that bias
        scale = _robust_scale(res_w[use]) * np.sqrt(2 * n_used / dof_round)
        norm_w = np.hypot(res_w[:, 0], res_w[:, 1])
        norm_px = np.hypot(res_px[:, 0], res_px[:, 1])
        new_inlier = front & (norm_w <= max(rej.outlier_sigma * scale, 1e-6)) & (norm_px <= rej.max_residual_px)
        new_active = _reject_frames(stars, new_inlier, active, frame_reason, rej)
        stable = np.array_equal(new_inlier & new_active[stars.frame], use) and np.array_equal(new_active, active)
        inlier, active = new_inlier, new_active
        if stable or not (inlier & active[stars.frame]).any():
            break
        p, R_ref = fit.solve(p, R_ref, inlier & active[stars.frame], active, fit.loss, max(scale, 1e-6), rnd, "robust")
        res_w, res_px, front = fit.residuals(p, R_ref)
    return p, R_ref, inlier & active[stars.frame], active, frame_reason


def _check_final_set(use, active, P: int, reports, data, frame_reason) -> int:
    """Residual degrees of freedom of the final inlier set (raises when nothing or too little is left)."""
    if not active.any() or not use.any():
        raise CalibrationError(
            "every frame was rejected: "
            + "; ".join(f"{reports[d[0]].name}: {frame_reason[k]}" for k, d in enumerate(data))
        )
    n_use, K_use = int(use.sum()), int(active.sum())
    dof = 2 * n_use - P - 3 * K_use
    if dof <= 0:
        raise CalibrationError(
            f"too few stars to constrain the model after outlier rejection: {n_use} stars in "
            f"{K_use} frames give {2 * n_use} residuals for {P + 3 * K_use} unknowns"
        )
    return dof


def _robust_scale(res_w) -> float:
    """Per-axis standard deviation from the median absolute residual (robust to outliers)."""
    return float(_MAD_TO_SIGMA * np.median(np.abs(res_w)))
