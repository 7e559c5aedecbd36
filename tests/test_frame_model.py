"""The final single-frame fit: honest covariance, and the principal point freed only when the data ask."""

import numpy as np
import pytest

from startrack.attitude import R_from_radec_roll
from startrack.calibrate import fit_frame_model, select_frame_model
from startrack.camera import Camera, stars_in_view
from startrack.catalog import load_catalog

NOM = Camera.pinhole(2803.9, 1024, 1024)
CAMERAS = {
    "nominal": NOM,
    "f only": Camera.pinhole(2803.9 * 1.02, 1024, 1024),
    "f and axis": Camera.pinhole(2803.9 * 1.02, 1024, 1024, cx_px=521.74, cy_px=501.26),
}


@pytest.fixture(scope="module")
def catalog():
    return load_catalog(6.5, 2025.0)


def _frames(catalog, actual, n, seed, sigma_px=0.1):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        R = R_from_radec_roll(rng.uniform(0, 360), rng.uniform(-60, 60), rng.uniform(0, 360))
        rows, _, px = stars_in_view(catalog, R, actual, margin_px=2.0)
        yield R, px + rng.normal(0, sigma_px, px.shape), catalog.vectors_icrs[rows]


def _rotation_error(R_est, R_true):
    """Small rotation w (rad, camera axes) with R_est = exp([w×]) R_true."""
    d = R_est @ R_true.T
    return np.array([d[2, 1] - d[1, 2], d[0, 2] - d[2, 0], d[1, 0] - d[0, 1]]) / 2


@pytest.mark.parametrize("name", list(CAMERAS))
def test_attitude_error_over_sigma_is_standard_normal(catalog, name):
    """Over 200 seeded frames, (error / σ) per axis has unit RMS: the covariance is honest."""
    z, chosen = [], []
    for R, q, r in _frames(catalog, CAMERAS[name], 200, seed=1):
        fit = select_frame_model(q, r, R, NOM, sigma_px=0.1, prior_pp_px=15.36)
        w = _rotation_error(fit.R_cam_icrs, R)
        z.append(w / np.sqrt(np.diag(fit.rotation_covariance_rad2)))
        chosen.append("cx" in fit.names)
    rms = np.sqrt(np.mean(np.square(z), axis=0))
    assert np.all((rms > 0.8) & (rms < 1.25)), rms
    # the axis is freed when it moved (10 px) and kept when it did not
    if name == "f and axis":
        assert np.mean(chosen) > 0.95
    else:
        assert np.mean(chosen) < 0.1


def test_focal_length_recovered_within_three_sigma(catalog):
    act = CAMERAS["f only"]
    pulls = []
    for R, q, r in _frames(catalog, act, 40, seed=2):
        fit = fit_frame_model(q, r, R, NOM, sigma_px=0.1, fit_focal=True)
        pulls.append((fit.camera.focal_length_px - act.focal_length_px) / fit.sigma_of("f"))
    assert np.max(np.abs(pulls)) < 4.0 and 0.7 < np.sqrt(np.mean(np.square(pulls))) < 1.4


def test_robust_weights_hold_off_an_outlier(catalog):
    R, q, r = next(_frames(catalog, NOM, 1, seed=3))
    q_bad = q.copy()
    q_bad[0] += [6.0, -4.0]  # one blended / misplaced centroid
    fit = fit_frame_model(q_bad, r, R, NOM, sigma_px=0.1)
    clean = fit_frame_model(q, r, R, NOM, sigma_px=0.1)
    assert fit.weights[0] < 0.1 and np.all(fit.weights[1:] > 0.5)
    assert np.linalg.norm(_rotation_error(fit.R_cam_icrs, clean.R_cam_icrs)) < 3 * np.sqrt(
        np.trace(clean.rotation_covariance_rad2)
    )


def test_shrink_fit_judges_outliers_against_the_scatter_the_stars_show(catalog):
    """σ stated 5× the true one (a centroid floor): "shrink" follows the residuals, for the covariance and
    for Huber's threshold; a star 12 true σ off (2.4 stated σ) is held off there and kept by "up"."""
    R, q, r = next(_frames(catalog, NOM, 1, seed=3, sigma_px=0.02))
    q_bad = q.copy()
    q_bad[0] += [0.24, 0.0]
    up = fit_frame_model(q_bad, r, R, NOM, sigma_px=0.1)
    shrink = fit_frame_model(q_bad, r, R, NOM, sigma_px=0.1, rescale="shrink")
    assert up.weights[0] == 1.0 and shrink.weights[0] < 0.5 and np.all(shrink.weights[1:] > 0.5)
    m = len(q)
    assert 0.15 < shrink.scale < 0.5 < up.scale == 1.0  # (χ² + 4) / (dof + 4) of 0.02-px residuals stated 0.1
    assert shrink.dof == 2 * m - 4


def test_bad_input():
    with pytest.raises(ValueError, match="sigma_px"):
        fit_frame_model(np.zeros((4, 2)) + 500, np.tile([0, 0, 1.0], (4, 1)), np.eye(3), NOM, sigma_px=0.0)
    with pytest.raises(ValueError, match="rescale"):
        fit_frame_model(
            np.zeros((4, 2)) + 500, np.tile([0, 0, 1.0], (4, 1)), np.eye(3), NOM, sigma_px=0.1, rescale="down"
        )


def test_identify_json_carries_the_attitude_covariance(paper_camera):
    from startrack.app.output import frame_result_to_dict
    from startrack.app.solver import Solver, SolverConfig
    from startrack.render.vectors import observe_vectors

    solver = Solver(paper_camera, SolverConfig(sigma_arcsec=10.0, mag_limit=5.1))
    rng = np.random.default_rng(4)
    obs = observe_vectors(
        solver.catalog, R_from_radec_roll(83.8, -5.4, 20.0), paper_camera, CAMERAS["f only"], 10.0, rng
    )
    res = solver.identify_centroids(obs.px[:, 0], obs.px[:, 1])
    assert res.ok
    a = frame_result_to_dict(res)["attitude"]
    C = np.array(a["covariance_arcsec2"])
    assert C.shape == (3, 3) and np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
    assert a["sigma_boresight_arcsec"] == pytest.approx(np.sqrt(C[0, 0] + C[1, 1]))
    # the axis (held: it did not move) is uncertain by the default 15 px, ~1100″ of boresight: the stated σ
    # carries it; given the camera, roll is the weak axis of a star field
    Crel = res.identification.relative_attitude_covariance_arcsec2
    assert 0 < np.sqrt(Crel[0, 0] + Crel[1, 1]) < np.sqrt(Crel[2, 2]) < a["sigma_boresight_arcsec"]
    assert a["sigma_roll_arcsec"] == pytest.approx(np.sqrt(C[2, 2]))
    # a datasheet camera states no σ: the attitude σ is marginal over the 3 % rules, and says so
    assert a["marginal_over"] == {
        "focal_uncertainty": 0.03,
        "oa_uncertainty_px": pytest.approx(0.03 * 512),
        "focal_source": "3 % rule",
        "oa_source": "3 % rule",
    }
    fit = res.identification.camera_fit
    assert (
        fit is not None
        and abs(fit.focal_length_px - CAMERAS["f only"].focal_length_px) < 4 * fit.sigma_focal_length_px + 0.5
    )
