"""startrack.calibrate.fit_frame: the single-frame camera fit (f, cx, cy, attitude) on calibrate's mrcal model.

Truth: startrack.calibrate.synthetic (catalogue stars projected by the actual camera, Gaussian
centroid noise, initial attitude from the nominal camera). The reference is a hand-written
pinhole Gauss-Newton (``_reference_pinhole_fit`` below: identify's former in-frame fit), an independent
implementation of the same estimator, and the Cramér-Rao bound of the same stars gives σ.
"""

from __future__ import annotations

import numpy as np
import pytest

from startrack.attitude import attitude_error_deg
from startrack.calibrate import cramer_rao_bound, fit_frame
from startrack.calibrate.synthetic import paper_cameras, simulate_matches
from startrack.camera import Camera
from startrack.catalog import load_catalog
from startrack.geometry import rotation_from_axis_angle

SIGMA_PX = 0.1


@pytest.fixture(scope="module")
def sim():
    nominal, actual = paper_cameras(0.02, (10.24, -10.24))  # the paper's Test 7
    return simulate_matches(
        load_catalog(5.5), nominal, actual, 6, SIGMA_PX, np.random.default_rng(3), min_stars=20, max_stars=20
    )


def _crb(camera, R, r):
    return cramer_rao_bound(camera, [R], [r], SIGMA_PX)["sigma"]


def test_agrees_with_the_pinhole_in_frame_fit(sim):
    for fm, R_true in zip(sim.frames, sim.R_true):
        sig = _crb(sim.actual, R_true, fm.r_icrs)
        for fit_pp in (True, False):
            cam_a, R_a, rms_a = _reference_pinhole_fit(
                fm.px, fm.r_icrs, fm.R_init, sim.nominal, fit_principal_point=fit_pp, sigma_px=SIGMA_PX
            )
            cam_b, R_b, rms_b = fit_frame(
                fm.px, fm.r_icrs, fm.R_init, sim.nominal, fit_principal_point=fit_pp, sigma_px=SIGMA_PX
            )
            assert abs(cam_b.focal_length_px - cam_a.focal_length_px) < 1e-3 * sig["f"]
            assert abs(cam_b.cx_px - cam_a.cx_px) < 1e-3 * sig["cx"]
            assert abs(cam_b.cy_px - cam_a.cy_px) < 1e-3 * sig["cy"]
            assert attitude_error_deg(R_a, R_b) < 1e-6
            assert rms_b == pytest.approx(rms_a, rel=1e-6)
            if not fit_pp:
                assert (cam_b.cx_px, cam_b.cy_px) == (sim.nominal.cx_px, sim.nominal.cy_px)


def test_recovers_the_simulated_focal_length(sim):
    f_true = sim.actual.focal_length_px
    for fm, R_true in zip(sim.frames, sim.R_true):
        cam, R, rms = fit_frame(fm.px, fm.r_icrs, fm.R_init, sim.nominal, sigma_px=SIGMA_PX)
        sig_f = _crb(sim.actual, R_true, fm.r_icrs)["f"]  # the prior on cx, cy only tightens f
        assert abs(cam.focal_length_px - f_true) < 3 * sig_f, (cam.focal_length_px, f_true, sig_f)
        assert abs(cam.focal_length_px - sim.nominal.focal_length_px) > 50  # it moved from the nominal 2 % off
        assert 0.5 * SIGMA_PX < rms / np.sqrt(2) < 1.5 * SIGMA_PX  # per-axis RMS at the centroid noise


def test_distortion_is_kept_and_modelled():
    """A distorted camera (OPENCV4): the mrcal model keeps k1.. and still recovers f; a pinhole would not."""
    dist = [-0.1, 0.05, 2e-4, -1e-4]
    nominal = Camera.pinhole(2803.9, 1024, 1024, distortion=dist)
    actual = Camera.pinhole(2803.9 * 1.01, 1024, 1024, distortion=dist)
    s = simulate_matches(
        load_catalog(5.5), nominal, actual, 3, SIGMA_PX, np.random.default_rng(5), min_stars=20, max_stars=30
    )
    for fm, R_true in zip(s.frames, s.R_true):
        cam, _, rms = fit_frame(fm.px, fm.r_icrs, fm.R_init, nominal, sigma_px=SIGMA_PX)
        assert cam.lensmodel == nominal.lensmodel and np.array_equal(cam.intrinsics[4:], nominal.intrinsics[4:])
        sig_f = cramer_rao_bound(actual, [R_true], [fm.r_icrs], SIGMA_PX, lensmodel=actual.lensmodel)["sigma"]["f"]
        assert abs(cam.focal_length_px - actual.focal_length_px) < 3 * sig_f
        assert rms < 3 * SIGMA_PX


