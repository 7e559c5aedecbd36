"""Identification corrects stellar aberration: attitude and focal length unbiased by the observer's motion."""

import numpy as np
import pytest

from startrack.aberration import observer_velocity_kms
from startrack.app.output import frame_result_to_dict
from startrack.app.solver import Solver, SolverConfig
from startrack.attitude import R_from_radec_roll
from startrack.render.vectors import observe_vectors

OBSTIME = "2025-03-20T12:00:00"


def _error_arcsec(R_est, R_true):
    c = np.clip((np.trace(R_est @ R_true.T) - 1) / 2, -1, 1)
    return float(np.degrees(np.arccos(c)) * 3600)


def test_aberration_corrected_attitude_is_unbiased(paper_camera):
    v = observer_velocity_kms(OBSTIME)  # Earth's orbital velocity: ~30 km/s, aberration up to 20″
    plain = Solver(paper_camera, SolverConfig(sigma_arcsec=2.0, mag_limit=6.0))
    corrected = Solver(paper_camera, SolverConfig(sigma_arcsec=2.0, mag_limit=6.0, obstime_utc=OBSTIME))
    rng = np.random.default_rng(3)
    err_plain, err_corr = [], []
    for _ in range(6):
        R = R_from_radec_roll(rng.uniform(0, 360), rng.uniform(-60, 60), rng.uniform(0, 360))
        obs = observe_vectors(plain.catalog, R, paper_camera, paper_camera, 2.0, rng, velocity_kms=v)
        a = plain.identify_centroids(obs.px[:, 0], obs.px[:, 1])
        b = corrected.identify_centroids(obs.px[:, 0], obs.px[:, 1])
        assert a.ok and b.ok
        err_plain.append(_error_arcsec(a.identification.R_cam_icrs, R))
        err_corr.append(_error_arcsec(b.identification.R_cam_icrs, R))
        d = frame_result_to_dict(b)
        assert d["obstime_utc"] == OBSTIME and np.allclose(d["observer_velocity_kms"], v)
    assert np.median(err_plain) > 5.0  # the uncorrected attitude is off by the aberration (~10-20″)
    assert np.median(err_corr) < 0.3 * np.median(err_plain)


def test_bad_time_and_velocity_are_refused():
    with pytest.raises(ValueError):
        SolverConfig(obstime_utc="yesterday at noon")
    with pytest.raises(ValueError, match="velocity_kms"):
        SolverConfig(velocity_kms=(1.0, 2.0))
