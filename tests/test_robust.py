"""The improved chain: per-triangle tolerances, verified NDSIA hypotheses, in-frame camera fit."""
import numpy as np
import pytest

from startrack.attitude import attitude_error_deg, random_attitudes
from startrack.camera import Camera
from startrack.identify.chain import fit_pinhole_in_frame
from startrack.identify.dihedral import dihedral_angles
from startrack.identify.robust import identify_ndsia_robust
from startrack.identify.tolerance import propagated_epsilon
from startrack.app.solver import Solver, SolverConfig
from startrack.render.vectors import observe_vectors

NOM = Camera.from_mm(50.47, 0.018, 1024, 1024)
ARCSEC = np.pi / 180 / 3600


def _actual(df, oa):
    return Camera.pinhole(NOM.focal_length_px * (1 + df), 1024, 1024, 511.5 + oa, 511.5 - oa)


@pytest.fixture(scope="module")
def solver():
    return Solver(NOM, SolverConfig(mag_limit=5.1, sigma_arcsec=10.0))


def test_tolerance_covers_the_perturbation():
    """Dihedral angles of random triangles, perturbed within the stated bounds, stay within ε (≥ 99.7 %)."""
    rng = np.random.default_rng(0)
    q = rng.uniform(0, 1023, (3000, 3, 2))
    b = NOM.unproject(q.reshape(-1, 2)).reshape(-1, 3, 3)
    eps = propagated_epsilon(10.0, 0.02, 10.24 / NOM.focal_length_px)(b, None)
    actual = _actual(0.02 * rng.choice([-1, 1]), 10.24)
    v = actual.unproject(NOM.project(b.reshape(-1, 3)))  # what the drifted camera reports for those pixels
    noise = rng.normal(0, 10 * ARCSEC / np.sqrt(2), (v.shape[0], 2))
    v = v + np.column_stack([noise, np.zeros(len(v))])
    v = (v / np.linalg.norm(v, axis=1, keepdims=True)).reshape(-1, 3, 3)
    a0 = np.sort(dihedral_angles(b[:, 0], b[:, 1], b[:, 2]), axis=1)
    a1 = np.sort(dihedral_angles(v[:, 0], v[:, 1], v[:, 2]), axis=1)
    assert np.mean(np.all(np.abs(a1 - a0) <= eps[:, None], axis=1)) >= 0.997
    # and it is far wider than the paper's 3σ for small triangles
    assert np.median(eps) > 5 * 30 * ARCSEC


def test_tolerance_bad_input():
    with pytest.raises(ValueError, match="sigma"):
        propagated_epsilon(0.0)
    with pytest.raises(ValueError, match=">= 0"):
        propagated_epsilon(10.0, -0.1)


@pytest.mark.parametrize("df, oa", [(0.02, 0.0), (-0.02, 0.0), (0.02, 10.24), (-0.02, -10.24), (0.0, 0.0)])
def test_robust_ndsia_never_wrong_and_identifies_drifted_frames(solver, df, oa):
    rng = np.random.default_rng(7)
    act = _actual(df, oa)
    ok = 0
    Rs = random_attitudes(rng, 25)
    for R in Rs:
        o = observe_vectors(solver.catalog, R, NOM, act, 10.0, rng, n_spikes=int(rng.integers(0, 6)))
        res = identify_ndsia_robust(o.vectors_cam, solver.nd_db, sigma_arcsec=10.0, focal_fraction=0.03,
                                    oa_offset_rad=15.0 / NOM.focal_length_px)
        if res.ok:
            ok += 1
            assert np.all(res.hip[res.hip >= 0] == o.hip[res.hip >= 0])  # precision 100 %
            assert attitude_error_deg(res.R_cam_icrs, R) < 0.5
            assert res.info["focal_scale"] == pytest.approx(1 + df, abs=2e-3)
    assert ok >= 23


def test_auto_chain_recovers_what_pyramid_loses(solver):
    """Test 7 (2 % focal error, (10.24, -10.24) px OA): Pyramid fails, the chain identifies and refits."""
    rng = np.random.default_rng(11)
    act = _actual(0.02, 10.24)
    pyr = auto = 0
    for R in random_attitudes(rng, 12):
        o = observe_vectors(solver.catalog, R, NOM, act, 10.0, rng, n_spikes=int(rng.integers(0, 6)))
        pyr += solver.identify_vectors(o.vectors_cam, method="pyramid").ok
        res = solver.identify_vectors(o.vectors_cam, method="auto")
        if res.ok:
            auto += 1
            assert np.all(res.hip[res.hip >= 0] == o.hip[res.hip >= 0])
            assert res.method.startswith("ndsia-robust")
            fit = res.camera_fit
            assert fit.focal_length_px == pytest.approx(act.focal_length_px, rel=2e-3)
    assert pyr <= 2 and auto >= 11


def test_noise_only_vectors_fail(solver):
    rng = np.random.default_rng(5)
    for _ in range(5):
        q = rng.uniform(0, 1023, (20, 2))
        res = identify_ndsia_robust(NOM.unproject(q), solver.nd_db, sigma_arcsec=10.0)
        assert not res.ok and res.R_cam_icrs is None
    assert not identify_ndsia_robust(NOM.unproject(q[:2]), solver.nd_db).ok


def test_in_frame_fit_recovers_focal_length_and_principal_point():
    rng = np.random.default_rng(2)
    act = _actual(0.02, 10.24)
    from startrack.catalog import load_catalog
    from startrack.camera import stars_in_view
    cat = load_catalog(6.0)
    R = random_attitudes(rng, 1)[0]
    rows, v, px = stars_in_view(cat, R, act)
    px = px + rng.normal(0, 0.1, px.shape)
    cam, R2, rms = fit_pinhole_in_frame(px, cat.vectors_icrs[rows], R, NOM, prior_pp_px=1e3)
    assert rms < 0.3
    assert cam.focal_length_px == pytest.approx(act.focal_length_px, rel=2e-4)
    assert abs(cam.cx_px - act.cx_px) < 3 and abs(cam.cy_px - act.cy_px) < 3
