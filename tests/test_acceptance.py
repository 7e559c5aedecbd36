"""The false-match test: exact tails, a valid p-value, and no identification of fields without a sky."""

from fractions import Fraction
from math import comb, log10

import numpy as np
import pytest

from startrack.app.solver import Solver, SolverConfig
from startrack.attitude import R_from_radec_roll
from startrack.camera import Camera
from startrack.identify.acceptance import false_match_test, free_matches, log10_binomial_sf

PAPER_CAM = Camera.pinhole(2803.9, 1024, 1024)  # module-level for the helpers; the same as the paper_camera fixture


def _exact_log10_sf(k, n, p):
    p = Fraction(p)
    total = sum(comb(n, j) * p**j * (1 - p) ** (n - j) for j in range(max(k, 0), n + 1))
    return log10(total) if total > 0 else -np.inf


@pytest.mark.parametrize(
    "k,n,p", [(1, 10, 0.1), (3, 10, 0.5), (5, 40, 1e-3), (12, 60, 1e-4), (30, 50, 1e-6), (2, 2, 0.3), (40, 200, 0.01)]
)
def test_binomial_tail_matches_exact_sum(k, n, p):
    assert log10_binomial_sf(k, n, p) == pytest.approx(_exact_log10_sf(k, n, p), abs=2e-3)


def test_binomial_tail_edges():
    assert log10_binomial_sf(0, 10, 1e-3) == 0.0
    assert log10_binomial_sf(11, 10, 0.5) <= -299
    assert log10_binomial_sf(3, 10, 1.0) == 0.0
    assert log10_binomial_sf(3, 10, 0.0) <= -299


def _test(resid, **kw):
    args = dict(n_observed=30, n_catalog_in_field=40, field_area_px2=1024.0**2, n_free=4, n_trials=100)
    args.update(kw)
    return false_match_test(resid, **args)


def test_evidence_grows_with_matches_and_shrinks_with_radius_and_trials():
    few = _test(np.full(6, 0.3))
    many = _test(np.full(20, 0.3))
    assert many.log10_false_match_probability < few.log10_false_match_probability
    assert _test(np.full(20, 3.0)).log10_false_match_probability > many.log10_false_match_probability
    more_trials = _test(np.full(20, 0.3), n_trials=10**6)
    assert more_trials.log10_false_match_probability == pytest.approx(many.log10_false_match_probability + 4)
    # only the free stars matched: no evidence at all
    assert _test(np.full(4, 0.01)).false_match_probability == 1.0
    assert not _test(np.full(4, 0.01)).accepted
    assert _test(np.full(3, 0.01), n_free=3).false_match_probability == 1.0


def test_known_value():
    # 10 matches, 4 free: 6 beyond; K' = 36, p = 30 π 0.5² / 1024²; one radius of ten; 100 trials
    r = np.full(10, 0.5)
    p = 30 * np.pi * 0.25 / 1024.0**2
    expected = _exact_log10_sf(6, 36, p) + log10(10) + log10(100)
    assert _test(r).log10_false_match_probability == pytest.approx(expected, abs=1e-3)


def test_single_hypothesis_p_value_is_valid_on_random_fields():
    """Under the null (predictions and centroids unrelated), P(P_single <= α) <= α."""
    rng = np.random.default_rng(11)
    area = 1024.0**2
    radius = 6.0
    pvals = []
    for _ in range(3000):
        cent = rng.uniform(0, 1024, (40, 2))
        pred = rng.uniform(0, 1024, (30, 2))
        d = np.min(np.linalg.norm(pred[:, None] - cent[None], axis=2), axis=1)
        resid = d[d <= radius]
        acc = false_match_test(
            resid, n_observed=40, n_catalog_in_field=30, field_area_px2=area, n_free=0, n_trials=1, min_radius_px=0.0
        )
        pvals.append(acc.false_match_probability)
    pvals = np.array(pvals)
    for alpha in (0.01, 0.05, 0.2):
        assert np.mean(pvals <= alpha) <= alpha * 1.2 + 0.005


def test_free_matches():
    assert free_matches("pyramid") == 3
    assert free_matches("ndsia-robust") == 3
    assert free_matches("ndsia-robust+refit", camera_terms_fitted=1) == 3
    assert free_matches("ndsia-robust+refit", camera_terms_fitted=3) == 4


def test_bad_input():
    with pytest.raises(ValueError, match="finite"):
        _test([np.nan, 1.0])
    with pytest.raises(ValueError, match="threshold"):
        _test([1.0], threshold=0.0)
    with pytest.raises(ValueError, match="field_area_px2"):
        _test([1.0], field_area_px2=0.0)
    with pytest.raises(ValueError, match="max_false_match_probability"):
        SolverConfig(max_false_match_probability=2.0)


