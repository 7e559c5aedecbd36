"""The tracker corrects stellar aberration with each frame's own observation time (issue 14)."""

import numpy as np
import pytest

from startrack.aberration import observer_velocity_kms
from startrack.app.solver import Solver, SolverConfig
from startrack.app.tracker import Tracker
from startrack.attitude import R_from_radec_roll, attitude_error_deg
from startrack.camera import stars_in_view
from startrack.catalog import load_catalog
from startrack.geometry import rotation_exp
from startrack.identify.track import apparent_catalog

DT_S = 0.1
OMEGA_RAD_S = np.radians(0.3) * np.array([0.6, -0.0, 0.8])
# Earth's velocity reverses in six months: the apparent sky moves by up to 41″ between these times
TIMES = ["2025-03-20T12:00:00", "2025-09-20T12:00:00"]
NOISE_PX = 0.02


@pytest.fixture(scope="module")
def catalog():
    return load_catalog(6.0, 2025.0)


def _frames(catalog, camera, n, seed):
    """Frames (x, y, flux, R_true, obstime) whose stars are at their apparent directions at that frame's time."""
    rng = np.random.default_rng(seed)
    R0 = R_from_radec_roll(40.0, 75.0, 10.0)  # near the ecliptic pole's opposite side: aberration ~20″
    out = []
    for k in range(n):
        t = TIMES[k % 2]
        R = rotation_exp(-OMEGA_RAD_S * DT_S * k) @ R0
        rows, _, px = stars_in_view(apparent_catalog(catalog, observer_velocity_kms(t)), R, camera)
        q = px + rng.normal(0, NOISE_PX, px.shape)
        out.append((q[:, 0], q[:, 1], 10 ** (-0.4 * catalog.mag[rows]), R, t))
    return out


def _run(tracker, frames, per_frame: bool):
    return [
        tracker.feed(x, y, f, time_s=k * DT_S, obstime_utc=t if per_frame else None)
        for k, (x, y, f, _, t) in enumerate(frames)
    ]


def test_per_frame_obstime_reaches_the_aberration_correction(paper_camera, catalog):
    frames = _frames(catalog, paper_camera, 8, seed=2)
    solver = Solver(paper_camera, SolverConfig(mag_limit=5.1, sigma_arcsec=2.0))
    res = _run(Tracker(solver), frames, per_frame=True)
    assert [r.mode for r in res][2:] == ["track"] * 6
    err = []
    for r, (*_, R, t) in zip(res, frames):
        assert r.ok and r.obstime_utc == t
        np.testing.assert_allclose(r.velocity_kms, observer_velocity_kms(t))
        err.append(attitude_error_deg(r.identification.R_cam_icrs, R) * 3600)
    # uncorrected, each frame is off by its own time's aberration (the two alternate, ~20″ apart each way)
    plain = _run(Tracker(solver), frames, per_frame=False)
    err_plain = [
        attitude_error_deg(r.identification.R_cam_icrs, R) * 3600 for r, (*_, R, _) in zip(plain, frames) if r.ok
    ]
    assert all(r.velocity_kms is None for r in plain)
    assert np.median(err_plain) > 8.0
    assert max(err) < 3.0 and np.median(err) < 0.25 * np.median(err_plain)


def test_bad_obstime_is_refused(paper_camera):
    tracker = Tracker(Solver(paper_camera, SolverConfig(mag_limit=5.1, sigma_arcsec=2.0)))
    with pytest.raises(ValueError):
        tracker.feed([1.0, 2.0, 3.0], [1.0, 2.0, 3.0], obstime_utc="not a time")


def test_feed_image_takes_the_files_own_time(paper_camera, tmp_path, monkeypatch):
    """An image's DATE-OBS / EXIF time (read_image_time) becomes that frame's aberration time."""
    import cv2

    import startrack.imageio

    path = tmp_path / "frame.png"
    cv2.imwrite(str(path), np.full((paper_camera.height_px, paper_camera.width_px), 100, np.uint16))
    monkeypatch.setattr(startrack.imageio, "read_image_time", lambda p: TIMES[1] if str(p) == str(path) else None)
    tracker = Tracker(Solver(paper_camera, SolverConfig(mag_limit=5.1, sigma_arcsec=2.0)))
    res = tracker.feed_image(path)
    assert res.obstime_utc == TIMES[1]
    np.testing.assert_allclose(res.velocity_kms, observer_velocity_kms(TIMES[1]))
    assert tracker.feed_image(path, obstime_utc=TIMES[0]).obstime_utc == TIMES[0]  # an explicit time wins
