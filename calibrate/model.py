"""The calibration's measurement model: pixel reprojection residuals and their Jacobian.

Conventions
-----------
* Pixels follow docs/architecture.md ((x, y), x right, y down, (0, 0) the centre of the top-left pixel).
* The state is ``[intrinsics..., ω_0, ω_1, ...]``: the *free* intrinsics (see
  :class:`IntrinsicsLayout`) followed by one rotation vector ``ω_k`` (rad) per frame, a
  left perturbation of that frame's reference attitude: ``R_k = exp([ω_k×]) R_ref_k``.
  The reference is re-centred between solves so that ``ω`` stays small.
* Residual of star ``i`` (frame ``k``): ``(project(R_k r_i) - q_obs_i) / sigma_px_i``, two
  numbers (x, y) per star, in units of the star's 1σ centroid noise (px when sigma is 1).

Projections and their gradients are mrcal's (``mrcal.project(..., get_gradients=True)``);
nothing here reimplements a lens model.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import mrcal
import numpy as np

from startrack.geometry import rotation_exp, skew

# distortion term names of the OPENCV lens models (mrcal order)
_OPENCV_TERMS = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4")

MODEL_LENSMODELS = {
    "pinhole": "LENSMODEL_PINHOLE",
    "opencv4": "LENSMODEL_OPENCV4",
    "opencv5": "LENSMODEL_OPENCV5",
    "opencv8": "LENSMODEL_OPENCV8",
}


def distortion_names(lensmodel: str) -> tuple[str, ...]:
    """Names of the distortion terms of an mrcal lens model (``()`` for a pinhole)."""
    n = mrcal.lensmodel_num_params(lensmodel) - 4
    if n and not lensmodel.startswith("LENSMODEL_OPENCV"):
        raise ValueError(f"calibration supports LENSMODEL_PINHOLE and LENSMODEL_OPENCVn, got {lensmodel}")
    return _OPENCV_TERMS[:n]


@dataclass(frozen=True)
class IntrinsicsLayout:
    """Which intrinsics are free, and how the free vector maps to mrcal's intrinsics.

    With ``separate_fxfy=False`` a single focal length ``f`` is fitted and
    ``fy = f * aspect`` with ``aspect = fy/fx`` of the starting camera (1 for square pixels).

    Attributes
    ----------
    lensmodel : str
        mrcal lens model of the fitted camera.
    separate_fxfy : bool
        Fit fx and fy separately (else one ``f``).
    fit_principal_point : bool
        Fit cx, cy (else they stay at the starting values).
    aspect : float
        fy / fx kept fixed when ``separate_fxfy`` is False.
    fit_distortion : bool
        Fit the lens model's distortion terms (else they stay at the starting values).
    """

    lensmodel: str
    separate_fxfy: bool = False
    fit_principal_point: bool = True
    aspect: float = 1.0
    fit_distortion: bool = True

    @cached_property
    def names(self) -> tuple[str, ...]:
        n = ("fx", "fy") if self.separate_fxfy else ("f",)
        if self.fit_principal_point:
            n += ("cx", "cy")
        return n + (distortion_names(self.lensmodel) if self.fit_distortion else ())

    @property
    def size(self) -> int:
        return len(self.names)

    def pack(self, intrinsics) -> np.ndarray:
        """Free parameter vector of full mrcal intrinsics."""
        intr = np.asarray(intrinsics, float)
        p = [intr[0], intr[1]] if self.separate_fxfy else [intr[0]]
        if self.fit_principal_point:
            p += [intr[2], intr[3]]
        return np.concatenate([p, intr[4:] if self.fit_distortion else []])

    def unpack(self, p, base_intrinsics) -> np.ndarray:
        """Full mrcal intrinsics from the free vector ``p`` (fixed values from ``base_intrinsics``)."""
        p = np.asarray(p, float)
        intr = np.array(base_intrinsics, float)
        j = 0
        if self.separate_fxfy:
            intr[0], intr[1] = p[0], p[1]
            j = 2
        else:
            intr[0], intr[1] = p[0], p[0] * self.aspect
            j = 1
        if self.fit_principal_point:
            intr[2], intr[3] = p[j], p[j + 1]
            j += 2
        if self.fit_distortion:
            intr[4:] = p[j:]
        return intr

    def reduce_gradient(self, dq_dintr: np.ndarray) -> np.ndarray:
        """Map mrcal's ``dq/dintrinsics`` (..., 2, 4 + n) to ``dq/dp`` (..., 2, size)."""
        g = dq_dintr
        cols = [g[..., 0:1], g[..., 1:2]] if self.separate_fxfy else [g[..., 0:1] + self.aspect * g[..., 1:2]]
        if self.fit_principal_point:
            cols.append(g[..., 2:4])
        if self.fit_distortion:
            cols.append(g[..., 4:])
        return np.concatenate(cols, axis=-1)


