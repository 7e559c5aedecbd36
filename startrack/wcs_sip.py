"""SIP polynomials of a distorted camera: the TAN-SIP part of :func:`startrack.wcs.wcs_from_camera`.

:func:`camera_sip` fits the SIP polynomials (pixel → TAN plane, and their inverse AP/BP) linearly
to mrcal's projection of a camera over its imager; :func:`default_sip_degree` picks the lowest degree
whose fit is within :data:`SIP_TOLERANCE_PX`. Pixels are startrack's 0-based ones (docs/architecture.md).
"""

from __future__ import annotations

import numpy as np

from startrack.camera import Camera
from startrack.geometry import east_north, vectors_to_radec

SIP_START_DEGREE = {"LENSMODEL_OPENCV4": 3, "LENSMODEL_OPENCV5": 3, "LENSMODEL_OPENCV8": 4, "LENSMODEL_OPENCV12": 4}
"""The lowest SIP degree tried for a lens model (:func:`default_sip_degree` raises it until the fit is good)."""
MAX_SIP_DEGREE = 9
SIP_TOLERANCE_PX = 0.02
"""Largest pixel error of an automatically chosen SIP polynomial over the imager (0.02 px: ~1.4″ at 70″/px)."""


def _check_sip_degree(sip_degree) -> int:
    d = int(sip_degree)
    if d != sip_degree or not 2 <= d <= MAX_SIP_DEGREE:
        raise ValueError(f"SIP degree must be an integer in [2, {MAX_SIP_DEGREE}], got {sip_degree!r}")
    return d


def _pinhole_cd_deg(camera: Camera, R) -> np.ndarray:
    """CD (deg/px) of the pinhole part of ``camera`` with attitude ``R``, tangent point on the optical axis."""
    e, n = east_north(*vectors_to_radec(R[2]))
    return np.degrees(1.0) * np.array(
        [[e @ R[0] / camera.fx_px, e @ R[1] / camera.fy_px], [n @ R[0] / camera.fx_px, n @ R[1] / camera.fy_px]]
    )


def _sip_exponents(degree: int, lowest: int) -> list[tuple[int, int]]:
    return [(p, t - p) for t in range(lowest, degree + 1) for p in range(t + 1)]


def _fit_polynomial(u, v, du, dv, degree: int, lowest: int, scale: float):
    """Least-squares polynomials ``du ≈ Σ a_pq u^p v^q``, ``dv ≈ Σ b_pq u^p v^q`` (lowest ≤ p+q ≤ degree).

    Fitted in units of ``scale`` px (conditioning); returned as (degree+1, degree+1) arrays in px
    units (astropy's ``Sip`` layout, ``a[p, q]``) and the largest error of the fit (px).
    """
    exps = _sip_exponents(degree, lowest)
    un, vn = u / scale, v / scale
    M = np.column_stack([un**p * vn**q for p, q in exps])
    coef, *_ = np.linalg.lstsq(M, np.column_stack([du, dv]) / scale, rcond=None)
    err_px = float(np.max(np.hypot(*(M @ coef * scale - np.column_stack([du, dv])).T)))
    a = np.zeros((2, degree + 1, degree + 1))
    for (p, q), c in zip(exps, coef):
        a[:, p, q] = c * scale ** (1 - p - q)
    return a[0], a[1], err_px


def camera_sip(camera: Camera, sip_degree: int, grid_n: int = 33):
    """SIP polynomials (pixel → TAN plane and back) of a distorted camera, fitted linearly to mrcal.

    The TAN plane is the camera's own pinhole (``fx, fy, cx, cy`` without distortion): a pixel ``q``
    seen in direction ``d = camera.unproject(q)`` lies at ``p = (fx·dx/dz + cx, fy·dy/dz + cy)`` on it,
    so ``A, B`` fit ``p − q`` as polynomials of degree 2…``sip_degree`` in ``q − (cx, cy)`` and
    ``AP, BP`` (degree 1…``sip_degree``, astrometry.net's layout) fit ``q − p`` in ``p − (cx, cy)``,
    both on a ``grid_n × grid_n`` grid spanning the imager's outer pixel edges.

    Returns
    -------
    a, b, ap, bp : (d+1, d+1) float
        Coefficients in pixel units (``a[p, q]`` multiplies ``u^p v^q``), as :class:`astropy.wcs.Sip` takes them.
    max_error_px : float
        Largest error of the forward (A, B) fit over the grid.
    """
    d = _check_sip_degree(sip_degree)
    if camera.is_pinhole:
        raise ValueError("a pinhole camera has no distortion: its WCS is a plain TAN")
    gx = np.linspace(-0.5, camera.width_px - 0.5, int(grid_n))
    gy = np.linspace(-0.5, camera.height_px - 0.5, int(grid_n))
    q = np.stack(np.meshgrid(gx, gy), axis=-1).reshape(-1, 2)
    v = camera.unproject(q)
    c = np.array([camera.cx_px, camera.cy_px])
    p = v[:, :2] / v[:, 2:3] * np.array([camera.fx_px, camera.fy_px]) + c
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{camera.lensmodel} camera: some pixels unproject behind the camera; no TAN-SIP WCS")
    uq, up = q - c, p - c
    scale = camera.focal_length_px
    a, b, err_px = _fit_polynomial(uq[:, 0], uq[:, 1], *(p - q).T, d, 2, scale)
    ap, bp, _ = _fit_polynomial(up[:, 0], up[:, 1], *(q - p).T, d, 1, scale)
    return a, b, ap, bp, err_px


def default_sip_degree(camera: Camera, tol_px: float = SIP_TOLERANCE_PX) -> int | None:
    """The SIP degree of a camera's WCS: None for a pinhole (plain TAN), else the lowest degree from
    :data:`SIP_START_DEGREE` (3 for OPENCV4/5, 4 for OPENCV8/12) up to :data:`MAX_SIP_DEGREE` whose
    fit (:func:`camera_sip`) is within ``tol_px`` everywhere on the imager (the largest when none is)."""
    if camera.is_pinhole:
        return None
    for d in range(SIP_START_DEGREE.get(camera.lensmodel, 3), MAX_SIP_DEGREE + 1):
        if camera_sip(camera, d)[4] <= tol_px:
            return d
    return MAX_SIP_DEGREE


__all__ = ["camera_sip", "default_sip_degree", "SIP_START_DEGREE", "MAX_SIP_DEGREE", "SIP_TOLERANCE_PX"]