# ---- end to end: fields without a sky are never identified ------------------------------------
@pytest.fixture(scope="module")
def solver(paper_camera):
    # a short time budget keeps the test fast; fewer hypotheses can only make a false answer rarer
    return Solver(paper_camera, SolverConfig(time_budget_ms=400.0))


@pytest.mark.parametrize("n_points", [10, 30, 100, 500])
def test_random_point_lists_are_not_identified(solver, n_points):
    rng = np.random.default_rng(n_points)
    for _ in range(2):
        x = rng.uniform(-0.5, 1023.5, n_points)
        y = rng.uniform(-0.5, 1023.5, n_points)
        res = solver.identify_centroids(x, y, rng.uniform(1, 1000, n_points))
        assert not res.ok, res.identification.method
        assert res.identification.hip.size == n_points and np.all(res.identification.hip == -1)


def _sky(solver, R, mag_max, rng):
    from startrack.camera import stars_in_view

    rows, _, px = stars_in_view(solver.catalog, R, PAPER_CAM, margin_px=2.0)
    keep = solver.catalog.mag[rows] <= mag_max
    px = px[keep] + rng.normal(0, 0.1, (int(keep.sum()), 2))
    return px, solver.catalog.hip[rows[keep]], solver.catalog.mag[rows[keep]]


def _check_correct(res, truth_hip, n_true):
    hip = res.identification.hip
    if res.ok:
        real = np.arange(hip.size) < n_true
        assert np.all(hip[~real] == -1), "a false star was given a HIP number"
        assert np.all((hip[real] == -1) | (hip[real] == truth_hip)), "a real star was misidentified"


def test_random_points_mixed_with_a_few_real_stars(solver):
    rng = np.random.default_rng(3)
    for i in range(4):
        R = R_from_radec_roll(rng.uniform(0, 360), rng.uniform(-60, 60), rng.uniform(0, 360))
        px, hip, _ = _sky(solver, R, 9.0, rng)
        k = min(3 - i % 2, len(px))
        fake = rng.uniform(0, 1023, (25, 2))
        xy = np.vstack([px[:k], fake])
        res = solver.identify_centroids(xy[:, 0], xy[:, 1])  # no flux: the given order is kept
        _check_correct(res, hip[:k], k)


def test_real_skies_with_80_percent_false_stars(solver):
    rng = np.random.default_rng(8)
    for _ in range(4):
        R = R_from_radec_roll(rng.uniform(0, 360), rng.uniform(-70, 70), rng.uniform(0, 360))
        px, hip, _ = _sky(solver, R, 4.5, rng)
        fake = rng.uniform(0, 1023, (4 * len(px), 2))
        xy = np.vstack([px, fake])
        order = rng.permutation(len(xy))
        res = solver.identify_centroids(xy[order, 0], xy[order, 1])
        inv = np.argsort(order)  # back to the stacking order
        ident = res.identification
        if res.ok:
            hip_stacked = ident.hip[inv]
            assert np.all(hip_stacked[len(px) :] == -1)
            assert np.all((hip_stacked[: len(px)] == -1) | (hip_stacked[: len(px)] == hip))


def test_sparse_skies_with_false_stars_never_wrong(solver):
    rng = np.random.default_rng(21)
    for _ in range(6):
        R = R_from_radec_roll(rng.uniform(0, 360), rng.uniform(-70, 70), rng.uniform(0, 360))
        px, hip, _ = _sky(solver, R, 3.5, rng)
        fake = rng.uniform(0, 1023, (int(rng.integers(0, 6)), 2))
        xy = np.vstack([px, fake])
        res = solver.identify_centroids(xy[:, 0], xy[:, 1])
        _check_correct(res, hip, len(px))


def test_a_real_sky_passes_with_overwhelming_evidence(solver):
    rng = np.random.default_rng(4)
    R = R_from_radec_roll(83.8, -5.4, 20.0)  # Orion: a rich field
    px, hip, mag = _sky(solver, R, 6.0, rng)
    res = solver.identify_centroids(px[:, 0], px[:, 1], 10 ** (-0.4 * mag))
    assert res.ok
    acc = res.identification.acceptance
    assert acc.accepted and acc.log10_false_match_probability < -20
    assert acc.n_matched == res.identification.n_identified
    order = np.argsort(mag, kind="stable")
    ident = res.identification.hip
    assert np.all((ident == -1) | (ident == hip[order]))
    from startrack.app.output import frame_result_to_dict

    d = frame_result_to_dict(res)
    assert d["false_match_probability"] == acc.false_match_probability
    assert d["acceptance"]["accepted"] is True


