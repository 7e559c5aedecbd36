"""startrack.calibrate.consistency: are the frames consistent with one camera?

Truth: synthetic matches (startrack.calibrate.synthetic) from one actual camera or from two
whose focal lengths differ; hand-made per-frame estimates drawn from known Gaussians, checked
against a brute-force χ² written out here.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2 as chi2_dist

from startrack.calibrate import calibrate_camera
from startrack.calibrate.consistency import (
    PARAMS,
    FrameEstimate,
    check_consistency,
    fit_frames_alone,
    frames_consistency,
)
from startrack.calibrate.synthetic import paper_cameras, simulate_matches
from startrack.catalog import load_catalog

SIGMA_PX = 0.05


@pytest.fixture(scope="module")
def catalog():
    return load_catalog(6.0)


def _frames(catalog, focal_error, n, seed, prefix):
    nominal, actual = paper_cameras(focal_error, (8.0, -5.0))
    sim = simulate_matches(catalog, nominal, actual, n, SIGMA_PX, np.random.default_rng(seed), max_stars=40)
    for k, fm in enumerate(sim.frames):
        fm.name = f"{prefix}{k}"
    return nominal, actual, sim.frames


def test_one_camera_is_consistent_and_each_frame_recovers_it(catalog):
    nominal, actual, frames = _frames(catalog, 0.02, 5, 1, "a")
    cal = calibrate_camera(frames, nominal)
    res = frames_consistency(frames, cal.camera, cal.sigma_residual)
    assert res.verdict == "consistent" and res.disagreeing == [] and res.consistent
    assert res.p_value > 1e-3 and 0.7 < res.residual_ratio < 1.3
    for e in res.frames:
        assert e.tested and e.params == PARAMS
        assert abs(e.value[0] - actual.focal_length_px) < 4 * e.sigma[0]
        assert 0.7 < e.sigma_residual_px / SIGMA_PX < 1.3


def test_two_cameras_are_inconsistent_and_the_minority_is_named(catalog):
    nominal, _, a = _frames(catalog, 0.02, 4, 1, "a")
    _, actual_b, b = _frames(catalog, 0.0004, 2, 2, "b")
    cal = calibrate_camera(a + b, nominal)
    res = frames_consistency(a + b, cal.camera, cal.sigma_residual)
    assert res.verdict == "inconsistent" and not res.consistent
    assert sorted(res.disagreeing) == ["b0", "b1"]
    assert res.p_value < 1e-9 and res.birge_ratio > 10
    assert abs(res.group_mean[0] - nominal.focal_length_px * 1.02) < 0.2
    assert "disagree beyond their σ" in res.reasons[0]
    # the joint fit set the minority aside as misidentified, so its residuals look fine: the per-frame
    # fits (which test every frame given) still see the second camera
    assert [f.used for f in cal.frames] == [True] * 4 + [False] * 2
    assert res.residual_ratio < 1.5 and len(res.reasons) == 1
    d = res.to_dict()
    assert d["verdict"] == "inconsistent" and d["frames"][4]["f_px"]["value"] == pytest.approx(
        actual_b.focal_length_px, abs=0.5
    )


def test_chi2_is_the_weighted_spread(catalog):
    """Hand-made estimates: χ², dof and p against a brute-force weighted mean (f only for two frames)."""
    rng = np.random.default_rng(4)
    truth = np.array([2860.0, 520.0, 506.0])
    est = []
    for k in range(6):
        A = rng.normal(size=(3, 3))
        C = A @ A.T * 0.05 + np.diag([0.01, 0.3, 0.3])
        value = rng.multivariate_normal(truth, C)
        est.append(FrameEstimate(f"f{k}", True, "", PARAMS if k < 4 else ("f",), value, C, 0.05, 50, 40))
    res = check_consistency(est)
    W = [np.linalg.inv(e.covariance) for e in est[:4]] + [np.diag([1 / e.covariance[0, 0], 0, 0]) for e in est[4:]]
    mean = np.linalg.solve(sum(W), sum(w @ e.value for w, e in zip(W, est)))
    chi2 = sum((e.value - mean) @ w @ (e.value - mean) for w, e in zip(W, est))
    assert res.chi2 == pytest.approx(chi2, rel=1e-9)
    assert res.dof == 4 * 3 + 2 - 3
    assert res.p_value == pytest.approx(chi2_dist.sf(chi2, res.dof))
    assert np.allclose(res.mean, mean)


def test_excess_scatter_is_noted_not_refused():
    """Spread 2× the σ: significant, but within max_birge_ratio: the camera stands, with a note."""
    rng = np.random.default_rng(5)
    C = np.diag([0.04, 1.0, 1.0])
    est = [
        FrameEstimate(
            f"f{k}",
            True,
            "",
            PARAMS,
            np.array([2860.0, 520, 506]) + rng.normal(0, 2.0, 3) * np.sqrt(np.diag(C)),
            C,
            0.05,
            50,
            40,
        )
        for k in range(30)
    ]
    res = check_consistency(est)
    assert res.p_value < 1e-3 and 1.5 < res.birge_ratio < 2.5
    assert res.verdict == "excess scatter" and res.consistent and res.notes and not res.reasons
    assert check_consistency(est, max_birge_ratio=1.2).verdict == "inconsistent"


def test_residual_ratio_alone_refuses():
    C = np.diag([0.04, 1.0, 1.0])
    est = [FrameEstimate(f"f{k}", True, "", PARAMS, np.array([2860.0, 520, 506]), C, 0.05, 50, 40) for k in range(3)]
    assert check_consistency(est, 0.06).verdict == "consistent"
    res = check_consistency(est, 0.5)
    assert res.verdict == "inconsistent" and res.residual_ratio == pytest.approx(10.0)


def test_frames_that_cannot_be_fitted_alone_are_not_tested(catalog):
    nominal, _, frames = _frames(catalog, 0.02, 2, 3, "a")
    few = frames[0]
    few.px, few.r_icrs, few.hip = few.px[:5], few.r_icrs[:5], few.hip[:5]
    est = fit_frames_alone(frames, nominal)
    assert not est[0].tested and "degrees of freedom" in est[0].reason
    assert est[1].tested
    res = check_consistency(est)
    assert res.verdict == "not tested" and "nothing to compare" in res.reasons[0]
    assert res.consistent


@pytest.mark.parametrize(
    "kwargs", [dict(alpha=0.0), dict(alpha=1.5), dict(max_residual_ratio=1.0), dict(max_birge_ratio=0.5)]
)
def test_bad_thresholds(kwargs):
    with pytest.raises(ValueError, match="alpha must be in"):
        check_consistency([], **kwargs)
