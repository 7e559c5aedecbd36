"""Dihedral angles of spherical triangles (Appendix A) against known geometry and independent formulas."""

import numpy as np
import pytest

from startrack.geometry import RAD_PER_ARCSEC, angle_between_rad
from startrack.identify.dihedral import (
    dihedral_angles,
    dihedral_angles_from_sides,
    dihedral_angles_sine_rule,
    interstellar_angles,
    sorted_dihedral_angles,
    triple_product,
)


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _random_triangles(rng, n, max_side_rad=0.5):
    """Random small triangles around random centres (as a star tracker sees them)."""
    c = _unit(rng.standard_normal((n, 3)))
    out = []
    for _ in range(3):
        p = _unit(np.cross(c, rng.standard_normal((n, 3))))
        t = rng.uniform(0.0, max_side_rad / 2, n)
        out.append(_unit(c * np.cos(t)[:, None] + p * np.sin(t)[:, None]))
    return out


def _angles_from_normals(b_A, b_B, b_C):
    """Vertex angle at A = angle between the planes (A, B) and (A, C), from their normals."""

    def at(p, q, r):
        return angle_between_rad(np.cross(p, q), np.cross(p, r))

    return np.stack([at(b_A, b_B, b_C), at(b_B, b_C, b_A), at(b_C, b_A, b_B)], axis=-1)


def test_octant_triangle_has_three_right_angles():
    e = np.eye(3)
    np.testing.assert_allclose(dihedral_angles(e[0], e[1], e[2]), np.full(3, np.pi / 2), atol=1e-15)
    np.testing.assert_allclose(interstellar_angles(e[0], e[1], e[2]), np.full(3, np.pi / 2), atol=1e-15)
    assert triple_product(e[0], e[1], e[2]) == pytest.approx(1.0)
    assert triple_product(e[1], e[0], e[2]) == pytest.approx(-1.0)


def test_small_equilateral_triangle_tends_to_planar_60_degrees():
    # three stars 0.01 rad from the pole at 120° spacing: vertex angles just above 60°
    t = 0.01
    v = [_unit([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)]) for p in (0, 2 * np.pi / 3, 4 * np.pi / 3)]
    A = dihedral_angles(*v)
    assert np.all(A > np.pi / 3) and np.allclose(A, np.pi / 3, atol=1e-4)
    np.testing.assert_allclose(A, A[0], atol=1e-13)


def test_agrees_with_plane_normals_and_law_of_cosines():
    rng = np.random.default_rng(1)
    b = _random_triangles(rng, 20000)
    A = dihedral_angles(*b)
    np.testing.assert_allclose(A, _angles_from_normals(*b), atol=1e-7)
    sides = interstellar_angles(*b)
    np.testing.assert_allclose(dihedral_angles_from_sides(*sides.T), A, atol=1e-6)
    # spherical excess is positive: the angle sum exceeds π
    assert np.all(A.sum(axis=-1) > np.pi)


def test_permutation_symmetry_and_rotation_invariance():
    rng = np.random.default_rng(2)
    bA, bB, bC = _random_triangles(rng, 1000)
    A = dihedral_angles(bA, bB, bC)
    np.testing.assert_allclose(dihedral_angles(bB, bC, bA), A[:, [1, 2, 0]], atol=1e-12)
    np.testing.assert_allclose(dihedral_angles(bC, bB, bA), A[:, [2, 1, 0]], atol=1e-12)
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    R = q * np.sign(np.linalg.det(q))
    np.testing.assert_allclose(dihedral_angles(bA @ R.T, bB @ R.T, bC @ R.T), A, atol=1e-10)
    # a mirror image has the same angles and the opposite handedness
    M = np.diag([1.0, 1.0, -1.0])
    np.testing.assert_allclose(dihedral_angles(bA @ M, bB @ M, bC @ M), A, atol=1e-12)
    np.testing.assert_allclose(triple_product(bA @ M, bB @ M, bC @ M), -triple_product(bA, bB, bC), atol=1e-15)


def test_sine_rule_is_wrong_for_obtuse_angles():
    # an obtuse triangle: stars at 0 and ±10° longitude on the equator, shifted up by 1°, plus one at the pole side
    b_A = _unit([1.0, 0.0, 0.05])
    b_B = _unit([np.cos(0.3), np.sin(0.3), 0.0])
    b_C = _unit([np.cos(-0.3), np.sin(-0.3), 0.0])
    exact = dihedral_angles(b_A, b_B, b_C)
    assert exact[0] > np.pi / 2  # obtuse at A, which is opposite the longest side
    np.testing.assert_allclose(exact, _angles_from_normals(b_A, b_B, b_C)[...], atol=1e-9)
    sine = dihedral_angles_sine_rule(b_A, b_B, b_C)
    assert sine[0] == pytest.approx(np.pi - exact[0], abs=1e-9)  # the ambiguity: π - x instead of x
    np.testing.assert_allclose(sine[1:], exact[1:], atol=1e-9)  # the acute ones agree

    # over many random triangles the two agree exactly when every angle is acute
    rng = np.random.default_rng(3)
    b = _random_triangles(rng, 20000)
    exact = dihedral_angles(*b)
    sine = dihedral_angles_sine_rule(*b)
    acute = np.all(exact < np.pi / 2 - 1e-3, axis=-1)
    assert 0.1 < acute.mean() < 0.9
    np.testing.assert_allclose(sine[acute], exact[acute], atol=1e-6)
    obtuse = np.any(exact > np.pi / 2 + 1e-2, axis=-1)
    assert obtuse.sum() > 1000
    assert np.all(np.abs(sine[obtuse] - exact[obtuse]).max(axis=-1) > 1e-2)


def test_sorted_angles_and_order():
    rng = np.random.default_rng(4)
    b = _random_triangles(rng, 500)
    s, order = sorted_dihedral_angles(*b)
    assert np.all(np.diff(s, axis=-1) >= 0)
    np.testing.assert_array_equal(np.take_along_axis(dihedral_angles(*b), order, axis=-1), s)


def test_bad_shape_is_rejected():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        dihedral_angles(np.zeros(2), np.zeros(3), np.zeros(3))


def test_propagated_sigma_matches_monte_carlo():
    from startrack.identify.dihedral import dihedral_angle_sigma
    from startrack.render.vectors import perturb_directions

    rng = np.random.default_rng(6)
    b = _random_triangles(rng, 4, max_side_rad=0.4)
    sigma_arcsec = 10.0
    pred = dihedral_angle_sigma(*b, sigma_arcsec * RAD_PER_ARCSEC)
    assert pred.shape == (4, 3) and np.all(pred > 0)
    for t in range(4):
        v = np.stack([b[0][t], b[1][t], b[2][t]])
        samples = np.array([dihedral_angles(*perturb_directions(v, sigma_arcsec, rng)) for _ in range(3000)])
        np.testing.assert_allclose(samples.std(axis=0), pred[t], rtol=0.1)
    # smaller triangles have noisier angles
    small = [(x - b[0]) * 0.1 + b[0] for x in b]
    small = [x / np.linalg.norm(x, axis=-1, keepdims=True) for x in small]
    assert np.all(dihedral_angle_sigma(*small, 1e-5).max(axis=-1) > dihedral_angle_sigma(*b, 1e-5).max(axis=-1))
