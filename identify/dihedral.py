"""Interstellar and dihedral angles of spherical star triangles (paper, Appendix A).

For unit vectors ``b_A, b_B, b_C`` the interstellar angles are the sides
``a = ∠(b_B, b_C)``, ``b = ∠(b_A, b_C)``, ``c = ∠(b_A, b_B)`` (Eq. 4) and the
dihedral angles ``A, B, C`` are the spherical triangle's vertex angles: ``A``
is the angle at ``b_A`` between the great circles towards ``b_B`` and ``b_C``.

The paper computes one vertex angle by the spherical law of cosines (Eq. 5) and
the other two by the sine rule (Eq. 6), which cannot tell ``x`` from ``π - x``
and so is wrong for an angle above 90° (:func:`dihedral_angles_sine_rule`
reproduces it, for comparison only). :func:`dihedral_angles` is unambiguous and
well conditioned everywhere: with the tangent vectors at ``b_A``,
``t_B = b_B - (b_A·b_B) b_A`` and ``t_C = b_C - (b_A·b_C) b_A``,

    cos A ∝ t_B·t_C = b_B·b_C - (b_A·b_B)(b_A·b_C)
    sin A ∝ |t_B × t_C| = |b_A·(b_B × b_C)|

so ``A = atan2(|det|, b_B·b_C - (b_A·b_B)(b_A·b_C))``, and the same ``|det|``
(the triple product) serves all three vertices. No arccos near ±1, no division.

All functions broadcast over leading dimensions: inputs ``(..., 3)``, outputs
``(..., 3)`` (or ``(...)`` for the triple product). Angles are in radians.
"""

from __future__ import annotations

import numpy as np

from startrack.geometry import angle_between_rad


def _as_vectors(*vs):
    out = [np.asarray(v, dtype=float) for v in vs]
    for v in out:
        if v.shape[-1:] != (3,):
            raise ValueError(f"star vectors must have shape (..., 3), got {v.shape}")
    return out


def _dot(u, v):
    return u[..., 0] * v[..., 0] + u[..., 1] * v[..., 1] + u[..., 2] * v[..., 2]


def _det(a, b, c):
    """a · (b × c), by components (faster than np.cross on millions of rows)."""
    return (
        a[..., 0] * (b[..., 1] * c[..., 2] - b[..., 2] * c[..., 1])
        + a[..., 1] * (b[..., 2] * c[..., 0] - b[..., 0] * c[..., 2])
        + a[..., 2] * (b[..., 0] * c[..., 1] - b[..., 1] * c[..., 0])
    )


def triple_product(b_A, b_B, b_C) -> np.ndarray:
    """``b_A · (b_B × b_C)``, the handedness of the ordered triangle (A, B, C).

    Positive when A → B → C runs counter-clockwise seen from outside the
    sphere. Rotations keep its sign; a mirror image flips it.
    """
    b_A, b_B, b_C = _as_vectors(b_A, b_B, b_C)
    return _det(b_A, b_B, b_C)


def interstellar_angles(b_A, b_B, b_C) -> np.ndarray:
    """Sides ``(a, b, c)`` (..., 3) of the triangle, radians (Eq. 4, via atan2 for accuracy).

    ``a`` is opposite ``A`` (between ``b_B`` and ``b_C``), and so on.
    """
    b_A, b_B, b_C = _as_vectors(b_A, b_B, b_C)
    return np.stack([angle_between_rad(b_B, b_C), angle_between_rad(b_A, b_C), angle_between_rad(b_A, b_B)], axis=-1)


def dihedral_angles(b_A, b_B, b_C) -> np.ndarray:
    """Vertex (dihedral) angles ``(A, B, C)`` (..., 3) in radians, in ``[0, π]``.

    Exact for any non-degenerate triangle, including obtuse angles. The inputs
    need to be unit vectors (the formulas use their dot products as cosines).

    Parameters
    ----------
    b_A, b_B, b_C : (..., 3) array_like
        Unit vectors of the three stars.

    Returns
    -------
    (..., 3) ndarray
        ``A`` at ``b_A``, ``B`` at ``b_B``, ``C`` at ``b_C``.
    """
    b_A, b_B, b_C = _as_vectors(b_A, b_B, b_C)
    cos_a, cos_b, cos_c = _dot(b_B, b_C), _dot(b_A, b_C), _dot(b_A, b_B)
    s = np.abs(_det(b_A, b_B, b_C))
    return np.stack(
        [
            np.arctan2(s, cos_a - cos_b * cos_c),
            np.arctan2(s, cos_b - cos_a * cos_c),
            np.arctan2(s, cos_c - cos_a * cos_b),
        ],
        axis=-1,
    )


