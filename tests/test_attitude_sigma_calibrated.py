"""A calibrated camera's stated σ makes the attitude σ honest and no longer the 3 % prior's (issue 14).

The camera model is calibrated from seeded synthetic matches of the paper's camera
(``startrack.calibrate.calibrate_camera``), written with its σ table (``write_camera``) and read
back (``Camera.read`` → ``stated_sigma``); :mod:`startrack.camera_uncertainty` resolves the
solver's ``focal_uncertainty`` and ``oa_uncertainty_px`` from it, passed explicitly to
``SolverConfig`` here (the solver's own defaults may resolve them the same way). Each frame's
true camera is drawn about the calibrated one from those 1σ, so an honest attitude σ gives the
boresight error's ``d² = eᵀ C⁻¹ e`` a χ²₂ distribution over the frames (mean 2, 1 % above 9.21),
and the whole rotation's a χ²₃ one (mean 3). With today's default rules (3 % of f, 3 % of half
the imager for the axis) the same frames' σ is several times larger than their error.

Also: the note's parser against other notes, fx/fy, priors and files without a table.
"""

from dataclasses import replace

import numpy as np
import pytest

from startrack.app.databases import DatabaseStore
from startrack.app.solver import Solver, SolverConfig
from startrack.attitude import random_attitudes
from startrack.calibrate import calibrate_camera
from startrack.calibrate.synthetic import paper_cameras, sigma_px_per_axis, simulate_matches
from startrack.camera import Camera
from startrack.camera_uncertainty import (
    DEFAULT_FOCAL_UNCERTAINTY,
    DRIFT_FRACTION,
    StatedSigma,
    default_focal_uncertainty,
    default_oa_uncertainty_px,
    parse_stated_sigma,
    read_stated_sigma,
    rule_oa_uncertainty_px,
)
from startrack.catalog import load_catalog
from startrack.geometry import ARCSEC_PER_RAD
from startrack.render.vectors import observe_vectors

SIGMA_ARCSEC = 10.0
N_FRAMES = 200
CHI2_2_P99 = 9.21
_STORE = DatabaseStore()


def _calibrated_camera(tmp_path, n_frames: int, fxfy: bool) -> Camera:
    """The paper's camera calibrated from ``n_frames`` seeded frames, through its model file."""
    nominal, actual = paper_cameras(0.0, (0.0, 0.0))
    catalog = load_catalog(5.1, 2025.0)
    sim = simulate_matches(
        catalog, nominal, actual, n_frames, sigma_px_per_axis(SIGMA_ARCSEC, nominal), np.random.default_rng(1)
    )
    res = calibrate_camera(sim.frames, nominal, model="pinhole", fit_fxfy_separately=fxfy)
    path = tmp_path / "calibrated.cameramodel"
    res.write_camera(path, note="user note: f = 1 +- 2 (not the table)")
    cam = Camera.read(path)
    for name in res.param_names:  # the note's σ round trip (written to 3 digits)
        assert getattr(cam.stated_sigma, f"{name}_px") == pytest.approx(res.sigma[name], rel=5e-3)
    return cam


def _run(camera: Camera, cfg: SolverConfig, truth_sigma: tuple, seed: int):
    """Per identified frame: boresight d², rotation d³, error and stated σ (″), given camera σ (″)."""
    focal_fraction, axis_px = truth_sigma
    solver = Solver(camera, cfg, databases=_STORE)
    rng = np.random.default_rng(seed)
    rows = []
    for R in random_attitudes(rng, N_FRAMES):
        f = camera.focal_length_px * (1 + rng.normal(0, focal_fraction))
        cx, cy = np.array([camera.cx_px, camera.cy_px]) + rng.normal(0, axis_px, 2)
        obs = observe_vectors(solver.catalog, R, camera, camera.with_pinhole_terms(f, cx, cy), SIGMA_ARCSEC, rng)
        ident = solver.identify_vectors(obs.vectors_cam[: cfg.max_stars])
        if not ident.ok:
            continue
        d = ident.R_cam_icrs @ R.T
        w = 0.5 * np.array([d[2, 1] - d[1, 2], d[0, 2] - d[2, 0], d[1, 0] - d[0, 1]]) * ARCSEC_PER_RAD
        C = np.asarray(ident.attitude_covariance_arcsec2, float)
        C_rel = np.asarray(ident.relative_attitude_covariance_arcsec2, float)
        rows.append(
            (
                w[:2] @ np.linalg.solve(C[:2, :2], w[:2]),
                w @ np.linalg.solve(C, w),
                np.hypot(w[0], w[1]),
                np.sqrt(np.trace(C[:2, :2]) / 2),
                np.sqrt(np.trace(C_rel[:2, :2]) / 2),
            )
        )
    return np.array(rows)


