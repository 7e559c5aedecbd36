"""The compiled pinhole iterations of the single-frame fit give the numpy loop's answer, step for step."""

import numpy as np
import pytest

import startrack.calibrate.frame_fit as ff
import startrack.calibrate.frame_refit as fr
from startrack.attitude import R_from_radec_roll
from startrack.camera import Camera, stars_in_view
from startrack.catalog import load_catalog

NOM = Camera.pinhole(2803.9, 1024, 1024)
ACTUAL = Camera.pinhole(2803.9 * 1.02, 1024, 1024, cx_px=522.0, cy_px=501.0)


@pytest.fixture(scope="module")
def frames():
    catalog = load_catalog(6.0, 2025.0)
    rng = np.random.default_rng(7)
    out = []
    for _ in range(6):
        R = R_from_radec_roll(rng.uniform(0, 360), rng.uniform(-60, 60), rng.uniform(0, 360))
        rows, _, px = stars_in_view(catalog, R, ACTUAL, margin_px=2.0)
        q = px + rng.normal(0, 0.2, px.shape)
        q[0] += 4.0  # one outlier, so that the Huber weights act
        sig = rng.uniform(0.1, 0.3, rows.size)
        out.append((q, catalog.vectors_icrs[rows], R, sig))
    return out


def _numpy_loop(monkeypatch):
    monkeypatch.setattr(ff, "_fit_frame_compiled", lambda *a, **k: None)
    monkeypatch.setattr(fr, "_fit_camera_compiled", lambda *a, **k: None)


@pytest.mark.parametrize("rescale", ["up", "both", "shrink"])
def test_select_frame_model_matches_the_numpy_loop(frames, monkeypatch, rescale):
    kw = dict(sigma_px=None, prior_pp_px=15.0, prior_f_px=84.0, rescale=rescale)
    fast = [ff.select_frame_model(q, r, R, NOM, **{**kw, "sigma_px": s}) for q, r, R, s in frames]
    _numpy_loop(monkeypatch)
    slow = [ff.select_frame_model(q, r, R, NOM, **{**kw, "sigma_px": s}) for q, r, R, s in frames]
    for a, b in zip(fast, slow):
        assert a.names == b.names
        np.testing.assert_allclose(a.R_cam_icrs, b.R_cam_icrs, rtol=0, atol=1e-13)
        np.testing.assert_allclose(a.camera.intrinsics, b.camera.intrinsics, rtol=1e-13)
        np.testing.assert_allclose(a.weights, b.weights, rtol=1e-9)
        np.testing.assert_allclose(a.attitude_covariance_rad2, b.attitude_covariance_rad2, rtol=1e-8)
        assert a.chi2 == pytest.approx(b.chi2, rel=1e-9)
        # the covariance is symmetric (unit-norm columns keep its pseudo-inverse accurate)
        np.testing.assert_array_equal(a.covariance, a.covariance.T)


@pytest.mark.parametrize("fit_pp", [False, True])
def test_fit_frame_matches_the_numpy_loop(frames, monkeypatch, fit_pp):
    fast = [fr.fit_frame(q, r, R, NOM, fit_principal_point=fit_pp, sigma_px=0.2) for q, r, R, _ in frames]
    _numpy_loop(monkeypatch)
    slow = [fr.fit_frame(q, r, R, NOM, fit_principal_point=fit_pp, sigma_px=0.2) for q, r, R, _ in frames]
    for (cam_a, R_a, rms_a), (cam_b, R_b, rms_b) in zip(fast, slow):
        np.testing.assert_allclose(R_a, R_b, rtol=0, atol=1e-13)
        np.testing.assert_allclose(cam_a.intrinsics, cam_b.intrinsics, rtol=1e-13)
        assert rms_a == pytest.approx(rms_b, rel=1e-9)
    # and the fit finds the drifted camera (truth within a pixel: 0.2 px noise, one outlier)
    cam, _, _ = fast[0]
    assert abs(cam.focal_length_px - ACTUAL.focal_length_px) < 1.0


def test_other_lens_models_take_the_numpy_loop():
    layout = ff.IntrinsicsLayout("LENSMODEL_OPENCV4", False, True, 1.0, fit_distortion=False)
    args = (layout, np.zeros(8), np.zeros(3), np.eye(3), None, None, None, (None, None, True))
    assert ff._fit_frame_compiled(*args, np.ones(6, bool), 3.0, False, 10, "up") is None
    assert fr._fit_camera_compiled(*args, np.ones(6, bool), 8) is None


