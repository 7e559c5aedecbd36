"""Per-triangle tolerances for NDSIA: propagate centroid noise and camera uncertainty.

The paper uses one tolerance ε = 3σ for every dihedral angle. But a vertex
angle's sensitivity to a centroid error is about σ / side: for a 2° triangle
side a 10″ error moves the angle by ~0.08°, for a 20° side by ~0.008°. And a
focal-length or optical-axis error changes the angles of wide triangles more
than those of small ones. :func:`propagated_epsilon` returns, per observed
triangle, the tolerance that covers both:

    ε = n_sigma · σ_A  +  |ΔA_f|  +  |ΔA_oa|,

with σ_A the centroid noise propagated through the angles' Jacobian, ΔA_f the
change of the angles when the focal length is off by the stated fraction (the
larger of the two signs) and ΔA_oa the worst-case change when the optical axis
is off by the stated distance in any direction. Each is the largest of the
three sorted angles' values.
"""

from __future__ import annotations

import numpy as np

from startrack.geometry import RAD_PER_ARCSEC


def _angles_from_tangent(t):
    """Sorted dihedral angles (M, 3) of triangles given by tangent-plane coordinates t (M, 3, 2).

    The formulas of :func:`startrack.identify.dihedral.dihedral_angles`, by components
    on contiguous (M,) arrays (the same numbers, about twice as fast).
    """
    x, y = t[..., 0], t[..., 1]
    n = np.sqrt(x * x + y * y + 1.0)
    ux, uy, uz = x / n, y / n, 1.0 / n  # unit vectors (M, 3) per component
    (ax, bx, cx), (ay, by, cy), (az, bz, cz) = ux.T, uy.T, uz.T
    cos_a = bx * cx + by * cy + bz * cz
    cos_b = ax * cx + ay * cy + az * cz
    cos_c = ax * bx + ay * by + az * bz
    s = np.abs(ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx))
    a0 = np.arctan2(s, cos_a - cos_b * cos_c)
    a1 = np.arctan2(s, cos_b - cos_a * cos_c)
    a2 = np.arctan2(s, cos_c - cos_a * cos_b)
    # sorted by a selection network (np.sort along a length-3 axis costs ~30 ns per row)
    lo, hi = np.minimum(a0, a1), np.maximum(a0, a1)
    return np.stack([np.minimum(lo, a2), np.maximum(lo, np.minimum(hi, a2)), np.maximum(hi, a2)], axis=-1)


def propagated_epsilon(
    sigma_arcsec: float,
    focal_fraction: float = 0.0,
    oa_offset_rad: float = 0.0,
    n_sigma: float = 3.0,
    floor_arcsec: float | None = None,
):
    """An ``epsilon_rad(b, angles)`` callable for :func:`startrack.identify.ndsia.identify_ndsia`.

    Parameters
    ----------
    sigma_arcsec : float
        1σ direction error of an observed star (arcsec).
    focal_fraction : float
        Stated uncertainty of the focal length, as a fraction (0.02 = ±2 %).
    oa_offset_rad : float
        Stated uncertainty of the optical axis (principal point), as an angle:
        ``offset_px / focal_length_px``.
    n_sigma : float
        Multiple of the propagated noise.
    floor_arcsec : float, optional
        Smallest tolerance returned (default ``n_sigma · sigma_arcsec``, the paper's ε).

    Returns
    -------
    callable
        ``eps(b, angles) -> (M,)`` radians, for observed triangles ``b`` (M, 3, 3)
        (unit vectors in the nominal camera frame) and their dihedral angles.
    """
    if not sigma_arcsec > 0:
        raise ValueError(f"sigma_arcsec must be > 0, got {sigma_arcsec}")
    if focal_fraction < 0 or oa_offset_rad < 0:
        raise ValueError("focal_fraction and oa_offset_rad must be >= 0")
    sig = sigma_arcsec * RAD_PER_ARCSEC
    floor = (n_sigma * sigma_arcsec if floor_arcsec is None else floor_arcsec) * RAD_PER_ARCSEC

    def eps(b, angles):
        from startrack.identify.robust_kernels import _propagated_eps

        b = np.asarray(b, float)
        t = np.ascontiguousarray(b[..., :2] / b[..., 2:3]).reshape(-1, 3, 2)
        out = _propagated_eps(t, n_sigma * sig, float(focal_fraction), float(oa_offset_rad), floor)
        return out.reshape(b.shape[:-2])

    # its terms as the compiled ranking of kernel triangles takes them (robust._kernel_triangles)
    eps.terms = (n_sigma * sig, float(focal_fraction), float(oa_offset_rad), floor)
    return eps


REFERENCE_STEP_RAD = 1e-6
"""Step of :func:`propagated_epsilon_numpy`'s central differences (rad in the tangent plane; ~0.2″): their
truncation error, ~(step / side)² relative, and their rounding, ~1e-16 / step, both below 1e-6 of a
Jacobian for sides above ~0.1°."""


def propagated_epsilon_numpy(
    sigma_arcsec: float,
    focal_fraction: float = 0.0,
    oa_offset_rad: float = 0.0,
    n_sigma: float = 3.0,
    floor_arcsec: float | None = None,
):
    """:func:`propagated_epsilon` in numpy, its Jacobians by central differences of step
    :data:`REFERENCE_STEP_RAD` (one array operation per perturbed copy): the independent reference that
    the compiled pass, which differentiates exactly, is tested against (they agree to ~1e-6 relative)."""
    sig = sigma_arcsec * RAD_PER_ARCSEC
    floor = (n_sigma * sigma_arcsec if floor_arcsec is None else floor_arcsec) * RAD_PER_ARCSEC
    h = REFERENCE_STEP_RAD

    def eps(b, angles):
        b = np.asarray(b, float)
        t = b[..., :2] / b[..., 2:3]
        steps = []  # (+h, -h) copies: each of the 6 vertex coordinates, then every vertex along x, along y
        for vtx in range(3):
            for ax in range(2):
                d = np.zeros(t.shape[-2:])
                d[vtx, ax] = h
                steps.append(d)
        steps += [np.tile([h, 0.0], (3, 1)), np.tile([0.0, h], (3, 1))]
        variants = [t] + [t + sgn * d for d in steps for sgn in (1, -1)]
        if focal_fraction > 0:
            variants += [t / (1 + focal_fraction), t / (1 - focal_fraction)]
        a = _angles_from_tangent(np.concatenate(variants)).reshape(len(variants), *t.shape[:-2], 3)
        a0 = a[0]
        jac = [(a[1 + 2 * i] - a[2 + 2 * i]) / (2 * h) for i in range(8)]
        total = n_sigma * sig * np.sqrt(sum(j**2 for j in jac[:6]))
        if focal_fraction > 0:
            total += np.maximum(np.abs(a[17] - a0), np.abs(a[18] - a0))
        if oa_offset_rad > 0:
            total += oa_offset_rad * np.hypot(jac[6], jac[7])
        return np.maximum(total.max(axis=-1), floor)

    return eps
