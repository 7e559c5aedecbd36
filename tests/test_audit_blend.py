"""The audit's blend test (a centroid pulled off its star by an uncatalogued source) and the truth rule of blends.

Regression of docs/camera-twin.md's feb16 twin (3 wrong ids in 20 image-level runs): false stars a few
pixels from catalogue stars, matched inside the tolerance of a σ stated for worse stars than the frame's,
and a close double scored against its fainter component.
"""

import numpy as np
import pytest

import startrack.identify.audit as audit
from startrack.app.truth import score_against_truth, true_hip_of_centroids
from startrack.attitude import R_from_radec_roll
from startrack.camera import Camera, stars_in_view
from startrack.geometry import ARCSEC_PER_RAD
from startrack.identify.audit import BLEND_MIN_OFFSET_PX, blend_outliers, studentized_f

CAM = Camera.pinhole(2803.9, 1024, 1024)  # 73.6"/px
SIGMA_ARCSEC = 100.0  # stated σ: the range searches match within 3σ = 4 px, the stars scatter by 0.1 px
BLEND_OFFSET_PX = 2.5


def _blend_frame(catalog, seed):
    """Centroids of a frame (brightest first) and its truth record: stars to Hp 6 scattered by 0.1 px, eight
    false stars, and one star's centroid pulled ``BLEND_OFFSET_PX`` off by a false star as bright (a blend)."""
    rng = np.random.default_rng(seed)
    R = R_from_radec_roll(rng.uniform(0, 360), rng.uniform(-50, 50), rng.uniform(0, 360))
    rows, _, px = stars_in_view(catalog, R, CAM, margin_px=5.0)
    flux = 1e4 * 10.0 ** (-0.4 * catalog.mag[rows])
    truth = {
        "stars": [
            {"hip": int(h), "x": float(p[0]), "y": float(p[1]), "mag": float(m), "flux_e": float(f)}
            for h, p, m, f in zip(catalog.hip[rows], px, catalog.mag[rows], flux)
        ]
    }
    xy = px + rng.normal(0.0, 0.1, px.shape)
    f = flux.copy()
    # the blend: a star of middling brightness, its centroid moved halfway to a false star as bright
    order = np.argsort(-flux)
    victim = order[len(order) // 3]
    ang = rng.uniform(0, 2 * np.pi)
    xy[victim] += BLEND_OFFSET_PX * np.array([np.cos(ang), np.sin(ang)])
    f[victim] *= 2.0
    spikes = rng.uniform(0, 1023, (8, 2))
    x = np.concatenate([xy[:, 0], spikes[:, 0]])
    y = np.concatenate([xy[:, 1], spikes[:, 1]])
    fl = np.concatenate([f, np.full(8, float(np.median(flux)))])
    return x, y, fl, truth, px[victim]


@pytest.fixture(scope="module")
def solver():
    from startrack.app.solver import Solver, SolverConfig

    return Solver(CAM, SolverConfig(sigma_arcsec=SIGMA_ARCSEC, mag_limit=6.0, extend=False, time_budget_ms=None))


@pytest.mark.parametrize("seed", [11, 15, 19])
def test_no_centroid_a_false_star_pulled_off_its_star_is_identified(solver, seed):
    x, y, flux, truth, star_px = _blend_frame(solver.match_catalog, seed)
    res = solver.identify_centroids(x, y, flux)
    assert res.ok, res.identification.reason
    sc = score_against_truth(res.x_px, res.y_px, res.identification.hip, truth)
    assert sc["correct"] >= 8
    assert sc["wrong"] == 0, sc  # the blend (2.5 px from its star, inside the 4 px tolerance) is not named
    blend = np.argmin(np.hypot(res.x_px - star_px[0], res.y_px - star_px[1]))  # its star moved off
    assert res.identification.hip[blend] == -1


def test_studentized_residuals_are_leave_one_out_fits():
    """Each star's residual is its distance from the similarity fitted to the others (brute force)."""
    rng = np.random.default_rng(3)
    p = rng.uniform(0, 1000, (12, 2))
    q = p * 1.002 + [3.0, -1.0] + rng.normal(0, 0.2, p.shape)
    _, _, e = studentized_f(q, p, rng.uniform(1, 10, 12))
    for i in range(12):
        k = np.arange(12) != i
        A = np.column_stack([p[k] @ [1, 1j], np.ones(11)])
        coef = np.linalg.lstsq(A, q[k] @ [1, 1j], rcond=None)[0]
        assert e[i] == pytest.approx(abs(coef[0] * (p[i] @ [1, 1j]) + coef[1] - q[i] @ [1, 1j]), rel=1e-9)


def test_blend_outliers_flag_only_the_displaced_centroid():
    rng = np.random.default_rng(5)
    n = 20
    p = rng.uniform(0, 1000, (n, 2))
    flux = np.sort(rng.uniform(100, 5000, n))[::-1]
    sigma = 0.05 * np.sqrt(5000 / flux)  # fainter stars scatter more
    q = p + rng.normal(0, 1, p.shape) * sigma[:, None]
    assert not blend_outliers(q, p, flux).any()
    q[7] += [1.8, -1.2]  # 2.2 px off: a blend
    out = blend_outliers(q, p, flux)
    assert out[7] and out.sum() == 1
    # a sub-pixel offset is never withdrawn for its residual, however sharp the frame
    q[7] = p[7] + [0.6 * BLEND_MIN_OFFSET_PX, 0.0]
    assert not blend_outliers(q, p, flux).any()
    # too few stars to know their scatter
    assert not blend_outliers(q[:6], p[:6], flux[:6]).any()


def test_truth_names_a_close_double_by_its_brighter_star():
    """A centroid of two stars 0.4 px apart that noise put nearer the fainter one is the brighter one's light."""
    stars = np.array([[100.0, 100.0], [100.43, 100.0], [300.0, 300.0]])
    hip, flux = np.array([1, 2, 3]), np.array([100.0, 7.0, 50.0])
    q = np.array([[100.35, 100.0], [300.2, 300.1], [600.0, 600.0]])
    assert list(true_hip_of_centroids(q, stars, hip, flux)) == [1, 3, -1]
    truth = {"stars": [{"hip": int(h), "x": s[0], "y": s[1], "flux_e": f} for h, s, f in zip(hip, stars, flux)]}
    assert score_against_truth(q[:, 0], q[:, 1], [1, 3, -1], truth)["wrong"] == 0
    assert score_against_truth(q[:, 0], q[:, 1], [2, 3, -1], truth)["wrong"] == 1  # the faint component: wrong
    # a bright star with a centroid of its own belongs to that centroid, not to a neighbour 1.4 px away
    q2 = np.array([[100.0, 100.0], [101.4, 100.0]])
    s2 = np.array([[100.0, 100.0], [101.4, 100.0]])
    assert list(true_hip_of_centroids(q2, s2, [1, 2], [1.0, 100.0])) == [1, 2]


# ---- the audit's compiled pass (pinhole camera, sky grid): what its calls one by one give, bit for bit
@pytest.fixture(scope="module")
def extending_solver():
    from startrack.app.solver import Solver, SolverConfig

    return Solver(CAM, SolverConfig(sigma_arcsec=SIGMA_ARCSEC, mag_limit=6.0, time_budget_ms=None))


def test_the_pass_measures_what_the_calls_do(extending_solver):
    """Unit vectors, predictions and competitors against Camera.unproject/project, nearest_stars by the scan
    (no grid) and competitors_numpy, the numpy reference."""
    solver = extending_solver
    cat, deep = solver.match_catalog, solver.deep_catalog
    for seed in (11, 15, 19):
        x, y, flux, _, _ = _blend_frame(cat, seed)
        ident = solver.identify_centroids(x, y, flux).identification
        sel = np.flatnonzero(ident.hip >= 0)
        q = np.column_stack([x[sel], y[sel]])
        R = np.asarray(ident.R_cam_icrs)
        rows = cat.rows_of(ident.hip[sel])
        assigned, m_assigned = cat.vectors_icrs[rows], cat.mag[rows]
        sigma_rad = float(ident.info["sigma_arcsec"]) / ARCSEC_PER_RAD
        f = np.ascontiguousarray(flux[sel])
        v_obs, pred, closer, loo = audit._audit_pass(
            q, CAM, R, assigned, ident.hip[sel], m_assigned, f, sigma_rad, 1.0, deep, solver.deep_grid
        )
        np.testing.assert_array_equal(v_obs, CAM.unproject(q))
        np.testing.assert_array_equal(pred, CAM.project(assigned @ R.T))
        w = v_obs @ R
        d, j = audit.nearest_stars(w, deep.vectors_icrs, k=3)  # the scan, without the grid
        ref = audit.competitors_numpy(w, assigned, ident.hip[sel], deep, m_assigned, f, sigma_rad, 1.0, d, j)
        np.testing.assert_array_equal(closer, ref)
        assert loo == pytest.approx(np.max(audit.loo_residuals_px(q, pred)), rel=1e-12)


@pytest.mark.parametrize("seed", [11, 15, 19, 23])
def test_answers_with_and_without_the_pass_are_the_same(extending_solver, monkeypatch, seed):
    """Whole identifications (extension, audit with its blend test, fits, false-match test) equal to the bit."""
    solver = extending_solver
    x, y, flux, _, _ = _blend_frame(solver.match_catalog, seed)
    fast = solver.identify_centroids(x, y, flux).identification
    monkeypatch.setattr(audit, "_audit_pass", lambda *a, **k: None)
    slow = solver.identify_centroids(x, y, flux).identification
    np.testing.assert_array_equal(fast.hip, slow.hip)
    np.testing.assert_array_equal(fast.R_cam_icrs, slow.R_cam_icrs)
    assert fast.info.get("audit_withdrawn") == slow.info.get("audit_withdrawn")
    assert fast.info.get("audit_residual_outliers") == slow.info.get("audit_residual_outliers")
    assert fast.acceptance.log10_false_match_probability == slow.acceptance.log10_false_match_probability


def test_other_cameras_and_no_grid_take_the_calls(extending_solver):
    solver = extending_solver
    q, R = np.array([[500.0, 500.0]] * 3), np.eye(3)
    args = (np.zeros((3, 3)), np.arange(3), np.zeros(3), None, 1e-4, 1.0, solver.deep_catalog)
    assert audit._audit_pass(q, CAM, R, *args, None) is None
    opencv = Camera("LENSMODEL_OPENCV4", np.array([2803.9, 2803.9, 511.5, 511.5, 0.0, 0.0, 0.0, 0.0]), 1024, 1024)
    assert audit._audit_pass(q, opencv, R, *args, solver.deep_grid) is None