def left_jacobian(omega) -> np.ndarray:
    """SO(3) left Jacobian J_l(ω) (..., 3, 3): exp([(ω+δ)×]) ≈ exp([(J_l δ)×]) exp([ω×])."""
    w = np.asarray(omega, float)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = th < 1e-6
    th_safe = np.where(small, 1.0, th)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(th_safe)) / th_safe**2)
    c = np.where(small, 1.0 / 6.0 - th**2 / 120.0, (th_safe - np.sin(th_safe)) / th_safe**3)
    return np.eye(3) + b * K + c * (K @ K)


@dataclass
class StackedStars:
    """All stars of all frames in one set of arrays (the solver's view of the data).

    Attributes
    ----------
    px : (M, 2)
        Observed centroids, px.
    r_icrs : (M, 3)
        Matched catalogue unit vectors (ICRS).
    frame : (M,) int
        Index (into the solved frames) of each star's frame.
    sigma_px : (M,)
        1σ centroid noise per axis (residuals are divided by it).
    n_frames : int
    """

    px: np.ndarray
    r_icrs: np.ndarray
    frame: np.ndarray
    sigma_px: np.ndarray
    n_frames: int

    def subset(self, mask) -> StackedStars:
        mask = np.asarray(mask, bool)
        return StackedStars(self.px[mask], self.r_icrs[mask], self.frame[mask], self.sigma_px[mask], self.n_frames)


