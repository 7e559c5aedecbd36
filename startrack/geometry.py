"""Spherical geometry shared by every layer: angle units, angles between vectors, RA/Dec, rotations.

Conventions
-----------
* Angles are radians unless a name says otherwise (``_arcsec``, ``_deg``).
* Directions are (..., 3) arrays; functions broadcast over the leading axes.
  Angles between vectors do not need unit vectors (only their directions matter);
  RA/Dec of a vector likewise ignores its length.
* RA is in [0, 2π), Dec in [-π/2, π/2]; ``east`` and ``north`` are the unit
  tangent vectors of increasing RA and Dec.
* Rotations are active 3×3 matrices: ``rotation_exp(ω) @ v`` turns ``v`` by
  ``|ω|`` about ``ω`` (right hand). ``skew(v) @ u == np.cross(v, u)``.

The angle between two vectors is ``atan2(|a × b|, a · b)``, within a few 1e-16 rad
of the exact angle at every angle; ``arccos(a · b)`` loses half the digits near 0
and π (errors up to ~2e-8 rad: an angle of 1e-8 rad has a cosine that rounds to 1). Numba kernels inline the same
formula (``startrack.identify.pyramid``) but take their constants from here.
"""

from __future__ import annotations

import math

import numpy as np

ARCSEC_PER_DEG = 3600.0
ARCSEC_PER_RAD = 180.0 / np.pi * 3600.0  # 206264.806...
RAD_PER_ARCSEC = np.pi / (180.0 * 3600.0)
RAD_PER_MAS = np.pi / (180.0 * 3600.0 * 1000.0)
TWO_PI = 2.0 * np.pi