def test_prior_holds_the_principal_point(sim):
    fm = sim.frames[0]
    tight, _, _ = fit_frame(fm.px, fm.r_icrs, fm.R_init, sim.nominal, prior_pp_px=1e-3, sigma_px=SIGMA_PX)
    assert np.hypot(tight.cx_px - sim.nominal.cx_px, tight.cy_px - sim.nominal.cy_px) < 0.01


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(px=np.zeros((2, 2))), "M >= 3"),
        (dict(r_icrs=np.zeros((4, 3)) + [0, 0, 1]), r"r_icrs must be \(20, 3\)"),
        (dict(R_init=np.eye(2)), "R_init must be"),
        (dict(sigma_px=0.0), "sigma_px must be > 0"),
        (dict(prior_pp_px=-1.0), "prior_pp_px must be > 0"),
        (dict(R_init="flip"), "behind the camera"),
    ],
)
def test_bad_input(sim, kwargs, match):
    fm = sim.frames[0]
    args = dict(px=fm.px, r_icrs=fm.r_icrs, R_init=fm.R_init, camera=sim.nominal, sigma_px=SIGMA_PX)
    args.update(kwargs)
    if isinstance(args["R_init"], str):  # the camera turned around: every star behind it
        args["R_init"] = np.diag([1.0, -1.0, -1.0]) @ fm.R_init
    with pytest.raises(ValueError, match=match):
        fit_frame(args.pop("px"), args.pop("r_icrs"), args.pop("R_init"), args.pop("camera"), **args)


# ---- the independent reference ------------------------------------------------------------------
def _reference_pinhole_fit(
    q_px,
    r_icrs,
    R_init,
    camera,
    fit_principal_point: bool = True,
    prior_pp_px: float | None = None,
    sigma_px: float = 0.1,
    iterations: int = 8,
):
    """Fit focal length, principal point and attitude to one frame's identified stars.

    Gauss-Newton on the pinhole ``x = f·X/Z + cx``, ``y = f·a·Y/Z + cy``
    (a = fy/fx of the nominal camera) with a small rotation of the attitude.

    Parameters
    ----------
    q_px : (M, 2)
        Pixel coordinates of the identified stars (as read with ``camera``).
    r_icrs : (M, 3)
        Their catalogue unit vectors.
    R_init : (3, 3)
        Starting ``R_cam_icrs``.
    camera : Camera
        The nominal camera (starting intrinsics; only the pinhole terms are fitted,
        the distortion terms are kept).
    fit_principal_point : bool
        Fit cx, cy as well as f (needs stars spread over the field).
    prior_pp_px : float, optional
        1σ (px) of a Gaussian prior holding the principal point near the nominal one;
        default 5 % of half the width. The optical axis is nearly degenerate with the
        attitude in one frame.
    sigma_px : float
        1σ centroid error (px) of the stars, weighting them against the prior.

    Returns
    -------
    camera : Camera
        The corrected camera (same lens model; f, cx, cy replaced; fy/fx kept).
    R : (3, 3)
        Fitted attitude.
    rms_px : float
        RMS pixel residual (norm per star) of the fit.
    """
    q = np.asarray(q_px, float)
    r = np.asarray(r_icrs, float)
    m = q.shape[0]
    f, cx, cy = camera.focal_length_px, camera.cx_px, camera.cy_px
    cx0, cy0 = cx, cy
    a = camera.fy_px / camera.fx_px
    prior = prior_pp_px if prior_pp_px is not None else 0.05 * camera.width_px / 2
    w_prior = 1.0 / prior
    R = np.asarray(R_init, float)
    for _ in range(iterations):
        # Gauss-Newton on (rotation increment, f, cx, cy): joint, because cx, cy and the
        # attitude are nearly degenerate and alternating between them converges slowly
        c = r @ R.T
        X, Y, Z = c[:, 0], c[:, 1], c[:, 2]
        pred = np.column_stack([f * X / Z + cx, f * a * Y / Z + cy])
        res = (q - pred).ravel() / sigma_px
        dxdc = np.zeros((m, 2, 3))
        dxdc[:, 0, 0], dxdc[:, 0, 2] = f / Z, -f * X / Z**2
        dxdc[:, 1, 1], dxdc[:, 1, 2] = f * a / Z, -f * a * Y / Z**2
        skew_c = np.zeros((m, 3, 3))  # dc/dθ = -[c×]
        skew_c[:, 0, 1], skew_c[:, 0, 2], skew_c[:, 1, 2] = Z, -Y, X
        skew_c[:, 1, 0], skew_c[:, 2, 0], skew_c[:, 2, 1] = -Z, Y, -X
        J = np.zeros((m, 2, 6))
        J[:, :, :3] = dxdc @ skew_c
        J[:, 0, 3], J[:, 1, 3] = X / Z, a * Y / Z
        J[:, 0, 4], J[:, 1, 5] = 1.0, 1.0
        J = J.reshape(2 * m, 6) / sigma_px
        if fit_principal_point:
            Jp = np.zeros((2, 6))
            Jp[0, 4], Jp[1, 5] = w_prior, w_prior
            J = np.vstack([J, Jp])
            res = np.concatenate([res, [w_prior * (cx0 - cx), w_prior * (cy0 - cy)]])
        else:
            J = J[:, :4]
        step = np.linalg.lstsq(J, res, rcond=None)[0]
        th = np.linalg.norm(step[:3])
        if th > 0:
            R = rotation_from_axis_angle(step[:3], th) @ R
        f += step[3]
        if fit_principal_point:
            cx += step[4]
            cy += step[5]
        if np.max(np.abs(step[3:])) < 1e-6 and th < 1e-10:
            break
    c = r @ R.T
    pred = np.column_stack([f * c[:, 0] / c[:, 2] + cx, f * a * c[:, 1] / c[:, 2] + cy])
    rms = float(np.sqrt(np.mean(np.sum((pred - q) ** 2, axis=1))))
    return camera.with_pinhole_terms(f * (1 + a) / 2, cx, cy), R, rms
