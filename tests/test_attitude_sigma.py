"""The attitude σ of every answer is honest: seeded vector-level frames through the Solver (issue 14).

The stated σ is marginal over f and the principal point as uncertain as the configuration
says (``focal_uncertainty``, ``oa_uncertainty_px``), also when the final fit held them. So:

- a camera whose axis is known (a small stated optical-axis uncertainty, the truth drawn from
  it) gives error / σ of the expected distribution, nominal or with f drifted (f is fitted);
- cameras whose axis moved as the stated prior allows (drawn from it) give it too, whether
  the fit freed the axis or held it (a held axis's bias is covered);
- a fixed small axis offset that one frame cannot detect (the paper's Test 6) is covered.

The statistic is the boresight error's squared Mahalanobis norm ``d² = eᵀ C⁻¹ e`` (e: the small
rotation about the camera x, y axes; C: its 2×2 stated covariance), χ²₂ for an honest σ
(mean 2, 1 % above 9.21).
"""

import numpy as np
import pytest

from startrack.app.solver import Solver, SolverConfig
from startrack.attitude import random_attitudes
from startrack.camera import Camera
from startrack.geometry import ARCSEC_PER_RAD
from startrack.render.vectors import observe_vectors

F_PX, SIZE = 2803.9, 1024
SIGMA_ARCSEC = 10.0
N_FRAMES = 200
CHI2_2_P99 = 9.21


def _boresight_d2(ident, R_true) -> float:
    d = ident.R_cam_icrs @ R_true.T
    w = 0.5 * np.array([d[2, 1] - d[1, 2], d[0, 2] - d[2, 0]]) * ARCSEC_PER_RAD
    C = np.asarray(ident.attitude_covariance_arcsec2, float)[:2, :2]
    return float(w @ np.linalg.solve(C, w))


def _run(oa_uncertainty_px, actual_of, seed, n=N_FRAMES):
    """d² of every identified frame; ``actual_of(rng)`` gives each frame's actual camera."""
    nominal = Camera.pinhole(F_PX, SIZE, SIZE)
    cfg = SolverConfig(
        sigma_arcsec=SIGMA_ARCSEC, mag_limit=5.1, oa_uncertainty_px=oa_uncertainty_px, time_budget_ms=None
    )
    solver = Solver(nominal, cfg)
    rng = np.random.default_rng(seed)
    d2, held = [], []
    for R in random_attitudes(rng, n):
        obs = observe_vectors(solver.catalog, R, nominal, actual_of(rng), SIGMA_ARCSEC, rng)
        ident = solver.identify_vectors(obs.vectors_cam[: cfg.max_stars])
        if ident.ok:
            d2.append(_boresight_d2(ident, R))
            held.append(ident.camera_fit is None or not ident.camera_fit.principal_point_fitted)
    return np.array(d2), np.array(held)


def _assert_chi2_2(d2):
    assert d2.size > 0.9 * N_FRAMES
    assert 1.5 < np.mean(d2) < 2.6, np.mean(d2)
    assert 0.45 < np.median(np.sqrt(d2 / 2)) < 1.05  # err/σ of the boresight: 0.83 for an honest σ
    assert np.mean(d2 > CHI2_2_P99) < 0.04


def _drifted(df, s_px):
    """Actual cameras of f × (1 + df), the axis drawn from N(0, s_px²) px per axis about the centre."""

    def actual(rng):
        cx, cy = (SIZE - 1) / 2 + rng.normal(0, s_px, 2)
        return Camera.pinhole(F_PX * (1 + df), SIZE, SIZE, cx_px=cx, cy_px=cy)

    return actual


@pytest.mark.parametrize("df", [0.0, 0.02], ids=["nominal", "f only"])
def test_known_axis_sigma_follows_chi2(df):
    """The axis stated known to 0.01 px (0.7″, half the attitude's own σ): held, f fitted, σ right."""
    d2, held = _run(0.01, _drifted(df, 0.01), seed=11)
    _assert_chi2_2(d2)
    assert held.mean() > 0.95


def test_axis_drawn_from_the_stated_prior_sigma_follows_chi2():
    """f +2 %, the axis moved by N(0, 4²) px per axis with 4 px stated: freed or held, the σ covers it."""
    d2, held = _run(4.0, _drifted(0.02, 4.0), seed=12)
    _assert_chi2_2(d2)
    assert 0.05 < held.mean() < 0.95  # both branches are exercised


def test_undetectable_fixed_axis_offset_is_covered():
    """Test 6's camera (f +0.5 %, axis (2.56, -2.56) px): mostly held, and the bias within the σ."""
    actual = Camera.pinhole(F_PX * 1.005, SIZE, SIZE, cx_px=(SIZE - 1) / 2 + 2.56, cy_px=(SIZE - 1) / 2 - 2.56)
    d2, held = _run(None, lambda rng: actual, seed=13, n=100)
    assert held.mean() > 0.6
    assert np.mean(d2 > CHI2_2_P99) < 0.03 and np.mean(d2) < 2.6


def test_tracked_answers_carry_the_cameras_uncertainty():
    """Tracked frames use the lost-in-space answer's camera: its error stays in their stated σ.

    Test 6's camera, sequences at 0.5 deg/s: every tracked frame's boresight error is within
    its σ (d² < 13.8, χ²₂ at 0.999), though far beyond the σ given the camera (its relative one).
    """
    from startrack.app.tracker import Tracker
    from startrack.camera import stars_in_view
    from startrack.catalog import load_catalog
    from startrack.geometry import rotation_exp

    actual = Camera.pinhole(F_PX * 1.005, SIZE, SIZE, cx_px=(SIZE - 1) / 2 + 2.56, cy_px=(SIZE - 1) / 2 - 2.56)
    nominal = Camera.pinhole(F_PX, SIZE, SIZE)
    solver = Solver(nominal, SolverConfig(sigma_arcsec=SIGMA_ARCSEC, mag_limit=5.1))
    catalog = load_catalog(6.0, 2025.0)
    rng = np.random.default_rng(21)
    omega = np.radians(0.5) * np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    d2_abs, d2_rel = [], []
    for R0 in random_attitudes(rng, 3):
        tracker = Tracker(solver, dt_s=0.1)
        for k in range(6):
            R = rotation_exp(-omega * 0.1 * k) @ R0
            rows, _, px = stars_in_view(catalog, R, actual)
            q = px + rng.normal(0, 0.1, px.shape)
            res = tracker.feed(q[:, 0], q[:, 1], 10 ** (-0.4 * catalog.mag[rows]))
            if res.ok and res.mode == "track":
                d2_abs.append(_boresight_d2(res.identification, R))
                ident = res.identification
                ident.attitude_covariance_arcsec2 = ident.relative_attitude_covariance_arcsec2
                d2_rel.append(_boresight_d2(ident, R))
    assert len(d2_abs) >= 10
    assert max(d2_abs) < 13.8 and np.median(d2_rel) > 13.8
