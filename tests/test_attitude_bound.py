"""calibrate.covariance.attitude_bound: one frame's attitude Cramér–Rao bound against a brute-force Fisher matrix."""

from __future__ import annotations

import numpy as np
import pytest

from startrack.attitude import random_attitudes
from startrack.calibrate.covariance import attitude_bound, boresight_bound_arcsec
from startrack.calibrate.synthetic import paper_cameras
from startrack.camera import Camera
from startrack.geometry import ARCSEC_PER_RAD, rotation_exp


def _stars_in_view(camera: Camera, R, rng, n: int):
    """``n`` ICRS unit vectors of random points on the imager (away from the edge) seen with attitude ``R``."""
    px = np.column_stack([rng.uniform(20, camera.width_px - 20, n), rng.uniform(20, camera.height_px - 20, n)])
    v = camera.unproject(px)
    return v @ R  # camera → ICRS (R maps ICRS into the camera frame)


def _brute_force_cov(camera: Camera, R, r, sigma_px, free_f: bool, free_pp: bool, step=1e-6):
    """(3, 3) rotation block of the inverse Fisher matrix, Jacobian by central differences.

    Parameters: f (scaled), cx, cy (px) where free, then w (rad) with ``R ← exp([w×]) R``;
    Fisher = JᵀJ / σ² of the pixel predictions; the free pinhole terms are marginalised by
    inverting the whole matrix.
    """
    f0, cx0, cy0 = camera.focal_length_px, camera.cx_px, camera.cy_px

    def predict(theta):
        f, cx, cy = f0 + theta[0], cx0 + theta[1], cy0 + theta[2]
        cam = camera.with_pinhole_terms(f, cx, cy)
        return cam.project(r @ (rotation_exp(theta[3:]) @ R).T).ravel()

    free = np.array([free_f, free_pp, free_pp, True, True, True])
    steps = np.array([1e-3, 1e-3, 1e-3, step, step, step])  # px, px, px, rad
    J = []
    for i in np.flatnonzero(free):
        d = np.zeros(6)
        d[i] = steps[i]
        J.append((predict(d) - predict(-d)) / (2 * steps[i]))
    J = np.array(J).T / sigma_px
    scale = np.linalg.norm(J, axis=0)
    Fn = (J / scale).T @ (J / scale)
    cov = np.linalg.inv(Fn) / np.outer(scale, scale)
    return cov[-3:, -3:]


@pytest.mark.parametrize("free_f, free_pp", [(False, False), (True, False), (True, True)])
def test_bound_equals_brute_force_fisher(free_f, free_pp):
    nominal, actual = paper_cameras(focal_error=0.01, offset_px=(6.0, -4.0))
    rng = np.random.default_rng(11)
    R = random_attitudes(rng, 1)[0]
    r = _stars_in_view(actual, R, rng, 12)
    sigma_px = 0.1
    cov = attitude_bound(actual, R, r, sigma_px, fit_focal=free_f, fit_principal_point=free_pp)
    ref = _brute_force_cov(actual, R, r, sigma_px, free_f, free_pp)
    assert cov.shape == (3, 3)
    np.testing.assert_allclose(cov, ref, rtol=1e-4, atol=1e-6 * np.abs(ref).max())
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_known_camera_bound_of_centred_stars_is_sigma_over_sqrt_n():
    """Stars symmetric about the axis, narrow field: σ_boresight per axis → σ_px/f/√M rad."""
    cam = Camera.pinhole(2000.0, 1001, 1001)
    R = np.eye(3)
    px = np.array([[500 + dx, 500 + dy] for dx in (-5, 5) for dy in (-5, 5)], float)
    r = cam.unproject(px)
    sigma_px = 0.2
    cov = attitude_bound(cam, R, r, sigma_px, fit_focal=False, fit_principal_point=False)
    per_axis_rad = sigma_px / 2000.0 / np.sqrt(len(r))
    np.testing.assert_allclose(np.sqrt(cov[0, 0]), per_axis_rad, rtol=1e-4)
    np.testing.assert_allclose(np.sqrt(cov[1, 1]), per_axis_rad, rtol=1e-4)
    assert boresight_bound_arcsec(cov) == pytest.approx(np.sqrt(2) * per_axis_rad * ARCSEC_PER_RAD, rel=1e-4)


def test_freeing_camera_terms_never_tightens_and_prior_interpolates():
    _, actual = paper_cameras(focal_error=0.0, offset_px=(0.0, 0.0))
    rng = np.random.default_rng(5)
    R = random_attitudes(rng, 1)[0]
    r = _stars_in_view(actual, R, rng, 10)
    known = boresight_bound_arcsec(attitude_bound(actual, R, r, 0.1, fit_focal=False, fit_principal_point=False))
    f_only = boresight_bound_arcsec(attitude_bound(actual, R, r, 0.1, fit_focal=True, fit_principal_point=False))
    free = boresight_bound_arcsec(attitude_bound(actual, R, r, 0.1))
    held = boresight_bound_arcsec(attitude_bound(actual, R, r, 0.1, prior_pp_px=1.0))
    assert known <= f_only * (1 + 1e-9) and f_only <= held * (1 + 1e-9) and held <= free * (1 + 1e-9)
    assert free > 2 * known  # the optical axis is nearly a rotation in one frame
    # per-star σ: doubling every σ doubles the bound
    twice = boresight_bound_arcsec(attitude_bound(actual, R, r, np.full(len(r), 0.2)))
    assert twice == pytest.approx(2 * free, rel=1e-6)


def test_bad_input_is_named():
    cam = Camera.pinhole(2000.0, 1001, 1001)
    r = cam.unproject(np.array([[400.0, 400.0], [600.0, 450.0], [500.0, 650.0]]))
    with pytest.raises(ValueError, match="M >= 3"):
        attitude_bound(cam, np.eye(3), r[:2], 0.1)
    with pytest.raises(ValueError, match="sigma_px"):
        attitude_bound(cam, np.eye(3), r, 0.0)
    with pytest.raises(ValueError, match="sigma_px"):
        attitude_bound(cam, np.eye(3), r, [0.1, 0.1])
    with pytest.raises(ValueError, match="behind"):
        attitude_bound(cam, np.diag([1.0, -1.0, -1.0]), r, 0.1)
    with pytest.raises(ValueError, match="cov_rad2"):
        boresight_bound_arcsec(np.eye(2))
