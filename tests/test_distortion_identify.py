"""Identification through a distorted camera: as good as a pinhole camera on pinhole data.

A wide camera (1392×1040, 27° horizontal FOV, LENSMODEL_OPENCV4 with k1 = -0.12: ~9 px, ~11′, at the
corners) is simulated at the vector level; the chain (Pyramid, the improved NDSIA and its refit, the
extension, the final fit) and tracking read the centroids through ``camera.unproject`` and predict
with ``camera.project`` (mrcal), so with the distorted camera as nominal the residuals are the
centroid noise σ and no star is misidentified, as with an undistorted camera on undistorted data.
"""

import numpy as np
import pytest

from startrack.app.solver import Solver, SolverConfig
from startrack.attitude import R_from_radec_roll, angular_residuals_arcsec
from startrack.camera import Camera
from startrack.identify.track import match_predicted
from startrack.render.vectors import observe_vectors

W_PX, H_PX = 1392, 1040
F_PX = (W_PX / 2) / np.tan(np.radians(13.5))  # 27° across the imager for the pinhole
SIGMA_ARCSEC = 10.0
PINHOLE = Camera.pinhole(F_PX, W_PX, H_PX)
DISTORTED = Camera.pinhole(F_PX, W_PX, H_PX, distortion=[-0.12, 0.0, 0.0, 0.0])


def _attitudes(n: int, seed: int):
    rng = np.random.default_rng(seed)
    return [R_from_radec_roll(rng.uniform(0, 360), rng.uniform(-60, 60), rng.uniform(0, 360)) for _ in range(n)]


def _error_arcsec(R_est, R_true) -> float:
    c = np.clip((np.trace(R_est @ R_true.T) - 1) / 2, -1, 1)
    return float(np.degrees(np.arccos(c)) * 3600)


def _run(camera: Camera, method: str, n: int = 5, seed: int = 5, **config):
    """Identify ``n`` frames seen by ``camera`` with ``camera`` as nominal: per frame (method, identified,
    wrong ids, residual RMS ″, attitude error ″, solved camera)."""
    solver = Solver(camera, SolverConfig(sigma_arcsec=SIGMA_ARCSEC, mag_limit=6.0, method=method, **config))
    rng = np.random.default_rng(seed)
    out = []
    for R in _attitudes(n, seed):
        obs = observe_vectors(solver.match_catalog, R, camera, camera, SIGMA_ARCSEC, rng, n_spikes=2)
        res = solver.identify_centroids(obs.px[:, 0], obs.px[:, 1])
        assert res.ok, res.identification.reason
        ident = res.identification
        got = ident.hip >= 0
        out.append(
            (
                ident.method,
                int(got.sum()),
                int(np.count_nonzero(ident.hip[got] != obs.hip[got])),
                ident.residual_rms_arcsec,
                _error_arcsec(ident.R_cam_icrs, R),
                res.solved_camera,
            )
        )
    return out


def test_the_distortion_matters():
    """Control: read through a pinhole, the distorted camera's stars are off by arcminutes at the corners."""
    corner = np.array([[10.0, 10.0], [W_PX - 10.0, H_PX - 10.0]])
    sep = angular_residuals_arcsec(np.eye(3), PINHOLE.unproject(corner), DISTORTED.unproject(corner))
    assert np.all(sep > 300.0)


@pytest.mark.parametrize("method", ["pyramid", "ndsia"])
def test_distorted_nominal_identifies_as_well_as_pinhole(method):
    extra = {"nd_mag_limit": 5.0} if method == "ndsia" else {}
    pin = _run(PINHOLE, method, **extra)
    dist = _run(DISTORTED, method, **extra)
    for runs in (pin, dist):
        assert all(wrong == 0 for _, _, wrong, _, _, _ in runs)
        assert all(n >= 50 for _, n, _, _, _, _ in runs)  # the extension reached the whole frame
        rms = np.array([r[3] for r in runs])
        assert np.all((rms > 0.7 * SIGMA_ARCSEC) & (rms < 1.3 * SIGMA_ARCSEC)), rms
        assert np.median([r[4] for r in runs]) < 5.0  # attitude to ~σ/√N
    rms_pin = np.median([r[3] for r in pin])
    rms_dist = np.median([r[3] for r in dist])
    assert abs(rms_dist - rms_pin) < 0.15 * SIGMA_ARCSEC
    if method == "ndsia":
        assert all(m.startswith("ndsia") for m, *_ in dist)
    for *_, cam in dist:  # the final fit keeps the camera's distortion
        assert cam.lensmodel == DISTORTED.lensmodel
        np.testing.assert_allclose(cam.distortion, DISTORTED.distortion)


def test_tracking_through_distortion():
    """Tracking from a predicted attitude 0.03° off: every star matched right, residuals ~σ."""
    solver = Solver(DISTORTED, SolverConfig(sigma_arcsec=SIGMA_ARCSEC, mag_limit=6.0))
    rng = np.random.default_rng(11)
    a = np.radians(0.03)
    kick = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    for R in _attitudes(3, 11):
        obs = observe_vectors(solver.match_catalog, R, DISTORTED, DISTORTED, SIGMA_ARCSEC, rng)
        tr = match_predicted(obs.px[:, 0], obs.px[:, 1], solver.match_catalog, kick @ R, DISTORTED, window_px=15.0)
        assert tr.ok, tr.reason
        got = tr.hip >= 0
        assert got.sum() >= 0.95 * obs.hip.size
        assert np.all(tr.hip[got] == obs.hip[got])
        assert 0.7 * SIGMA_ARCSEC < tr.residual_rms_arcsec < 1.3 * SIGMA_ARCSEC
        assert _error_arcsec(tr.R_cam_icrs, R) < 5.0
