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
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from startrack.calibrate.model import IntrinsicsLayout, StackedStars, convert_intrinsics, residuals_and_jacobian
from startrack.camera import Camera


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


def cramer_rao_bound(camera: Camera, R_cam_icrs_list, r_icrs_list, sigma_px: float, *,
                     separate_fxfy: bool = False, fit_principal_point: bool = True,
                     lensmodel: str | None = None) -> dict:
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
    return {"names": names, "covariance": mi.covariance, "sigma": dict(zip(names, map(float, sig))),
            "sigma_f_rel": float(sig_f / f0), "condition_number": mi.condition_number}
