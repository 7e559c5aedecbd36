"""startrack.calibrate.fit_frame: the single-frame camera fit (f, cx, cy, attitude) on calibrate's mrcal model.

Truth: startrack.calibrate.synthetic (catalogue stars projected by the actual camera, Gaussian
centroid noise, initial attitude from the nominal camera). The reference is the hand-written
pinhole Gauss-Newton of identify (``fit_pinhole_in_frame``), an independent implementation of
the same estimator, and the Cramér-Rao bound of the same stars gives σ.
"""
from __future__ import annotations

import numpy as np
import pytest

from startrack.attitude import attitude_error_deg
from startrack.calibrate import cramer_rao_bound, fit_frame
from startrack.calibrate.synthetic import paper_cameras, simulate_matches
from startrack.camera import Camera
from startrack.catalog import load_catalog
from startrack.identify.chain import fit_pinhole_in_frame

SIGMA_PX = 0.1


@pytest.fixture(scope="module")
def sim():
    nominal, actual = paper_cameras(0.02, (10.24, -10.24))  # the paper's Test 7
    return simulate_matches(load_catalog(5.5), nominal, actual, 6, SIGMA_PX, np.random.default_rng(3),
                            min_stars=20, max_stars=20)


def _crb(camera, R, r):
    return cramer_rao_bound(camera, [R], [r], SIGMA_PX)["sigma"]


def test_agrees_with_the_pinhole_in_frame_fit(sim):
    for fm, R_true in zip(sim.frames, sim.R_true):
        sig = _crb(sim.actual, R_true, fm.r_icrs)
        for fit_pp in (True, False):
            cam_a, R_a, rms_a = fit_pinhole_in_frame(fm.px, fm.r_icrs, fm.R_init, sim.nominal,
                                                     fit_principal_point=fit_pp, sigma_px=SIGMA_PX)
            cam_b, R_b, rms_b = fit_frame(fm.px, fm.r_icrs, fm.R_init, sim.nominal, fit_principal_point=fit_pp,
                                          sigma_px=SIGMA_PX)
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
    s = simulate_matches(load_catalog(5.5), nominal, actual, 3, SIGMA_PX, np.random.default_rng(5), min_stars=20,
                         max_stars=30)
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


@pytest.mark.parametrize("kwargs, match", [
    (dict(px=np.zeros((2, 2))), "M >= 3"),
    (dict(r_icrs=np.zeros((4, 3)) + [0, 0, 1]), r"r_icrs must be \(20, 3\)"),
    (dict(R_init=np.eye(2)), "R_init must be"),
    (dict(sigma_px=0.0), "sigma_px must be > 0"),
    (dict(prior_pp_px=-1.0), "prior_pp_px must be > 0"),
    (dict(R_init="flip"), "behind the camera"),
])
def test_bad_input(sim, kwargs, match):
    fm = sim.frames[0]
    args = dict(px=fm.px, r_icrs=fm.r_icrs, R_init=fm.R_init, camera=sim.nominal, sigma_px=SIGMA_PX)
    args.update(kwargs)
    if isinstance(args["R_init"], str):  # the camera turned around: every star behind it
        args["R_init"] = np.diag([1.0, -1.0, -1.0]) @ fm.R_init
    with pytest.raises(ValueError, match=match):
        fit_frame(args.pop("px"), args.pop("r_icrs"), args.pop("R_init"), args.pop("camera"), **args)