@pytest.mark.parametrize(("n_frames", "fxfy"), [(20, False), (8, True)], ids=["20 frames, f", "8 frames, fx fy"])
def test_calibrated_sigma_follows_chi2_and_is_not_the_priors(tmp_path, n_frames, fxfy):
    cam = _calibrated_camera(tmp_path, n_frames, fxfy)
    foc, oa = default_focal_uncertainty(cam), default_oa_uncertainty_px(cam)
    stated = cam.stated_sigma
    assert oa == pytest.approx(stated.axis_px)  # these calibrations know the axis worse than the drift floor
    assert oa > DRIFT_FRACTION * cam.focal_length_px and foc == pytest.approx(DRIFT_FRACTION)  # f: the floor

    # Pyramid alone: the σ is the final fit's, and the triangle database of each calibrated camera costs ~1 min
    base = dict(method="pyramid", sigma_arcsec=SIGMA_ARCSEC, mag_limit=5.1, time_budget_ms=None)
    cal = _run(cam, SolverConfig(oa_uncertainty_px=oa, focal_uncertainty=foc, **base), (foc, oa), seed=31)
    d2, d3, err, sig, sig_rel = cal.T
    assert d2.size > 0.9 * N_FRAMES
    assert 1.6 < np.mean(d2) < 2.5, np.mean(d2)
    assert 0.65 < np.median(np.sqrt(d2 / 2)) < 1.0  # err/σ of the boresight: 0.83 for an honest σ
    assert np.mean(d2 > CHI2_2_P99) < 0.03
    assert 2.4 < np.mean(d3) < 3.6, np.mean(d3)

    # the same frames with the 3 % rules (today's defaults, stated explicitly): σ is the prior's
    rules = dict(oa_uncertainty_px=rule_oa_uncertainty_px(cam), focal_uncertainty=DEFAULT_FOCAL_UNCERTAINTY)
    old = _run(cam, SolverConfig(**rules, **base), (foc, oa), seed=31)
    assert np.median(sig) < 0.3 * np.median(old[:, 3])
    assert np.median(np.sqrt(old[:, 0] / 2)) < 0.3
    # and the calibrated σ is what the calibration's axis σ makes of the given-camera σ
    pixel_arcsec = cam.pixel_scale_arcsec()
    expected = np.hypot(sig_rel, oa * pixel_arcsec)
    assert 0.6 < np.median(sig / expected) < 1.4

    # the solver's defaults: the searches keep the 3 % rules, σ takes the model's stated σ by itself
    solver = Solver(cam, SolverConfig(**base), databases=_STORE)
    assert solver.marginal_over == {
        "focal_uncertainty": pytest.approx(foc),
        "oa_uncertainty_px": pytest.approx(oa),
        "focal_source": "camera model",
        "oa_source": "camera model",
    }
    assert solver.search_oa_uncertainty_px == pytest.approx(rule_oa_uncertainty_px(cam))
    assert solver.search_focal_uncertainty == DEFAULT_FOCAL_UNCERTAINTY
    wired = _run(cam, SolverConfig(**base), (foc, oa), seed=31)
    assert 1.6 < np.mean(wired[:, 0]) < 2.5, np.mean(wired[:, 0])
    assert np.median(wired[:, 3]) < 0.3 * np.median(old[:, 3])
    assert (
        Solver(cam.with_intrinsics(cam.intrinsics), SolverConfig(**base), databases=_STORE).marginal_over["oa_source"]
        == "3 % rule"
    )


NOTE = """\
# startrack calibrate from 8 frames of somewhere
# f = 3 +- 4 is a user's line, not the table
# startrack calibration, 1-sigma of the fitted terms (px for f, fx, fy, cx, cy):
#   fx = 5118.74918 +- 0.106
#   fy = 5117.31228 +- 0.138
#   cx = 521.623384 +- 1.56  (prior 511.5 +- 15.4)
#   cy = 397.065753 +- 2.05e+00
#   k1 = -0.02 +- 0.003
#   warning: the principal point is weakly determined
#   f = 1 +- 1
"""


def test_parse_the_sigma_table_of_a_note():
    s = parse_stated_sigma(NOTE)
    assert (s.f_px, s.fx_px, s.fy_px, s.cx_px, s.cy_px) == (None, 0.106, 0.138, 1.56, 2.05)
    assert s.prior == ("cx",)
    assert s.axis_px == 2.05
    assert s.focal_fraction_of(5118.7, 5117.3) == pytest.approx(0.138 / 5117.3)
    assert parse_stated_sigma("# a note without a table\n# f = 3 +- 4\n") is None
    assert parse_stated_sigma(NOTE.replace("+- 0.106", "+- nan")).fx_px is None