def dihedral_angles_from_sides(a, b, c) -> np.ndarray:
    """Vertex angles from the three sides by the spherical law of cosines (Eq. 5 for every vertex).

    Unambiguous (arccos covers [0, π]) but less accurate than
    :func:`dihedral_angles` for very small or very flat triangles.
    """
    a, b, c = (np.asarray(x, float) for x in (a, b, c))
    ca, cb, cc = np.cos(a), np.cos(b), np.cos(c)
    sa, sb, sc = np.sin(a), np.sin(b), np.sin(c)
    with np.errstate(invalid="ignore", divide="ignore"):
        A = np.arccos(np.clip((ca - cb * cc) / (sb * sc), -1.0, 1.0))
        B = np.arccos(np.clip((cb - ca * cc) / (sa * sc), -1.0, 1.0))
        C = np.arccos(np.clip((cc - ca * cb) / (sa * sb), -1.0, 1.0))
    return np.stack([A, B, C], axis=-1)


def dihedral_angles_sine_rule(b_A, b_B, b_C) -> np.ndarray:
    """The paper's shortcut (Eq. 5 for the angle opposite the smallest side, Eq. 6 for the others).

    Kept to document its ambiguity: ``arcsin`` returns at most π/2, so an
    obtuse angle ``x`` that is not opposite the smallest side comes out as
    ``π - x``. Do not use it for identification.
    """
    sides = interstellar_angles(b_A, b_B, b_C)
    exact = dihedral_angles_from_sides(sides[..., 0], sides[..., 1], sides[..., 2])
    smallest = np.argmin(sides, axis=-1)
    first = np.take_along_axis(exact, smallest[..., None], axis=-1)[..., 0]
    s_first = np.take_along_axis(sides, smallest[..., None], axis=-1)[..., 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.sin(first) / np.sin(s_first)
        out = np.arcsin(np.clip(ratio[..., None] * np.sin(sides), -1.0, 1.0))
    np.put_along_axis(out, smallest[..., None], first[..., None], axis=-1)
    return out


def sorted_dihedral_angles(b_A, b_B, b_C) -> tuple[np.ndarray, np.ndarray]:
    """Dihedral angles sorted ascending and the vertex order that sorts them.

    Returns
    -------
    angles : (..., 3) ndarray
        Smallest, middle, largest vertex angle (radians).
    order : (..., 3) int ndarray
        ``order[..., m]`` is the vertex (0 = A, 1 = B, 2 = C) of the m-th angle.
    """
    ang = dihedral_angles(b_A, b_B, b_C)
    order = np.argsort(ang, axis=-1, kind="stable")
    return np.take_along_axis(ang, order, axis=-1), order


def _tangent_basis(b):
    """Two unit vectors (..., 3) perpendicular to ``b`` and to each other."""
    helper = np.where(np.abs(b[..., 2:3]) < 0.9, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    e1 = np.cross(helper, b)
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    return e1, np.cross(b, e1)


def dihedral_angle_sigma(b_A, b_B, b_C, sigma_rad: float, step_rad: float = 1e-6) -> np.ndarray:
    """1σ of each vertex angle (..., 3) under isotropic direction noise of the three stars.

    First-order propagation: each star moves in its tangent plane with
    per-axis standard deviation ``sigma_rad / √2`` (the paper's Eq. 2: a
    rotation by θ ~ N(0, σ²) about a random perpendicular axis), and the
    Jacobian of :func:`dihedral_angles` is taken by central differences.
    Useful for a per-triangle search tolerance; the noise of an angle grows
    roughly as σ over the adjacent sides (radians).
    """
    b = [np.asarray(x, float) for x in _as_vectors(b_A, b_B, b_C)]
    var = np.zeros(np.broadcast_shapes(*(x.shape for x in b)))
    per_axis = sigma_rad / np.sqrt(2.0)
    for vtx in range(3):
        for e in _tangent_basis(b[vtx]):
            moved_p, moved_m = list(b), list(b)
            moved_p[vtx] = b[vtx] + step_rad * e
            moved_m[vtx] = b[vtx] - step_rad * e
            moved_p[vtx] = moved_p[vtx] / np.linalg.norm(moved_p[vtx], axis=-1, keepdims=True)
            moved_m[vtx] = moved_m[vtx] / np.linalg.norm(moved_m[vtx], axis=-1, keepdims=True)
            d = (dihedral_angles(*moved_p) - dihedral_angles(*moved_m)) / (2 * step_rad)
            var += (d * per_axis) ** 2
    return np.sqrt(var)


__all__ = [
    "dihedral_angle_sigma",
    "dihedral_angles",
    "dihedral_angles_from_sides",
    "dihedral_angles_sine_rule",
    "interstellar_angles",
    "sorted_dihedral_angles",
    "triple_product",
]