@pytest.mark.parametrize(
    "change, match",
    [
        ("nan_px", "must be finite"),
        ("nan_r", "must be finite"),
        ("flip", "behind the camera"),
        ("sigma_nan", "sigma_px must be finite and > 0"),
        ("sigma_zero", "sigma_px must be finite and > 0"),
    ],
)
@pytest.mark.parametrize("compiled", [True, False])
def test_fits_refuse_bad_input_on_both_paths(frames, monkeypatch, change, match, compiled):
    q, r, R, sig = (np.array(a, float) for a in frames[0])
    if change == "nan_px":
        q[3, 1] = np.nan
    elif change == "nan_r":
        r[2, 0] = np.inf
    elif change == "flip":  # the camera turned around: every star behind it
        R = np.diag([1.0, -1.0, -1.0]) @ R
    elif change == "sigma_nan":
        sig[1] = np.nan
    else:
        sig[4] = 0.0
    if not compiled:
        _numpy_loop(monkeypatch)
    with pytest.raises(ValueError, match=match):
        ff.fit_frame_model(q, r, R, NOM, sigma_px=sig)
    if change.startswith("sigma"):  # fit_frame takes one σ, checked before
        return
    with pytest.raises(ValueError, match=match):
        fr.fit_frame(q, r, R, NOM, sigma_px=0.2)


def test_fit_frame_model_compiled_is_the_numpy_fit_bit_for_bit(frames, monkeypatch):
    """The compiled fit (checks, normalisation, iterations, scale and RMS in one call) gives the floats the
    numpy arithmetic around the compiled iterations gave: same unit vectors, nearest rotation and sums."""
    from startrack.calibrate.frame_fit_kernels import _fit_pinhole

    fast = [ff.fit_frame_model(q, r, R, NOM, sigma_px=s, rescale="shrink") for q, r, R, s in frames]

    def iterations_only(layout, base, p, R, q, r, sig, prior, keep, huber_k, adaptive, iterations, rescale):
        # the numpy checks and sums around the compiled iterations alone
        q, r, R = ff._normalised(q, r, R)
        m, nk = q.shape[0], int(keep.sum())
        out = (np.empty_like(p), np.empty((3, 3)), np.empty(2 * m), np.empty(m), np.empty((nk, nk)))
        kargs = ff._kernel_args(layout, base, p, R, q, r, sig, prior, keep, huber_k, adaptive)
        status, chi2 = _fit_pinhole(*kargs, int(iterations), 1e-7, 1e-11, *out)
        assert status == 0
        p_out, R_out, res, wts, cov = out
        dof = max(2 * m - nk, 1)
        scale = float(np.sqrt((chi2 + ff.SHRINK_PRIOR_DOF) / (dof + ff.SHRINK_PRIOR_DOF)))
        d = res.reshape(m, 2) * sig[:, None]
        rms = float(np.sqrt(np.add.reduce(d[:, 0] ** 2 + d[:, 1] ** 2) / m))
        return p_out, R_out, res, wts, float(chi2), cov * scale**2, scale, rms, dof

    monkeypatch.setattr(ff, "_fit_frame_compiled", iterations_only)
    slow = [ff.fit_frame_model(q, r, R, NOM, sigma_px=s, rescale="shrink") for q, r, R, s in frames]
    for a, b in zip(fast, slow):
        np.testing.assert_array_equal(a.R_cam_icrs, b.R_cam_icrs)
        np.testing.assert_array_equal(a.covariance, b.covariance)
        assert (a.chi2, a.scale, a.rms_px, a.dof) == (b.chi2, b.scale, b.rms_px, b.dof)


def test_fit_frame_compiled_rms_is_mrcals_residuals(frames, monkeypatch):
    """The compiled fit's RMS (its own projection of the solution) is what mrcal's projection gives at it."""
    for q, r, R, _ in frames:
        cam, R_fit, rms = fr.fit_frame(q, r, R, NOM, sigma_px=0.2)
        r_unit = r / np.linalg.norm(r, axis=1, keepdims=True)
        d = cam.project(r_unit @ R_fit.T) - q
        assert rms == pytest.approx(float(np.sqrt(np.mean(np.sum(d**2, axis=1)))), rel=1e-12)