def test_files_with_and_without_a_table(tmp_path):
    nominal = Camera.pinhole(2803.9, 1024, 1024)
    plain = tmp_path / "nominal.cameramodel"
    nominal.write(plain, note="a datasheet camera")
    cam = Camera.read(plain)
    assert cam.stated_sigma is None and read_stated_sigma(plain) is None
    assert default_focal_uncertainty(cam) == 0.03 and default_oa_uncertainty_px(cam) == pytest.approx(15.36)

    noted = tmp_path / "noted.cameramodel"
    nominal.write(noted, note=NOTE.replace("# ", ""))
    cam = Camera.read(noted)
    assert cam.stated_sigma.cx_px == 1.56
    assert default_oa_uncertainty_px(cam) == 2.05
    assert default_focal_uncertainty(cam) == DRIFT_FRACTION  # 0.138 / 2803.9 is below the floor
    assert default_focal_uncertainty(cam, StatedSigma(fx_px=1.0, fy_px=0.5)) == pytest.approx(1 / 2803.9)
    # the floors for drift after calibration, and an explicit σ beats the camera's own
    tight = StatedSigma(f_px=0.001, cx_px=0.01, cy_px=0.02)
    assert default_focal_uncertainty(cam, tight) == DRIFT_FRACTION
    assert default_oa_uncertainty_px(cam, tight) == pytest.approx(DRIFT_FRACTION * 2803.9)
    # equality ignores the stated σ; other intrinsics drop it
    assert replace(cam, stated_sigma=None) == cam
    assert cam.with_pinhole_terms(2800.0).stated_sigma is None
    assert cam.to_dict() == nominal.to_dict()


def _frame_fit_d2(camera, truth_of, n_frames: int, seed: int, stated=None):
    """The final fit as the wiring proposes it, on seeded vector-level frames of the true stars.

    The model is chosen with today's wide priors (3 % of f, 3 % of half the imager: a drift after
    calibration stays detectable); with ``stated`` = (focal fraction, axis px) a held answer is
    then marginalised over them (:func:`startrack.app.stated_camera.marginal_over_stated`).
    Returns per frame: boresight d², error (″), the axis freed.
    """
    from startrack.app.stated_camera import marginal_over_stated
    from startrack.calibrate.frame_fit import select_frame_model

    catalog = load_catalog(5.1, 2025.0)
    rng = np.random.default_rng(seed)
    sig = SIGMA_ARCSEC / camera.pixel_scale_arcsec() / np.sqrt(2)
    wide = dict(prior_pp_px=0.03 * 512, prior_f_px=0.03 * camera.focal_length_px, sigma_px=sig, rescale="up")
    rows = []
    for R in random_attitudes(rng, n_frames):
        obs = observe_vectors(catalog, R, camera, truth_of(rng), SIGMA_ARCSEC, rng)
        keep = obs.hip[:30] >= 0
        if keep.sum() < 5:
            continue
        q = camera.project(obs.vectors_cam[:30][keep])
        r = catalog.vectors_of(obs.hip[:30][keep])
        fit = select_frame_model(q, r, R, camera, **wide)
        if stated is not None:
            fit = marginal_over_stated(
                fit, q, r, camera, sigma_px=sig, focal_uncertainty=stated[0], oa_uncertainty_px=stated[1]
            )
        d = fit.R_cam_icrs @ R.T
        w = 0.5 * np.array([d[2, 1] - d[1, 2], d[0, 2] - d[2, 0]]) * ARCSEC_PER_RAD
        C = fit.attitude_covariance_rad2[:2, :2] * ARCSEC_PER_RAD**2
        rows.append((w @ np.linalg.solve(C, w), np.hypot(*w), "cx" in fit.names))
    return np.array(rows)


def test_wired_final_fit_keeps_drift_detectable_and_sigma_calibrated(tmp_path):
    """The proposed wiring: model chosen with wide priors, held answers marginal over the stated σ.

    Truths drawn from the calibrated σ: d² is χ²₂ and σ is the calibration's (not the 3 % prior's).
    A camera that drifted after calibration by Test 7's amounts (f +2 %, axis (10.24, -10.24) px):
    the wide choice frees the axis as today (the tight prior would hold it: error = whole offset).
    """
    cam = _calibrated_camera(tmp_path, 20, False)
    foc, oa = default_focal_uncertainty(cam), default_oa_uncertainty_px(cam)

    def drawn(rng):
        f = cam.focal_length_px * (1 + rng.normal(0, foc))
        cx, cy = np.array([cam.cx_px, cam.cy_px]) + rng.normal(0, oa, 2)
        return cam.with_pinhole_terms(f, cx, cy)

    a = _frame_fit_d2(cam, drawn, N_FRAMES, seed=41, stated=(foc, oa))
    d2, err, freed = a.T
    assert d2.size > 0.9 * N_FRAMES and freed.mean() < 0.05
    assert 1.6 < np.mean(d2) < 2.5 and np.mean(d2 > CHI2_2_P99) < 0.03, np.mean(d2)
    assert 0.65 < np.median(np.sqrt(d2 / 2)) < 1.0
    old = _frame_fit_d2(cam, drawn, N_FRAMES, seed=41)  # today: marginal over the 3 % rules
    assert np.median(np.sqrt(old[:, 0] / 2)) < 0.3

    drifted = cam.with_pinhole_terms(cam.focal_length_px * 1.02, cam.cx_px + 10.24, cam.cy_px - 10.24)
    b = _frame_fit_d2(cam, lambda rng: drifted, 100, seed=42, stated=(foc, oa))
    assert b[:, 2].mean() > 0.7  # the axis is freed where the stars show the drift
    assert np.median(b[:, 1]) < 0.4 * 10.24 * np.sqrt(2) * cam.pixel_scale_arcsec()
