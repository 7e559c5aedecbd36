"""Attitude: quaternions, RA/Dec/roll, random attitudes, Wahba solvers."""

import numpy as np
import pytest

from startrack import attitude as att
from startrack.geometry import ARCSEC_PER_RAD


def test_quaternion_roundtrip_and_scalar_first():
    rng = np.random.default_rng(0)
    for R in att.random_attitudes(rng, 50):
        q = att.quaternion_from_matrix(R)
        assert q[0] >= 0 and np.isclose(np.linalg.norm(q), 1)
        assert np.allclose(att.matrix_from_quaternion(q), R, atol=1e-12)
    # 90 deg about z: q = [cos45, 0, 0, sin45]
    Rz = att.rotation_from_axis_angle([0, 0, 1], np.pi / 2)
    assert np.allclose(att.quaternion_from_matrix(Rz), [np.sqrt(0.5), 0, 0, np.sqrt(0.5)])
    assert np.allclose(Rz @ [1, 0, 0], [0, 1, 0])


def test_radec_roll_roundtrip_and_geometry():
    rng = np.random.default_rng(1)
    for ra, dec, roll in zip(rng.uniform(0, 360, 30), rng.uniform(-89, 89, 30), rng.uniform(0, 360, 30)):
        R = att.R_from_radec_roll(ra, dec, roll)
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1)
        back = att.radec_roll_from_R(R)
        assert np.allclose(back, (ra, dec, roll), atol=1e-9)
    # roll 0: image up (-y) points to celestial north, image right (+x) to the west
    R = att.R_from_radec_roll(0.0, 0.0, 0.0)
    assert np.allclose(R[2], [1, 0, 0]) and np.allclose(-R[1], [0, 0, 1]) and np.allclose(R[0], [0, -1, 0])


def test_random_attitudes_are_uniform():
    Rs = att.random_attitudes(np.random.default_rng(2), 4000)
    b = Rs[:, 2, :]
    # boresights uniform on the sphere: mean near 0, z uniform in [-1, 1]
    assert np.all(np.abs(b.mean(axis=0)) < 0.05)
    assert abs(np.mean(b[:, 2] ** 2) - 1 / 3) < 0.02
    # rotation angles follow (1 - cos a)/pi: mean angle pi/2 + 2/pi
    ang = np.array([att.rotation_angle_rad(R) for R in Rs])
    assert abs(ang.mean() - (np.pi / 2 + 2 / np.pi)) < 0.03
    assert np.array_equal(
        att.random_attitudes(np.random.default_rng(5), 3), att.random_attitudes(np.random.default_rng(5), 3)
    )


@pytest.mark.parametrize("solver", [att.solve_wahba_svd, att.solve_wahba_quest])
def test_wahba_recovers_rotation(solver):
    rng = np.random.default_rng(3)
    for R in att.random_attitudes(rng, 40):
        r = rng.standard_normal((12, 3))
        r /= np.linalg.norm(r, axis=1, keepdims=True)
        b = r @ R.T
        assert att.attitude_error_deg(solver(b, r), R) < 1e-6
        noisy = b + 1e-5 * rng.standard_normal(b.shape)
        noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
        assert att.attitude_error_deg(solver(noisy, r), att.solve_wahba_svd(noisy, r)) < 1e-6


def test_quest_near_half_turn_falls_back():
    R = att.rotation_from_axis_angle([1, 2, 3], np.pi - 1e-9)
    r = np.eye(3)
    assert att.attitude_error_deg(att.solve_wahba_quest(r @ R.T, r), R) < 1e-6


def test_errors_and_residuals():
    R = att.R_from_radec_roll(10, 20, 30)
    R2 = att.rotation_from_axis_angle([0, 0, 1], np.radians(0.5)) @ R
    assert att.attitude_error_deg(R2, R) == pytest.approx(0.5)
    assert att.boresight_error_deg(R2, R) == pytest.approx(0.0, abs=1e-9)  # roll about boresight only
    r = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    b = r @ att.rotation_from_axis_angle([0, 0, 1], 1e-5).T
    res = att.angular_residuals_arcsec(np.eye(3), b, r)
    assert np.allclose(res, 1e-5 * ARCSEC_PER_RAD, rtol=1e-6)


def test_small_errors_are_resolved():
    # 1e-9 rad (0.2 mas): arccos of the boresights' dot product cannot resolve it (cos rounds to 1)
    R = att.R_from_radec_roll(123.0, -45.0, 10.0)
    R2 = att.rotation_from_axis_angle([1, 0, 0], 1e-9) @ R  # tilt the boresight about the camera x axis
    assert att.boresight_error_deg(R2, R) == pytest.approx(np.degrees(1e-9), rel=1e-6)
    r = np.array([[1.0, 0, 0], [0, 0.6, 0.8]])
    res = att.angular_residuals_arcsec(np.eye(3), r @ att.rotation_from_axis_angle([0, 0, 1], 1e-10).T, r)
    np.testing.assert_allclose(res, [1e-10 * ARCSEC_PER_RAD, 0.6 * 1e-10 * ARCSEC_PER_RAD], rtol=1e-5)


def test_radec_roll_from_R_rejects_a_non_matrix():
    with pytest.raises(ValueError, match="3x3"):
        att.radec_roll_from_R(np.eye(3)[:2])


def test_wahba_bad_input():
    with pytest.raises(ValueError, match="at least 2"):
        att.solve_wahba_svd(np.ones((1, 3)), np.ones((1, 3)))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        att.solve_wahba_svd(np.ones((4, 2)), np.ones((4, 2)))
