"""Covariance of the intrinsics with the per-frame rotations marginalised, and the Cramér–Rao bound.

For residuals whitened by the centroid noise, the Gauss–Newton (Fisher) information of
the joint state ``[p, ω_0, ..., ω_K]`` has block-arrow form: a dense intrinsics block
``A = J_pᵀJ_p``, a 3×3 block ``C_k`` per frame and couplings ``B_k = J_p,kᵀ J_ω,k``.
The marginal covariance of the intrinsics is the inverse of the Schur complement

    S = A - Σ_k B_k C_k⁻¹ B_kᵀ,       Cov(p) = σ² S⁻¹,

which is what ``(JᵀJ)⁻¹`` restricted to the intrinsics would give, without forming it.
The optical-axis offset is nearly a rotation (only the perspective towards the field
edge separates them), so S is computed in column-normalised form to keep the
condition number honest.

:func:`attitude_bound` is the other marginal: the Cramér–Rao bound of one frame's
attitude with the pinhole terms (f, cx, cy) as nuisance parameters.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from startrack.calibrate.frame_fit import fit_frame_model
from startrack.calibrate.model import IntrinsicsLayout, StackedStars, convert_intrinsics, residuals_and_jacobian
from startrack.camera import Camera
from startrack.geometry import ARCSEC_PER_RAD

#: prior 1σ (px) standing for "no prior" on a free principal point: its information, 1/σ², is
#: ~1e-18 of a single star's (σ ≈ 0.1 px), far below the bound's numerical precision
_NO_PRIOR_PP_PX = 1e9


@dataclass
class MarginalInformation:
    """Schur-complement information of the intrinsics.

    Attributes
    ----------
    information : (P, P)
        ``S`` in units of the whitened residuals (inverse covariance for σ = 1).
    covariance : (P, P)
        ``S⁻¹`` (inf on the diagonal where S is singular).
    condition_number : float
        Condition number of S after scaling it to unit diagonal (inf when singular).
    frame_rank_ok : bool
        Every frame's rotation block C_k was invertible.
    """

    information: np.ndarray
    covariance: np.ndarray
    condition_number: float
    frame_rank_ok: bool


def marginal_information(J_intr, J_rot, frame, n_frames: int) -> MarginalInformation:
    """Schur complement of the intrinsics from the Jacobian blocks.

    Parameters
    ----------
    J_intr : (M, 2, P)
        d residual / d intrinsics per star.
    J_rot : (M, 2, 3)
        d residual / d ω of each star's frame.
    frame : (M,) int
        Frame index of each star.
    n_frames : int
        Number of frames (rotation blocks).
    """
    M, _, P = J_intr.shape
    Ji = J_intr.reshape(M * 2, P)
    S = Ji.T @ Ji
    frame2 = np.repeat(frame, 2)
    Jr = J_rot.reshape(M * 2, 3)
    ok = True
    for k in range(n_frames):
        rows = frame2 == k
        if not rows.any():
            continue
        C = Jr[rows].T @ Jr[rows]
        B = Ji[rows].T @ Jr[rows]
        try:
            # a frame whose stars are (nearly) collinear leaves C_k rank-deficient: flag it
            Cinv_Bt = np.linalg.solve(C, B.T)
            if not np.all(np.isfinite(Cinv_Bt)) or np.linalg.cond(C) > 1e14:
                raise np.linalg.LinAlgError
        except np.linalg.LinAlgError:
            ok = False
            Cinv_Bt = np.linalg.pinv(C) @ B.T
        S -= B @ Cinv_Bt
    S = 0.5 * (S + S.T)
    d = np.sqrt(np.clip(np.diag(S), 0, None))
    if np.any(d == 0) or not ok:
        return MarginalInformation(S, np.full((P, P), np.inf), float("inf"), ok)
    Sn = S / np.outer(d, d)
    ev = np.linalg.eigvalsh(Sn)
    cond = float(ev[-1] / ev[0]) if ev[0] > 0 else float("inf")
    if not np.isfinite(cond) or cond > 1e14:
        return MarginalInformation(S, np.full((P, P), np.inf), float("inf"), ok)
    cov = np.linalg.inv(Sn) / np.outer(d, d)
    return MarginalInformation(S, 0.5 * (cov + cov.T), cond, ok)


def cramer_rao_bound(
    camera: Camera,
    R_cam_icrs_list,
    r_icrs_list,
    sigma_px: float,
    *,
    separate_fxfy: bool = False,
    fit_principal_point: bool = True,
    lensmodel: str | None = None,
) -> dict:
    """Cramér–Rao bound of the intrinsics for given stars and centroid noise.

    The bound is the inverse Fisher information of the free intrinsics with every frame's
    attitude a nuisance parameter (marginalised), at the true camera and attitudes,
    for independent Gaussian centroid errors of ``sigma_px`` per axis.

    Parameters
    ----------
    camera : Camera
        The true camera (the bound is evaluated there).
    R_cam_icrs_list : sequence of (3, 3)
        True attitude of each frame.
    r_icrs_list : sequence of (N_k, 3)
        ICRS unit vectors of the stars observed in each frame.
    sigma_px : float
        1σ centroid error per image axis, px.
    separate_fxfy, fit_principal_point : bool
        Which intrinsics are free (as in :func:`calibrate_camera`).
    lensmodel : str, optional
        Model to evaluate (default the camera's own).

    Returns
    -------
    dict
        ``names`` (free parameter names), ``covariance`` (P, P) and ``sigma`` (name → 1σ,
        in px for focal lengths and principal point), ``sigma_f_rel`` (σ_f / f),
        ``condition_number``.
    """
    if not sigma_px > 0:
        raise ValueError(f"sigma_px must be > 0, got {sigma_px}")
    Rs = [np.asarray(R, float) for R in R_cam_icrs_list]
    rs = [np.asarray(r, float).reshape(-1, 3) for r in r_icrs_list]
    if len(Rs) != len(rs) or not Rs:
        raise ValueError(f"need one attitude per star set and at least one frame, got {len(Rs)} and {len(rs)}")
    lensmodel = lensmodel or camera.lensmodel
    layout = IntrinsicsLayout(lensmodel, separate_fxfy, fit_principal_point, camera.fy_px / camera.fx_px)
    intr = np.array(camera.intrinsics)
    if lensmodel != camera.lensmodel:
        intr = convert_intrinsics(camera, lensmodel)
    frame = np.concatenate([np.full(len(r), k) for k, r in enumerate(rs)]).astype(int)
    r_all = np.concatenate(rs)
    stars = StackedStars(np.zeros((len(r_all), 2)), r_all, frame, np.full(len(r_all), float(sigma_px)), len(Rs))
    x = np.concatenate([layout.pack(intr), np.zeros(3 * len(Rs))])
    _, J_intr, J_rot = residuals_and_jacobian(x, stars, layout, intr, np.array(Rs))
    mi = marginal_information(J_intr, J_rot, frame, len(Rs))
    sig = np.sqrt(np.diag(mi.covariance))
    names = layout.names
    f0 = camera.focal_length_px
    sig_f = sig[0] if not separate_fxfy else float(np.sqrt(np.mean(sig[:2] ** 2)))
    return {
        "names": names,
        "covariance": mi.covariance,
        "sigma": dict(zip(names, map(float, sig))),
        "sigma_f_rel": float(sig_f / f0),
        "condition_number": mi.condition_number,
    }


def attitude_bound(
    camera: Camera,
    R_cam_icrs,
    r_icrs,
    sigma_px,
    *,
    fit_focal: bool = True,
    fit_principal_point: bool = True,
    prior_pp_px: float | None = None,
) -> np.ndarray:
    """Cramér–Rao bound of one frame's attitude from its stars, with f, cx, cy free as asked.

    The inverse Fisher information of the small rotation ``w`` about the camera x, y, z
    axes (``R ← exp([w×]) R``, as :class:`~startrack.calibrate.frame_fit.FrameFit`), at the
    true camera and attitude, for independent Gaussian centroid errors of ``sigma_px``
    per image axis, marginal over the free pinhole terms (their correlation with the
    attitude included). It is :func:`~startrack.calibrate.frame_fit.fit_frame_model`'s
    covariance at noise-free pixels (the stars projected by ``camera``), started at the
    truth, without robust weights: ``(JᵀJ)⁻¹`` of the whitened measurement model.

    Parameters
    ----------
    camera : Camera
        The true (actual) camera; its fy/fx and distortion are held.
    R_cam_icrs : (3, 3)
        True attitude, ICRS → camera.
    r_icrs : (M, 3)
        ICRS unit vectors of the stars observed (M >= 3, all in front of the camera).
    sigma_px : float or (M,)
        1σ centroid error per image axis, px (> 0).
    fit_focal, fit_principal_point : bool
        Whether f, and cx and cy, are free (unknown) or known.
    prior_pp_px : float, optional
        1σ (px) of a Gaussian prior on the principal point when it is free; None: no prior.

    Returns
    -------
    (3, 3) ndarray
        Covariance of ``w``, rad².

    Raises
    ------
    ValueError
        Fewer than 3 stars, bad shapes, non-finite input, a non-positive ``sigma_px`` or
        ``prior_pp_px``, or a star behind the camera.
    """
    r = np.asarray(r_icrs, float)
    R = np.asarray(R_cam_icrs, float)
    if r.ndim != 2 or r.shape[1] != 3 or r.shape[0] < 3:
        raise ValueError(f"r_icrs must be (M, 3) with M >= 3 stars, got shape {r.shape}")
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"R_cam_icrs must be a finite (3, 3) rotation, got shape {R.shape}")
    sig = np.asarray(sigma_px, float)
    if sig.ndim > 1 or (sig.ndim == 1 and sig.size != r.shape[0]) or not np.all(np.isfinite(sig) & (sig > 0)):
        raise ValueError(f"sigma_px must be > 0, a scalar or one per star ({r.shape[0]}), got {sigma_px!r}")
    v = r @ R.T
    if np.any(v[:, 2] <= 0):
        raise ValueError("a star is behind the camera (r_icrs · boresight <= 0)")
    px = camera.project(v)
    if not np.all(np.isfinite(px)):
        raise ValueError("a star does not project through the camera (non-finite pixel)")
    prior = _NO_PRIOR_PP_PX if prior_pp_px is None else prior_pp_px
    fit = fit_frame_model(
        px,
        r,
        R,
        camera,
        sigma_px=sig,
        fit_focal=fit_focal,
        fit_principal_point=fit_principal_point,
        prior_pp_px=prior,
        huber_k=np.inf,
        rescale="up",
    )
    cov = fit.rotation_covariance_rad2
    return 0.5 * (cov + cov.T)


def boresight_bound_arcsec(cov_rad2) -> float:
    """1σ of the boresight direction (arcsec) from a small-rotation covariance (rad², camera axes).

    The boresight (camera +z) moves under rotations about the camera x and y axes only, so its
    angular error has variance ``C_xx + C_yy``; returns ``sqrt(C_xx + C_yy) · ARCSEC_PER_RAD``.
    """
    C = np.asarray(cov_rad2, float)
    if C.shape != (3, 3):
        raise ValueError(f"cov_rad2 must be (3, 3), got shape {C.shape}")
    return float(np.sqrt(max(C[0, 0] + C[1, 1], 0.0)) * ARCSEC_PER_RAD)
