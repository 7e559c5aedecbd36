"""startrack.calibrate: intrinsics + per-frame attitude least squares against simulated truth.

Truth comes from startrack.calibrate.synthetic: catalogue stars projected by the *actual*
camera (mrcal) with Gaussian centroid noise of 10" per image axis (10 / 73.56 = 0.136 px
for the paper camera), a few wrong matches, and initial attitudes solved with the *nominal*
camera. Every check compares with that independent truth, finite differences, or the
Cramér–Rao bound of the same stars.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from startrack.attitude import attitude_error_deg, rotation_from_axis_angle, solve_wahba_svd
from startrack.calibrate import CalibrationError, FrameMatches, calibrate_camera, cramer_rao_bound
from startrack.calibrate.model import (
    IntrinsicsLayout,
    StackedStars,
    left_jacobian,
    residuals_and_jacobian,
    rotation_exp,
)
from startrack.calibrate.synthetic import paper_cameras, sigma_px_per_axis, simulate_matches
from startrack.camera import Camera
from startrack.catalog import load_catalog

DIST = [-0.1, 0.05, 2e-4, -1e-4]  # k1, k2, p1, p2: about 5 px of barrel distortion at the corners


@pytest.fixture(scope="module")
def catalog():
    return load_catalog(6.0)


@pytest.fixture(scope="module")
def cams():
    return paper_cameras()  # Test 7: +2 % focal error, OA offset (10.24, -10.24) px


@pytest.fixture(scope="module")
def sigma(cams):
    return 10.0 / cams[0].pixel_scale_arcsec()


def _truth(actual):
    return {
        "f": actual.focal_length_px,
        "fx": actual.fx_px,
        "fy": actual.fy_px,
        "cx": actual.cx_px,
        "cy": actual.cy_px,
        **dict(zip(["k1", "k2", "p1", "p2", "k3"], actual.intrinsics[4:])),
    }


def _z(result, actual):
    t = _truth(actual)
    return np.array([(result.estimate[n] - t[n]) / result.sigma[n] for n in result.param_names])


def _good_stars(sim):
    """ICRS vectors of the correctly matched stars per frame (for the bound)."""
    return [f.r_icrs[~w] for f, w in zip(sim.frames, sim.wrong)]


# ---- the model -----------------------------------------------------------------
def test_rotation_exp_matches_rodrigues():
    rng = np.random.default_rng(0)
    for _ in range(5):
        w = rng.normal(size=3) * rng.uniform(1e-9, 2.0)
        np.testing.assert_allclose(rotation_exp(w), rotation_from_axis_angle(w, np.linalg.norm(w)), atol=1e-12)
    np.testing.assert_allclose(rotation_exp(np.zeros(3)), np.eye(3))


def test_left_jacobian_by_finite_differences():
    w = np.array([0.3, -0.2, 0.5])
    d = 1e-6
    Jl = left_jacobian(w)
    for j in range(3):
        e = np.zeros(3)
        e[j] = d
        # exp((w + e)) exp(w)^T = exp([Jl e x]) to first order
        D = rotation_exp(w + e) @ rotation_exp(w).T
        approx = np.array([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0], D[1, 0] - D[0, 1]]) / 2 / d
        np.testing.assert_allclose(approx, Jl[:, j], atol=1e-5)


@pytest.mark.parametrize(
    "lensmodel,separate", [("LENSMODEL_PINHOLE", False), ("LENSMODEL_OPENCV4", True), ("LENSMODEL_OPENCV5", False)]
)
def test_jacobian_matches_finite_differences(lensmodel, separate):
    rng = np.random.default_rng(1)
    n_dist = {"LENSMODEL_PINHOLE": 0, "LENSMODEL_OPENCV4": 4, "LENSMODEL_OPENCV5": 5}[lensmodel]
    base = np.concatenate([[2800.0, 2810.0, 515.0, 505.0], [-0.1, 0.05, 1e-3, -1e-3, 0.02][:n_dist]])
    layout = IntrinsicsLayout(lensmodel, separate, True, base[1] / base[0])
    v = rng.normal(size=(12, 3)) * [0.1, 0.1, 0.0] + [0, 0, 1]
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    R_ref = np.array([rotation_from_axis_angle(rng.normal(size=3), 1.0) for _ in range(2)])
    frame = np.repeat([0, 1], 6)
    r_icrs = np.einsum("kji,kj->ki", R_ref[frame], v)
    stars = StackedStars(rng.normal(500, 100, (12, 2)), r_icrs, frame, rng.uniform(0.5, 2, 12), 2)
    x = np.concatenate([layout.pack(base), rng.normal(0, 1e-3, 6)])
    res, Ji, Jr = residuals_and_jacobian(x, stars, layout, base, R_ref)
    P = layout.size
    J = np.zeros((24, P + 6))
    J[:, :P] = Ji.reshape(24, P)
    for i, k in enumerate(frame):
        J[2 * i : 2 * i + 2, P + 3 * k : P + 3 * k + 3] = Jr[i]
    step = np.concatenate([np.abs(layout.pack(base)) * 1e-7 + 1e-9, np.full(6, 1e-7)])
    for j in range(P + 6):
        xp, xm = x.copy(), x.copy()
        xp[j] += step[j]
        xm[j] -= step[j]
        num = (
            residuals_and_jacobian(xp, stars, layout, base, R_ref, False)[0]
            - residuals_and_jacobian(xm, stars, layout, base, R_ref, False)[0]
        ) / (2 * step[j])
        np.testing.assert_allclose(J[:, j], num, rtol=1e-4, atol=1e-4 * np.abs(num).max() + 1e-9)


# ---- recovery against simulated truth --------------------------------------------
def test_noise_free_recovery_is_exact(catalog, cams):
    nominal, actual = cams
    sim = simulate_matches(catalog, nominal, actual, 3, 0.0, np.random.default_rng(3))
    res = calibrate_camera(sim.frames, nominal)
    np.testing.assert_allclose(res.camera.intrinsics, actual.intrinsics, atol=1e-6)
    for R_fit, R_true in zip(res.R_cam_icrs, sim.R_true):
        np.testing.assert_allclose(R_fit, R_true, atol=1e-10)
    assert res.rms_after_px < 1e-6 < res.rms_before_px


def test_test7_ten_frames_with_wrong_matches(catalog, cams, sigma):
    nominal, actual = cams
    sim = simulate_matches(catalog, nominal, actual, 10, sigma, np.random.default_rng(11), n_wrong=3)
    res = calibrate_camera(sim.frames, nominal)
    assert res.determined and res.reasons == []
    # every wrong match rejected, almost no good star lost
    for rep, wrong in zip(res.frames, sim.wrong):
        assert rep.used and not np.any(rep.inlier & wrong)
        assert np.count_nonzero(~rep.inlier & ~wrong) <= 1
    z = _z(res, actual)
    assert np.all(np.abs(z) < 3), z
    assert abs(res.camera.focal_length_px / actual.focal_length_px - 1) <= 1e-4
    crb = cramer_rao_bound(actual, sim.R_true, _good_stars(sim), sigma)
    for n in ("f", "cx", "cy"):
        assert 1 / 1.5 < res.sigma[n] / crb["sigma"][n] < 1.5, (n, res.sigma[n], crb["sigma"][n])
    # the OA offset is recovered, not left at the centre (peer tetra3rs leaves it: 14.5 px)
    assert np.hypot(res.camera.cx_px - actual.cx_px, res.camera.cy_px - actual.cy_px) < 3.0
    assert abs(res.rms_after_px / sigma - 1) < 0.1
    assert res.rms_before_px > 10 * res.rms_after_px


def test_covariance_is_honest_on_a_seeded_batch(catalog, cams, sigma):
    """The true error lies within 3σ in >= 95 % of runs, and z = error/σ has unit spread."""
    nominal, actual = cams
    zs = []
    for seed in range(24):
        sim = simulate_matches(catalog, nominal, actual, 4, sigma, np.random.default_rng(1000 + seed), n_wrong=1)
        zs.append(_z(calibrate_camera(sim.frames, nominal), actual))
    zs = np.array(zs)
    assert np.mean(np.abs(zs) < 3) >= 0.95
    assert 0.7 < zs.std() < 1.4, zs.std()


def test_opencv4_distortion_recovered(catalog, sigma):
    nominal, actual = paper_cameras(distortion=DIST)
    sim = simulate_matches(catalog, nominal, actual, 10, sigma, np.random.default_rng(21), n_wrong=2)
    res = calibrate_camera(sim.frames, nominal, model="opencv4")
    assert res.camera.lensmodel == "LENSMODEL_OPENCV4" and res.determined
    assert res.param_names == ("f", "cx", "cy", "k1", "k2", "p1", "p2")
    assert abs(res.rms_after_px / sigma - 1) <= 0.1
    z = _z(res, actual)
    assert np.all(np.abs(z) < 3), z
    # a pinhole cannot absorb the distortion: its residuals stay well above the noise
    pin = calibrate_camera(sim.frames, nominal, model="pinhole")
    assert pin.rms_after_px > 1.5 * res.rms_after_px


def test_one_frame_gives_f_and_optical_axis(catalog, cams, sigma):
    nominal, actual = cams
    sim = simulate_matches(catalog, nominal, actual, 10, sigma, np.random.default_rng(5), min_stars=40)
    one = calibrate_camera(sim.frames[:1], nominal)
    ten = calibrate_camera(sim.frames, nominal)
    assert one.determined
    assert np.all(np.abs(_z(one, actual)) < 3)
    for n in ("f", "cx", "cy"):
        assert one.sigma[n] > 2 * ten.sigma[n]
    # single-frame σ also agrees with its own bound
    crb = cramer_rao_bound(actual, sim.R_true[:1], [sim.frames[0].r_icrs], sigma)
    assert 1 / 1.5 < one.sigma["cx"] / crb["sigma"]["cx"] < 1.5


def test_poor_start_still_converges_with_all_frames(catalog, sigma):
    """5 % focal error, 50 px OA offset, and initial attitudes off by 2°."""
    nominal, actual = paper_cameras(0.05, (50.0, -30.0))
    sim = simulate_matches(catalog, nominal, actual, 6, sigma, np.random.default_rng(31), n_wrong=2)
    rng = np.random.default_rng(32)
    frames = [
        FrameMatches(f.name, f.px, f.r_icrs, rotation_from_axis_angle(rng.normal(size=3), np.radians(2.0)) @ f.R_init)
        for f in sim.frames
    ]
    res = calibrate_camera(frames, nominal)
    assert res.n_frames_used == 6
    assert np.all(np.abs(_z(res, actual)) < 3)
    # the attitudes are back from 2° to the level of the OA uncertainty (an OA shift is nearly a rotation)
    tol_arcsec = 3 * np.hypot(res.sigma["cx"], res.sigma["cy"]) * nominal.pixel_scale_arcsec() + 10
    for R_fit, R_true in zip(res.R_cam_icrs, sim.R_true):
        assert attitude_error_deg(R_fit, R_true) * 3600 < tol_arcsec


def test_per_star_sigma_weights(catalog, cams, sigma):
    """Heteroscedastic noise with the true sigma_px given: residuals whiten to 1, σ needs no rescaling."""
    nominal, actual = cams
    sim = simulate_matches(catalog, nominal, actual, 8, 0.0, np.random.default_rng(41))
    rng = np.random.default_rng(42)
    frames = []
    for f, q in zip(sim.frames, sim.px_true):
        s_px = np.where(rng.random(len(f)) < 0.5, sigma, 4 * sigma)
        frames.append(
            FrameMatches(f.name, q + rng.normal(size=q.shape) * s_px[:, None], f.r_icrs, f.R_init, sigma_px=s_px)
        )
    res = calibrate_camera(frames, nominal)
    assert res.sigma_residual == pytest.approx(1.0, abs=0.1)
    assert np.all(np.abs(_z(res, actual)) < 3)
    trusted = calibrate_camera(frames, nominal, scale_covariance=False)
    for n in res.param_names:
        assert trusted.sigma[n] == pytest.approx(res.sigma[n], rel=0.1)
    # ignoring the weights loses information: the weighted σ is smaller
    unweighted = calibrate_camera([FrameMatches(f.name, f.px, f.r_icrs, f.R_init) for f in frames], nominal)
    assert res.sigma["f"] < unweighted.sigma["f"]


def test_separate_fx_fy_and_fixed_principal_point(catalog, sigma):
    nominal = paper_cameras()[0]
    actual = Camera.pinhole(2860.0, 1024, 1024, 520.0, 500.0, fy_px=2866.0)
    sim = simulate_matches(catalog, nominal, actual, 8, sigma, np.random.default_rng(8))
    res = calibrate_camera(sim.frames, nominal, fit_fxfy_separately=True)
    assert res.param_names == ("fx", "fy", "cx", "cy")
    assert np.all(np.abs(_z(res, actual)) < 3)
    fixed = calibrate_camera(sim.frames, nominal, fit_principal_point=False)
    assert fixed.param_names == ("f",)
    assert (fixed.camera.cx_px, fixed.camera.cy_px) == nominal.center_px


def test_sparse_and_dense_paths_agree(catalog, cams, sigma):
    nominal, actual = cams
    sim = simulate_matches(catalog, nominal, actual, 4, sigma, np.random.default_rng(9), n_wrong=1)
    a = calibrate_camera(sim.frames, nominal, sparse=False)
    b = calibrate_camera(sim.frames, nominal, sparse=True)
    np.testing.assert_allclose(a.camera.intrinsics, b.camera.intrinsics, rtol=0, atol=1e-6)
    np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-6)


# ---- the Cramér–Rao bound ------------------------------------------------------------
def test_cramer_rao_scales_with_noise_and_frames(catalog, cams):
    nominal, actual = cams
    sim = simulate_matches(catalog, nominal, actual, 3, 0.1, np.random.default_rng(4))
    r = [f.r_icrs for f in sim.frames]
    a = cramer_rao_bound(actual, sim.R_true, r, 0.1)
    b = cramer_rao_bound(actual, sim.R_true, r, 0.3)
    c = cramer_rao_bound(actual, np.concatenate([sim.R_true, sim.R_true]), r + r, 0.1)
    for n in a["names"]:
        assert b["sigma"][n] == pytest.approx(3 * a["sigma"][n], rel=1e-9)
        assert c["sigma"][n] == pytest.approx(a["sigma"][n] / np.sqrt(2), rel=1e-9)
    with pytest.raises(ValueError, match="sigma_px"):
        cramer_rao_bound(actual, sim.R_true, r, 0.0)


def test_sigma_conventions(cams):
    nominal = cams[0]
    assert sigma_px_per_axis(10, nominal, eq2=False) == pytest.approx(10 / 73.5638, rel=1e-4)
    assert sigma_px_per_axis(10, nominal) == pytest.approx(10 / 73.5638 / np.sqrt(2), rel=1e-4)


# ---- report, history, writing --------------------------------------------------------
def test_report_history_and_camera_file(catalog, cams, sigma, tmp_path):
    nominal, actual = cams
    sim = simulate_matches(catalog, nominal, actual, 3, sigma, np.random.default_rng(6), n_wrong=2)
    seen = []
    res = calibrate_camera(sim.frames, nominal, callback=seen.append)
    assert seen and seen == res.history and res.history[-1]["stage"] == "final"
    # the history converges towards the final camera
    assert res.history[-1]["fx_px"] == pytest.approx(res.camera.fx_px, abs=1e-3)
    assert abs(res.history[0]["fx_px"] - actual.fx_px) > abs(res.history[-1]["fx_px"] - actual.fx_px)
    d = json.loads(json.dumps(res.to_dict()))
    assert d["parameters"]["f_px"]["value"] == pytest.approx(res.camera.focal_length_px)
    assert d["parameters"]["cx_px"]["sigma"] == pytest.approx(res.sigma["cx"])
    assert d["frames_used"] == 3 and d["frames_rejected"] == 0
    assert d["stars_rejected"] == 6 and d["stars_used"] == sum(len(f) for f in sim.frames) - 6
    assert d["rms_after_px"] < d["rms_before_px"]
    path = tmp_path / "cal.cameramodel"
    res.write_camera(path, note="test")
    # mrcal writes ~10 significant digits: far below the 1σ of any fitted value
    np.testing.assert_allclose(Camera.read(path).intrinsics, res.camera.intrinsics, rtol=0, atol=1e-6)


# ---- bad input ---------------------------------------------------------------------
def test_no_frames(cams):
    with pytest.raises(CalibrationError, match="no frames"):
        calibrate_camera([], cams[0])


def test_too_few_stars(catalog, cams, sigma):
    nominal, actual = cams
    f = simulate_matches(catalog, nominal, actual, 1, sigma, np.random.default_rng(2)).frames[0]
    with pytest.raises(CalibrationError, match="only 3 matched stars"):
        calibrate_camera([FrameMatches("tiny", f.px[:3], f.r_icrs[:3], f.R_init)], nominal)
    # 4 stars: enough to solve, too few to trust: flagged, and no camera file is written
    res = calibrate_camera([FrameMatches("small", f.px[:4], f.r_icrs[:4], f.R_init)], nominal)
    assert not res.determined and "degrees of freedom" in res.reasons[0]
    with pytest.raises(CalibrationError, match="not determined"):
        res.write_camera("/nonexistent-dir/never.cameramodel")
    # fewer residuals than unknowns
    with pytest.raises(CalibrationError, match="too few stars"):
        calibrate_camera(
            [FrameMatches("f4", f.px[:4], f.r_icrs[:4], f.R_init)], nominal, model="opencv5", fit_fxfy_separately=True
        )


def test_degenerate_geometry_not_determined(cams, tmp_path):
    """Stars bunched at the centre: the OA offset is indistinguishable from a rotation."""
    nominal = cams[0]
    rng = np.random.default_rng(12)
    px = nominal.center_px + rng.uniform(-40, 40, (12, 2))
    R = rotation_from_axis_angle([1.0, 2.0, 3.0], 0.7)
    r_icrs = nominal.unproject(px + rng.normal(0, 0.1, px.shape)) @ R
    res = calibrate_camera([FrameMatches("bunched", px, r_icrs, R)], nominal)
    assert not res.determined and any("sigma_c" in s or "sigma_f" in s for s in res.reasons)
    path = tmp_path / "never.cameramodel"
    with pytest.raises(CalibrationError):
        res.write_camera(path)
    assert not path.exists()


def test_all_outliers_is_a_clear_error(catalog, cams, sigma):
    nominal, actual = cams
    sim = simulate_matches(catalog, nominal, actual, 3, sigma, np.random.default_rng(13))
    rng = np.random.default_rng(14)
    bad = []
    for f in sim.frames:
        r = f.r_icrs[rng.permutation(len(f))]
        bad.append(FrameMatches(f.name, f.px, r, solve_wahba_svd(nominal.unproject(f.px), r)))
    with pytest.raises(CalibrationError, match="every frame was rejected"):
        calibrate_camera(bad, nominal)
    # one misidentified frame among good ones is rejected with a reason, the rest used
    res = calibrate_camera(list(sim.frames) + bad[:1], nominal)
    assert [f.used for f in res.frames] == [True, True, True, False]
    assert "stars fit the camera" in res.frames[3].reason
    assert np.all(np.abs(_z(res, actual)) < 3)


def test_invalid_frames_reported_and_skipped(catalog, cams, sigma):
    nominal, actual = cams
    sim = simulate_matches(catalog, nominal, actual, 3, sigma, np.random.default_rng(15))
    f = sim.frames[0]
    nan_px = f.px.copy()
    nan_px[0, 0] = np.nan
    frames = list(sim.frames) + [
        FrameMatches("nan", nan_px, f.r_icrs, f.R_init),
        FrameMatches("shape", f.px[:, :1], f.r_icrs, f.R_init),
        FrameMatches("notrot", f.px, f.r_icrs, 2 * f.R_init),
        FrameMatches("nonunit", f.px, 2 * f.r_icrs, f.R_init),
        FrameMatches("empty", np.zeros((0, 2)), np.zeros((0, 3)), f.R_init),
        FrameMatches("noatt", f.px, f.r_icrs, None),
        FrameMatches("text", "abc", f.r_icrs, f.R_init),
    ]
    res = calibrate_camera(frames, nominal)
    assert [r.used for r in res.frames] == [True] * 3 + [False] * 7
    reasons = [r.reason for r in res.frames[3:]]
    assert "finite" in reasons[0] and "(N, 2)" in reasons[1] and "rotation" in reasons[2]
    assert "unit" in reasons[3] and "only 0 matched stars" in reasons[4]
    assert "R_init" in reasons[5] and "numeric" in reasons[6] and "'text'" in reasons[6]
    with pytest.raises(CalibrationError, match="no usable frame"):
        calibrate_camera(frames[3:], nominal)


def test_bad_options(cams):
    f = FrameMatches("x", np.zeros((5, 2)), np.tile([0, 0, 1.0], (5, 1)), np.eye(3))
    with pytest.raises(ValueError, match="model"):
        calibrate_camera([f], cams[0], model="fisheye")
    with pytest.raises(ValueError, match="loss"):
        calibrate_camera([f], cams[0], loss="l0")
    dist_cam = Camera.pinhole(2800, 1024, 1024, distortion=[0.1, 0, 0, 0])
    with pytest.raises(ValueError, match="drop"):
        calibrate_camera([f], dist_cam, model="pinhole")