def test_random_blob_images_are_not_identified(solver):
    rng = np.random.default_rng(5)
    yy, xx = np.mgrid[0:1024, 0:1024]
    for n_blobs in (20, 80):
        img = rng.normal(100.0, 3.0, (1024, 1024))
        for cx, cy, amp in zip(
            rng.uniform(5, 1018, n_blobs), rng.uniform(5, 1018, n_blobs), rng.uniform(50, 3000, n_blobs)
        ):
            x0, y0 = int(cx), int(cy)
            sl = (slice(y0 - 5, y0 + 6), slice(x0 - 5, x0 + 6))
            img[sl] += amp * np.exp(-((xx[sl] - cx) ** 2 + (yy[sl] - cy) ** 2) / (2 * 1.2**2))
        res = solver.identify_image(np.clip(img, 0, 65535).astype(np.uint16))
        assert not res.ok


def test_a_correct_five_star_answer_with_the_axis_freed_is_accepted():
    """Test 5, vector-level runs whose final fit frees the principal point from 5 stars: 3 fitted terms
    leave one match as evidence, so the answer is also tested with the axis held (f only, the model the
    F-test rejected), paying a factor 2 in hypotheses; the correct answers pass, none with a wrong star."""
    from pathlib import Path

    from startrack.app.evaluate import EvalConfig, discover_tests, run_one

    (case,) = discover_tests(Path(__file__).resolve().parents[1] / "scenes" / "paper", "5")
    cfg = EvalConfig(runs=1000, levels=("vectors",), algorithms=("auto",), seed=0, sweep_test=None, peers=False)
    recs = [rec for run in (191, 561, 577) for rec in run_one(case, run, cfg)]
    assert [r["ok"] for r in recs] == [True] * 3
    assert [r["n_correct"] for r in recs] == [r["n_identified"] for r in recs] and all(r["n_wrong"] == 0 for r in recs)


# ---- the compiled test of one answer (pinhole camera, a field cone) against the calls one by one ---------
def _answer_tests(solver):
    """Every acceptance_at call of a few sky, mixed and random frames: (arguments, Acceptance)."""
    import startrack.app.solver as solver_module

    calls = []
    real = solver_module.acceptance_at

    def spy(*a, **k):
        out = real(*a, **k)
        calls.append((a, k, out))
        return out

    patch = pytest.MonkeyPatch()
    patch.setattr(solver_module, "acceptance_at", spy)
    try:
        rng = np.random.default_rng(12)
        for i in range(4):
            R = R_from_radec_roll(rng.uniform(0, 360), rng.uniform(-60, 60), rng.uniform(0, 360))
            px, _, mag = _sky(solver, R, 6.0, rng)
            fake = rng.uniform(0, 1023, (3 * i, 2))
            xy = np.vstack([px, fake])
            solver.identify_centroids(xy[:, 0], xy[:, 1], np.r_[10 ** (-0.4 * mag), np.ones(3 * i)])
    finally:
        patch.undo()
    return calls


def _same(a, b) -> bool:
    """Field by field equal (NaN equal to NaN: the match radius of no match)."""
    return all(u == v or (u != u and v != v) for u, v in zip(vars(a).values(), vars(b).values()))


def test_compiled_answer_test_equals_the_calls_one_by_one(solver, monkeypatch):
    import startrack.app.answer_test as answer_test

    calls = _answer_tests(solver)
    assert calls
    monkeypatch.setattr(answer_test, "_test_compiled", lambda *a, **k: None)
    for a, k, fast in calls:
        assert _same(answer_test.acceptance_at(*a, **k), fast)  # every field, to the bit


def test_compiled_answer_test_edges(solver):
    """No match, matches no more than the free ones, and a matched centroid not finite (refused by both)."""
    import startrack.app.answer_test as answer_test
    from startrack.identify.field import field_catalog
    from startrack.identify.result import Identification

    cam = PAPER_CAM
    R = R_from_radec_roll(83.8, -5.4, 20.0)
    px, hip, _ = _sky(solver, R, 6.0, np.random.default_rng(1))
    field = field_catalog(solver.match_catalog, R, cam)
    x, y = px[:, 0], px[:, 1]
    for n_matched in (0, 2, 3, 4, 12):
        h = np.full(x.size, -1, np.int64)
        h[:n_matched] = hip[:n_matched]
        ident = Identification(status="identified", method="pyramid", hip=h, R_cam_icrs=R)
        args = (x, y, ident, cam, R, 0, 10, solver.match_catalog, None, 1e-3)
        fast = answer_test.acceptance_at(*args, field=field)
        slow = answer_test.acceptance_at(*args, field=None)  # the whole catalogue: the calls one by one
        assert _same(fast, slow)
    x = x.copy()
    x[0] = np.nan  # a matched centroid without a position: its residual is not finite
    for cut in (field, None):
        with pytest.raises(ValueError, match="finite"):
            answer_test.acceptance_at(x, y, ident, cam, R, 0, 10, solver.match_catalog, None, 1e-3, field=cut)