def camera_vectors(stars: StackedStars, R_ref: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """Camera-frame vectors ``R_k r_i`` (M, 3) with ``R_k = exp([ω_k×]) R_ref_k``."""
    R = rotation_exp(omega) @ R_ref
    return np.einsum("mij,mj->mi", R[stars.frame], stars.r_icrs)


def project_with_gradients(lensmodel: str, intrinsics, v_cam):
    """mrcal projection ``q`` (M, 2) and its gradients dq/dv (M, 2, 3), dq/dintrinsics (M, 2, 4+n)."""
    q, dq_dv, dq_di = mrcal.project(
        np.ascontiguousarray(v_cam), lensmodel, np.ascontiguousarray(intrinsics), get_gradients=True
    )
    return q, dq_dv, dq_di


def projection_residuals(layout: IntrinsicsLayout, intrinsics, v_cam, px, sigma_px):
    """The measurement model at given camera-frame vectors: mrcal projection, whitened residuals, gradients.

    Parameters
    ----------
    layout : IntrinsicsLayout
    intrinsics : (4 + n,)
        Full mrcal intrinsics.
    v_cam : (M, 3)
        Camera-frame directions of the stars.
    px : (M, 2)
        Observed centroids, px.
    sigma_px : (M,)
        1σ centroid noise per axis, px.

    Returns
    -------
    res : (2M,)
        ``(project(v) - px) / sigma`` flattened star by star (x then y).
    J_intr : (M, 2, P)
        d res / d free intrinsics.
    dq_dv : (M, 2, 3)
        d project / d v (px per unit of v, not whitened).
    w : (M,)
        ``1 / sigma_px``.
    """
    q, dq_dv, dq_di = project_with_gradients(layout.lensmodel, intrinsics, v_cam)
    w = 1.0 / sigma_px
    res = ((q - px) * w[:, None]).ravel()
    J_intr = layout.reduce_gradient(dq_di) * w[:, None, None]
    return res, J_intr, dq_dv, w


def residuals_and_jacobian(
    x, stars: StackedStars, layout: IntrinsicsLayout, base_intrinsics, R_ref, want_jacobian: bool = True
):
    """Whitened residuals (2M,) and, optionally, the Jacobian blocks.

    Returns
    -------
    res : (2M,)
        ``(q_pred - q_obs) / sigma`` flattened star by star (x then y).
    J_intr : (M, 2, P) or None
        d res / d free intrinsics.
    J_rot : (M, 2, 3) or None
        d res / d ω of the star's own frame (the Jacobian's only non-zero rotation block).
    """
    P = layout.size
    intr = layout.unpack(x[:P], base_intrinsics)
    omega = x[P:].reshape(stars.n_frames, 3)
    v = camera_vectors(stars, R_ref, omega)
    res, J_intr, dq_dv, w = projection_residuals(layout, intr, v, stars.px, stars.sigma_px)
    if not want_jacobian:
        return res, None, None
    # dv/dω = -[v×] J_l(ω)  (left perturbation of the frame's rotation)
    dv_dw = -skew(v) @ left_jacobian(omega)[stars.frame]
    J_rot = (dq_dv @ dv_dw) * w[:, None, None]
    return res, J_intr, J_rot


def assemble_jacobian(J_intr, J_rot, frame, n_frames: int, sparse: bool):
    """Full Jacobian (2M, P + 3K) from its blocks, dense ndarray or scipy CSR matrix."""
    M, _, P = J_intr.shape
    n = P + 3 * n_frames
    if not sparse:
        J = np.zeros((2 * M, n))
        J[:, :P] = J_intr.reshape(2 * M, P)
        rows = np.arange(2 * M)
        cols = P + 3 * np.repeat(frame, 2)[:, None] + np.arange(3)
        J[rows[:, None], cols] = J_rot.reshape(2 * M, 3)
        return J
    from scipy.sparse import csr_matrix

    rows = np.repeat(np.arange(2 * M), P + 3)
    cols_i = np.broadcast_to(np.arange(P), (2 * M, P))
    cols_r = P + 3 * np.repeat(frame, 2)[:, None] + np.arange(3)
    cols = np.concatenate([cols_i, cols_r], axis=1).ravel()
    vals = np.concatenate([J_intr.reshape(2 * M, P), J_rot.reshape(2 * M, 3)], axis=1).ravel()
    return csr_matrix((vals, (rows, cols)), shape=(2 * M, n))


def lensmodel_of(model: str | None, initial_lensmodel: str) -> str:
    """mrcal lens model for ``model`` (``"pinhole"``, ``"opencv4"``, ``"opencv5"``, ``"opencv8"``, an
    mrcal name, or None for the starting camera's own)."""
    if model is None:
        lm = initial_lensmodel
    elif model.lower() in MODEL_LENSMODELS:
        lm = MODEL_LENSMODELS[model.lower()]
    elif model in MODEL_LENSMODELS.values():
        lm = model
    else:
        raise ValueError(f"model must be one of {sorted(MODEL_LENSMODELS)} (or None), got {model!r}")
    distortion_names(lm)  # supported?
    return lm


def convert_intrinsics(camera, lensmodel: str) -> np.ndarray:
    """The camera's intrinsics in another pinhole/OPENCV model: distortion padded with zeros.

    Raises ValueError when that would drop a non-zero distortion term.
    """
    n = mrcal.lensmodel_num_params(lensmodel) - 4
    dist = np.asarray(camera.intrinsics[4:], float)
    if dist.size > n and np.any(dist[n:] != 0):
        raise ValueError(
            f"cannot start a {lensmodel} fit from a {camera.lensmodel} camera: it would drop the "
            f"non-zero distortion terms {dist[n:].tolist()}"
        )
    out = np.zeros(4 + n)
    out[:4] = camera.intrinsics[:4]
    k = min(n, dist.size)
    out[4 : 4 + k] = dist[:k]
    return out
