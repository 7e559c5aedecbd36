"""Rotations, quaternions, boresight RA/Dec/roll, Wahba solvers and error metrics.

Conventions
-----------
* ``R_cam_icrs`` maps ICRS unit vectors into the camera frame: ``b_cam = R @ r_icrs``.
  Its rows are the camera axes expressed in ICRS; row 2 is the boresight.
* Quaternions are scalar-first ``[w, x, y, z]`` with ``w >= 0``, and represent the
  same rotation as ``R_cam_icrs`` (``R = matrix_from_quaternion(q)``).
* Roll follows tetra3/cedar-solve so that results compare directly:
  ``roll = atan2(-R[0, 2], -R[1, 2])``, i.e. the angle of the image "up" (-y)
  axis from celestial north, positive from north towards west (image "up" is
  north and image right is west at roll 0 when looking at the sky).
"""

from __future__ import annotations

import numpy as np

from startrack.geometry import (
    ARCSEC_PER_RAD,
    angle_between_rad,
    east_north,
    radec_to_vectors,
    rotation_from_axis_angle,
    vectors_to_radec,
)


# ---- rotations and quaternions ----------------------------------------
# rotation_from_axis_angle is startrack.geometry's, re-exported here for the attitude API
def matrix_from_quaternion(q) -> np.ndarray:
    """Rotation matrix (3, 3) of a scalar-first unit quaternion ``[w, x, y, z]``."""
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quaternion_from_matrix(R) -> np.ndarray:
    """Scalar-first unit quaternion ``[w, x, y, z]`` (w >= 0) of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, float)
    tr = np.trace(R)
    d = np.array([tr, R[0, 0], R[1, 1], R[2, 2]])
    k = int(np.argmax(d))
    if k == 0:
        w = 0.5 * np.sqrt(1.0 + tr)
        q = np.array([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)])
    elif k == 1:
        x = 0.5 * np.sqrt(1.0 + 2 * R[0, 0] - tr)
        q = np.array([(R[2, 1] - R[1, 2]) / (4 * x), x, (R[0, 1] + R[1, 0]) / (4 * x), (R[0, 2] + R[2, 0]) / (4 * x)])
    elif k == 2:
        y = 0.5 * np.sqrt(1.0 + 2 * R[1, 1] - tr)
        q = np.array([(R[0, 2] - R[2, 0]) / (4 * y), (R[0, 1] + R[1, 0]) / (4 * y), y, (R[1, 2] + R[2, 1]) / (4 * y)])
    else:
        z = 0.5 * np.sqrt(1.0 + 2 * R[2, 2] - tr)
        q = np.array([(R[1, 0] - R[0, 1]) / (4 * z), (R[0, 2] + R[2, 0]) / (4 * z), (R[1, 2] + R[2, 1]) / (4 * z), z])
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


# ---- boresight RA/Dec/roll ----------------------------------------------
def R_from_radec_roll(ra_deg: float, dec_deg: float, roll_deg: float) -> np.ndarray:
    """``R_cam_icrs`` of a camera whose boresight is at (RA, Dec) with the given roll (all degrees)."""
    ra, dec = np.radians(float(ra_deg)), np.radians(float(dec_deg))
    b = radec_to_vectors(ra, dec)
    e, n = east_north(ra, dec)
    r = np.radians(roll_deg)
    x = -(np.cos(r) * e + np.sin(r) * n)
    y = -(np.cos(r) * n - np.sin(r) * e)
    return np.vstack([x, y, b])


def radec_roll_from_R(R) -> tuple[float, float, float]:
    """Boresight RA in [0, 360), Dec in [-90, 90] and roll in [0, 360), degrees, of ``R_cam_icrs``."""
    R = np.asarray(R, float)
    if R.shape != (3, 3):
        raise ValueError(f"R must be a 3x3 rotation matrix, got shape {R.shape}")
    ra_rad, dec_rad = vectors_to_radec(R[2])
    ra = np.degrees(ra_rad) % 360.0
    dec = np.degrees(dec_rad)
    roll = np.degrees(np.arctan2(-R[0, 2], -R[1, 2])) % 360.0
    return float(ra), float(dec), float(roll)


# ---- random attitudes ---------------------------------------------------
def random_attitudes(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` rotation matrices (n, 3, 3) uniformly distributed on SO(3) (Haar measure)."""
    q = rng.standard_normal((int(n), 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.array([matrix_from_quaternion(qi) for qi in q])


# ---- error metrics ------------------------------------------------------
def rotation_angle_rad(R) -> float:
    """Principal angle (rad) of a rotation matrix."""
    R = np.asarray(R, float)
    c = (np.trace(R) - 1.0) / 2.0
    s = 0.5 * np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return float(np.arctan2(s, c))  # atan2 keeps precision near 0 and pi, where arccos loses it


def attitude_error_deg(R_est, R_true) -> float:
    """Angle (degrees) of the rotation taking ``R_true`` to ``R_est``."""
    return float(np.degrees(rotation_angle_rad(np.asarray(R_est) @ np.asarray(R_true).T)))


def boresight_error_deg(R_est, R_true) -> float:
    """Angle (degrees) between the two boresights."""
    return float(np.degrees(angle_between_rad(np.asarray(R_est)[2], np.asarray(R_true)[2])))


def angular_residuals_arcsec(R_cam_icrs, b_cam, r_icrs) -> np.ndarray:
    """Angle (arcsec) between each observed ``b_cam`` and the rotated reference ``R @ r_icrs``.

    ``atan2(|b × p|, b · p)`` as :func:`startrack.geometry.angle_between_rad`; for (N, 3) pairs
    written out by components (the same arithmetic, without ``np.cross``'s per-call overhead).
    """
    pred = np.asarray(r_icrs, float) @ np.asarray(R_cam_icrs, float).T
    b = np.asarray(b_cam, float)
    if b.ndim != 2 or b.shape != pred.shape or b.shape[1] != 3:
        return angle_between_rad(b, pred) * ARCSEC_PER_RAD
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    p0, p1, p2 = pred[:, 0], pred[:, 1], pred[:, 2]
    c0 = b1 * p2 - b2 * p1
    c1 = b2 * p0 - b0 * p2
    c2 = b0 * p1 - b1 * p0
    return np.arctan2(np.sqrt(c0 * c0 + c1 * c1 + c2 * c2), b0 * p0 + b1 * p1 + b2 * p2) * ARCSEC_PER_RAD


# ---- Wahba's problem ----------------------------------------------------
def _check_pairs(b_cam, r_icrs, weights):
    b = np.asarray(b_cam, float)
    r = np.asarray(r_icrs, float)
    if b.ndim != 2 or b.shape[1] != 3 or b.shape != r.shape:
        raise ValueError(f"b_cam and r_icrs must both be (N, 3), got {b.shape} and {r.shape}")
    if b.shape[0] < 2:
        raise ValueError(f"Wahba's problem needs at least 2 vector pairs, got {b.shape[0]}")
    w = np.ones(b.shape[0]) if weights is None else np.asarray(weights, float)
    if w.shape != (b.shape[0],) or np.any(w < 0):
        raise ValueError("weights must be (N,) and non-negative")
    return b, r, w


def solve_wahba_svd(b_cam, r_icrs, weights=None) -> np.ndarray:
    """``R_cam_icrs`` minimising ``sum w |b - R r|^2`` (Markley's SVD method).

    Parameters
    ----------
    b_cam : (N, 3)
        Observed unit vectors in the camera frame.
    r_icrs : (N, 3)
        Matching reference unit vectors in ICRS.
    weights : (N,), optional
        Non-negative weights (default 1).
    """
    b, r, w = _check_pairs(b_cam, r_icrs, weights)
    B = (b * w[:, None]).T @ r
    U, _, Vt = np.linalg.svd(B)
    d = np.linalg.det(U) * np.linalg.det(Vt)
    return (U * np.array([1.0, 1.0, d])) @ Vt  # U diag(1, 1, d) Vt, the diagonal product written out


def solve_wahba_quest(b_cam, r_icrs, weights=None, iterations: int = 6) -> np.ndarray:
    """``R_cam_icrs`` by Shuster's QUEST: Newton iteration on Davenport's characteristic equation.

    A fast path for many small problems; falls back to the SVD solution where
    QUEST's Gibbs-vector step is singular (rotations near 180°).
    """
    b, r, w = _check_pairs(b_cam, r_icrs, weights)
    B = (b * w[:, None]).T @ r
    S = B + B.T
    z = np.array([B[1, 2] - B[2, 1], B[2, 0] - B[0, 2], B[0, 1] - B[1, 0]])
    sigma = np.trace(B)
    kappa = (
        S[0, 0] * S[1, 1] - S[0, 1] ** 2 + S[0, 0] * S[2, 2] - S[0, 2] ** 2 + S[1, 1] * S[2, 2] - S[1, 2] ** 2
    )  # trace of adj(S)
    delta = np.linalg.det(S)
    a = sigma**2 - kappa
    bq = sigma**2 + z @ z
    c = delta + z @ S @ z
    d = z @ S @ S @ z
    lam = w.sum()
    for _ in range(iterations):
        f = lam**4 - (a + bq) * lam**2 - c * lam + (a * bq + c * sigma - d)
        fp = 4 * lam**3 - 2 * (a + bq) * lam - c
        if fp == 0:
            break
        step = f / fp
        lam -= step
        if abs(step) < 1e-14 * max(1.0, lam):
            break
    M = (lam + sigma) * np.eye(3) - S
    if abs(np.linalg.det(M)) < 1e-12 * max(1.0, lam) ** 3:
        return solve_wahba_svd(b, r, w)
    g = np.linalg.solve(M, z)  # Gibbs vector of the rotation r -> b (passive convention)
    if g @ g > 1e6:  # within ~0.1 deg of a half turn the Gibbs vector loses precision
        return solve_wahba_svd(b, r, w)
    # Shuster's quaternion is of the passive attitude matrix; ours is its conjugate
    q = np.concatenate([[1.0], -g]) / np.sqrt(1.0 + g @ g)
    return matrix_from_quaternion(q)


__all__ = [
    "ARCSEC_PER_RAD",
    "rotation_from_axis_angle",
    "matrix_from_quaternion",
    "quaternion_from_matrix",
    "R_from_radec_roll",
    "radec_roll_from_R",
    "random_attitudes",
    "rotation_angle_rad",
    "attitude_error_deg",
    "boresight_error_deg",
    "angular_residuals_arcsec",
    "solve_wahba_svd",
    "solve_wahba_quest",
]