def _vectors(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.ndim == 0 or a.shape[-1] != 3:
        raise ValueError(f"{name} must be 3-vectors with shape (..., 3), got shape {a.shape}")
    return a


# ---- angles between directions ---------------------------------------------
def angle_between_rad(a, b) -> np.ndarray:
    """Angle (rad, in [0, π]) between the directions ``a`` and ``b`` (..., 3), broadcast.

    ``atan2(|a × b|, a · b)``: error a few 1e-16 rad at every angle, near 0 and π
    included, whatever the vectors' lengths. A zero vector gives 0.

    Raises
    ------
    ValueError
        If the last axis of ``a`` or ``b`` is not 3 or the shapes do not broadcast.
    """
    a = _vectors(a, "a")
    b = _vectors(b, "b")
    try:
        np.broadcast_shapes(a.shape, b.shape)
    except ValueError:
        raise ValueError(f"a {a.shape} and b {b.shape} do not broadcast") from None
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def pairwise_angles_rad(a, b=None) -> np.ndarray:
    """Angles (rad) between every row of ``a`` (N, 3) and every row of ``b`` (M, 3): (N, M).

    ``b`` defaults to ``a`` (then the diagonal is exactly 0).
    """
    a = _vectors(a, "a")
    b = a if b is None else _vectors(b, "b")
    if a.ndim != 2 or b.ndim != 2:
        raise ValueError(f"a and b must be (N, 3) and (M, 3), got {a.shape} and {b.shape}")
    return angle_between_rad(a[:, None, :], b[None, :, :])


# ---- RA/Dec <-> vectors -----------------------------------------------------
def radec_to_vectors(ra_rad, dec_rad) -> np.ndarray:
    """Unit vectors (..., 3) of right ascension and declination (rad), broadcast."""
    ra = np.asarray(ra_rad, dtype=float)
    dec = np.asarray(dec_rad, dtype=float)
    cd = np.cos(dec)
    return np.stack(np.broadcast_arrays(cd * np.cos(ra), cd * np.sin(ra), np.sin(dec)), axis=-1)


def vectors_to_radec(v) -> tuple[np.ndarray, np.ndarray]:
    """Right ascension in [0, 2π) and declination in [-π/2, π/2] (rad) of directions ``v`` (..., 3).

    Dec is ``atan2(z, hypot(x, y))``, accurate near the poles, and the length of
    ``v`` does not matter. RA of a pole is 0.
    """
    v = _vectors(v, "v")
    # Contiguous copies, not strided views: numpy's SIMD arctan2 (SVML, on AVX-512 CPUs) falls back to libm's,
    # which differs in the last bit, when a strided operand's span reaches into the output's memory; a fresh
    # output can land there, so the result would hang on the heap's layout (docs/architecture.md).
    x, y, z = (v[..., k].copy() for k in range(3))  # (a 0-d copy stays 0-d)
    ra = np.mod(np.arctan2(y, x), TWO_PI)
    ra = np.where(ra >= TWO_PI, 0.0, ra)  # a tiny negative angle rounds to 2π
    return ra, np.arctan2(z, np.hypot(x, y))


def east_north(ra_rad, dec_rad) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors (..., 3) of increasing RA (east) and Dec (north) at (RA, Dec) in rad.

    With ``b = radec_to_vectors(ra, dec)``: ``north = b × east`` and ``(east, north, b)``
    is right-handed. At the poles ``east`` is that of the given RA.
    """
    ra = np.asarray(ra_rad, dtype=float)
    dec = np.asarray(dec_rad, dtype=float)
    sr, cr, sd, cd = np.sin(ra), np.cos(ra), np.sin(dec), np.cos(dec)
    east = np.stack(np.broadcast_arrays(-sr, cr, np.zeros_like(ra * dec)), axis=-1)
    north = np.stack(np.broadcast_arrays(-sd * cr, -sd * sr, cd * np.ones_like(ra)), axis=-1)
    return east, north


# ---- rotations --------------------------------------------------------------
def skew(v) -> np.ndarray:
    """Cross-product matrices ``[v×]`` (..., 3, 3) of vectors ``v`` (..., 3): ``skew(v) @ u = v × u``."""
    v = _vectors(v, "v")
    K = np.zeros(v.shape + (3,))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return K


def _rodrigues(K, sin_term, one_minus_cos_term) -> np.ndarray:
    """``I + s K + c K²`` with ``s``, ``c`` of shape (...) broadcast against ``K`` (..., 3, 3)."""
    s = np.asarray(sin_term, float)
    c = np.asarray(one_minus_cos_term, float)
    if K.ndim == 2 and s.ndim == 0 and c.ndim == 0:  # one rotation: skip the broadcasting machinery
        return np.eye(3) + float(s) * K + float(c) * (K @ K)
    return np.eye(3) + s[..., None, None] * K + c[..., None, None] * (K @ K)


def _sinc_terms(th):
    """``sin θ / θ`` and ``(1 - cos θ) / θ² = ½ (sin(θ/2) / (θ/2))²``: exact at 0, no cancellation near it."""
    if np.ndim(th) == 0:  # scalar: math is ten times faster than numpy's sinc
        th = float(th)
        if th == 0.0:
            return 1.0, 0.5
        h = 0.5 * th
        return math.sin(th) / th, 0.5 * (math.sin(h) / h) ** 2
    return np.sinc(th / np.pi), 0.5 * np.sinc(th / TWO_PI) ** 2


def rotation_exp(omega_rad) -> np.ndarray:
    """Rotation matrices ``exp([ω×])`` (..., 3, 3) of rotation vectors ``ω`` (..., 3), rad.

    Rodrigues' formula ``I + (sin θ / θ) [ω×] + ((1 - cos θ) / θ²) [ω×]²`` with
    θ = |ω|, its coefficients written as sinc terms: exact at θ = 0 and free of
    cancellation at small θ.
    """
    w = _vectors(omega_rad, "omega_rad")
    a, b = _sinc_terms(np.linalg.norm(w, axis=-1))
    return _rodrigues(skew(w), a, b)


def rotation_from_axis_angle(axis, angle_rad) -> np.ndarray:
    """Active rotation matrices (..., 3, 3) turning vectors by ``angle_rad`` about ``axis`` (right hand).

    ``axis`` (..., 3) need not be unit length but must not be zero; ``axis`` and
    ``angle_rad`` (...) broadcast, so one axis with many angles gives a stack.

    Raises
    ------
    ValueError
        If ``axis`` is not (..., 3), or has a zero or non-finite length.
    """
    a = _vectors(axis, "axis")
    n = np.linalg.norm(a, axis=-1)
    n_min, n_max = (float(n), float(n)) if n.ndim == 0 else (float(n.min(initial=1.0)), float(n.max(initial=1.0)))
    if not (n_min > 0.0 and math.isfinite(n_max)):
        raise ValueError(f"axis must be a non-zero finite 3-vector, got {np.asarray(axis).tolist()}")
    if np.ndim(angle_rad) == 0:
        t = float(angle_rad)
        s, c = math.sin(t), 2.0 * math.sin(0.5 * t) ** 2
    else:
        t = np.asarray(angle_rad, float)
        s, c = np.sin(t), 2.0 * np.sin(0.5 * t) ** 2
    return _rodrigues(skew(a / n[..., None]), s, c)


def root_mean_square(values) -> float:
    """Root mean square of a 1-D float array: ``float(np.sqrt(np.mean(values**2)))`` to the bit (its operations,
    numpy's pairwise sum divided by the count, without ``np.mean``'s Python layers: ~2.5 µs a call saved, on
    each frame's answers). NaN, with numpy's warning, for an empty array."""
    a = np.asarray(values, dtype=np.float64)
    return math.sqrt(np.add.reduce(a * a) / a.size)


__all__ = [
    "ARCSEC_PER_DEG",
    "ARCSEC_PER_RAD",
    "RAD_PER_ARCSEC",
    "RAD_PER_MAS",
    "angle_between_rad",
    "pairwise_angles_rad",
    "radec_to_vectors",
    "vectors_to_radec",
    "east_north",
    "skew",
    "rotation_exp",
    "rotation_from_axis_angle",
    "root_mean_square",
]
