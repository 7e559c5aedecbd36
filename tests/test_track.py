"""Tracking mode (issue 16): identify a sequence from the previous attitude and the body rate.

Sequences are simulated here: attitudes connected by a constant body rate (camera
axes), R(t + dt) = exp(-[ω dt ×]) R(t), centroids = catalogue stars projected with
the actual camera + Gaussian noise + false stars, so every id and the rate have
an independent truth.
"""

import numpy as np
import pytest

from startrack.app.solver import Solver, SolverConfig
from startrack.app.tracker import Tracker, TrackResult, rotation_log
from startrack.attitude import R_from_radec_roll, attitude_error_deg
from startrack.camera import stars_in_view
from startrack.catalog import load_catalog
from startrack.geometry import rotation_exp
from startrack.identify.track import match_nearest, match_predicted, wahba_covariance_arcsec2

DT_S = 0.1
AXIS = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
OMEGA_RAD_S = np.radians(0.5) * AXIS  # 0.5 deg/s about a tilted axis, camera axes
NOISE_PX = 0.1


@pytest.fixture(scope="module")
def catalog():
    return load_catalog(6.0, 2025.0)


@pytest.fixture(scope="module")
def solver(paper_camera):
    return Solver(paper_camera, SolverConfig(mag_limit=5.1, sigma_arcsec=10.0))


def simulate(catalog, camera, n, seed, *, ra_deg=80.0, dec_deg=20.0, n_false=3, keep_brightest=None, times_s=None):
    """Frames (x, y, flux, true hip per centroid (-1 false), R_true); ``keep_brightest[k]``: stars kept in frame k;
    ``times_s``: frame times (default k · DT_S)."""
    rng = np.random.default_rng(seed)
    R0 = R_from_radec_roll(ra_deg, dec_deg, 30.0)
    frames = []
    for k in range(n):
        R = rotation_exp(-OMEGA_RAD_S * (DT_S * k if times_s is None else times_s[k])) @ R0
        rows, _, px = stars_in_view(catalog, R, camera)
        order = np.argsort(catalog.mag[rows], kind="stable")
        rows, px = rows[order], px[order]
        if keep_brightest is not None and keep_brightest.get(k) is not None:
            rows, px = rows[: keep_brightest[k]], px[: keep_brightest[k]]
        q = np.vstack([px + rng.normal(0, NOISE_PX, px.shape), rng.uniform(10, 1013, (n_false, 2))])
        flux = np.concatenate([10 ** (-0.4 * catalog.mag[rows]), rng.uniform(1e-4, 2e-3, n_false)])
        hip = np.concatenate([catalog.hip[rows], np.full(n_false, -1)])
        frames.append((q[:, 0], q[:, 1], flux, hip, R))
    return frames


def truth_sorted(flux, hip):
    """The true hip in the tracker's centroid order (brightest first, stable)."""
    return hip[np.argsort(-flux, kind="stable")]


def score(res: TrackResult, flux, hip_true):
    h, t = res.identification.hip, truth_sorted(flux, hip_true)
    return (
        int(np.count_nonzero((h >= 0) & (h == t))),
        int(np.count_nonzero((h >= 0) & (h != t))),
        int(np.count_nonzero(t >= 0)),
    )


def run(tracker, frames, **kw):
    return [
        tracker.feed(x, y, f, name=f"f{k}", **({"time_s": k * DT_S} if kw.get("times") else {}))
        for k, (x, y, f, _, _) in enumerate(frames)
    ]


# ---- the stage: match_predicted ---------------------------------------------------------------
def test_match_nearest_equals_brute_force():
    rng = np.random.default_rng(4)
    for _ in range(20):
        q = rng.uniform(0, 100, (40, 2))
        p = np.vstack([q[:25] + rng.normal(0, 0.5, (25, 2)), rng.uniform(0, 100, (15, 2))])
        w = 2.0
        got = match_nearest(q, p, w)
        d = np.linalg.norm(q[:, None] - p[None], axis=2)  # (centroid, star)
        for i in range(len(q)):
            j = int(np.argmin(d[i]))
            ds, dc = np.sort(d[i]), np.sort(d[:, j])
            ok = d[i, j] <= w and ds[1] > 2 * w and int(np.argmin(d[:, j])) == i and dc[1] > w
            assert got[i] == (j if ok else -1)


def test_match_nearest_drops_ambiguous_pairs():
    p = np.array([[50.0, 50.0], [200.0, 200.0]])
    q = np.array([[50.5, 50.0], [49.0, 50.5], [200.3, 200.0]])  # two centroids within the window of star 0
    assert match_nearest(q, p, 2.0).tolist() == [-1, -1, 1]
    assert match_nearest(q[:0], p, 2.0).tolist() == [] and match_nearest(q, p[:0], 2.0).tolist() == [-1] * 3


def test_match_predicted_recovers_ids_and_attitude_from_a_perturbed_prior(paper_camera, catalog):
    x, y, flux, hip, R = simulate(catalog, paper_camera, 1, seed=2)[0]
    R_pred = rotation_exp(np.radians([0.01, -0.01, 0.05])) @ R  # ~1.5 px pointing error, 0.05 deg roll
    ident = match_predicted(x, y, catalog, R_pred, paper_camera, window_px=5.0, sigma_arcsec=10.0)
    assert ident.ok and ident.method == "track"
    right = (ident.hip >= 0) & (ident.hip == hip)
    assert np.count_nonzero((ident.hip >= 0) & ~right) == 0
    assert np.count_nonzero(right) >= 0.9 * np.count_nonzero(hip >= 0)
    assert attitude_error_deg(ident.R_cam_icrs, R) * 3600 < 5.0
    assert ident.info["tight_window_px"] == pytest.approx(1.0)  # 3σ of 0.1-px residuals: the floor
    # the covariance matches the attitude error's scale (error/σ per axis small) and Wahba's formula
    assert ident.attitude_covariance_arcsec2.shape == (3, 3)
    b = paper_camera.unproject(np.column_stack([x, y])[ident.hip >= 0])
    s = np.sqrt(ident.residual_rms_arcsec**2 * ident.n_identified / (2 * ident.n_identified - 3))
    s = max(s, 10.0 / np.sqrt(2.0))  # the stated σ (a direction error) per axis is the floor
    np.testing.assert_allclose(ident.attitude_covariance_arcsec2, wahba_covariance_arcsec2(b, s), rtol=1e-6)


def test_a_false_star_near_an_unseen_faint_star_is_not_matched(paper_camera, catalog):
    """Few stars and a wide window: the false star must not pull the refit and widen the tight window."""
    x, y, flux, hip, R = simulate(catalog, paper_camera, 1, seed=5, n_false=0, keep_brightest={0: 5})[0]
    rows, _, px = stars_in_view(catalog, R, paper_camera, margin_px=20.0)
    d = np.linalg.norm(px[:, None] - px[None], axis=2) + np.eye(len(px)) * 1e9
    lonely = np.flatnonzero(~np.isin(catalog.hip[rows], hip) & (d.min(axis=1) > 20.0))
    fake = px[lonely[-1]] + [2.0, 1.5]  # 2.5 px from an isolated star in view that is not among the centroids
    x, y = np.append(x, fake[0]), np.append(y, fake[1])
    R_pred = rotation_exp(np.radians([7e-3, -7e-3, 0.0])) @ R  # a 0.5-px prediction error
    _, _, pred = stars_in_view(catalog, R_pred, paper_camera, margin_px=-4.0)
    assert match_nearest(np.column_stack([x, y]), pred, 4.0)[-1] >= 0  # the wide window takes the false star
    ident = match_predicted(x, y, catalog, R_pred, paper_camera, window_px=4.0, sigma_arcsec=10.0)
    assert ident.ok and ident.hip[-1] == -1 and np.array_equal(ident.hip[:-1], hip)
    assert ident.info["tight_window_px"] == pytest.approx(1.0)


def test_match_predicted_fails_far_from_the_prior_and_on_bad_input(paper_camera, catalog):
    x, y, _, _, R = simulate(catalog, paper_camera, 1, seed=3)[0]
    far = rotation_exp(np.radians([0.0, 0.0, 3.0])) @ R  # 3 deg roll: stars move by up to ~40 px
    ident = match_predicted(x, y, catalog, far, paper_camera, window_px=2.0)
    assert not ident.ok or ident.n_identified < 5
    assert not match_predicted(x[:2], y[:2], catalog, R, paper_camera, 2.0).ok
    with pytest.raises(ValueError, match="window_px"):
        match_predicted(x, y, catalog, R, paper_camera, 0.0)
    with pytest.raises(ValueError, match="R_pred"):
        match_predicted(x, y, catalog, 2 * R, paper_camera, 2.0)
    with pytest.raises(ValueError, match="same length"):
        match_predicted(x, y[:-1], catalog, R, paper_camera, 2.0)


def test_rotation_log_inverts_rotation_exp():
    rng = np.random.default_rng(0)
    for w in [np.zeros(3), np.array([1e-9, 0, 0]), *rng.normal(0, 1.0, (20, 3))]:
        w = w if np.linalg.norm(w) < np.pi else w / np.linalg.norm(w) * 3.0
        np.testing.assert_allclose(rotation_log(rotation_exp(w)), w, atol=1e-12)


# ---- the application: Tracker -----------------------------------------------------------------
@pytest.mark.parametrize("timing", ["dt_s", "time_s", "unknown"])
def test_tracked_sequence_ids_correct_and_rate_within_3_sigma(paper_camera, catalog, solver, timing):
    frames = simulate(catalog, paper_camera, 10, seed=7)
    tracker = Tracker(solver, dt_s=DT_S if timing == "dt_s" else None)
    results = run(tracker, frames, times=timing == "time_s")
    assert [r.mode for r in results] == ["lost_in_space"] * 2 + ["track"] * 8
    for r, (_, _, f, hip, R) in zip(results, frames):
        assert r.ok, r.identification.reason
        correct, wrong, n_true = score(r, f, hip)
        assert wrong == 0 and correct >= 0.9 * n_true
        assert attitude_error_deg(r.identification.R_cam_icrs, R) * 3600 < 10.0
    for r in results[1:]:
        if timing == "unknown":
            rate, sigma, truth = r.rate_deg_per_frame, r.rate_sigma_deg_per_frame, np.degrees(OMEGA_RAD_S) * DT_S
            assert r.rate_deg_s is None
        else:
            rate, sigma, truth = r.rate_deg_s, r.rate_sigma_deg_s, np.degrees(OMEGA_RAD_S)
        assert np.all(np.abs(rate - truth) <= 3 * sigma), (rate, truth, sigma)
        assert np.all(sigma < 0.1 * np.abs(truth).max())  # σ is informative, not inflated to pass
    for r in results[2:]:
        assert r.predicted_from == r.index - 1 and r.identification.method == "track"
        assert r.identification.acceptance.accepted and r.identification.acceptance.n_trials == 1
        assert r.window_px < 10.0


def test_irregular_frame_times_give_the_rate_and_a_json_record(paper_camera, catalog, solver):
    from startrack.app.output import frame_result_to_dict

    times = np.cumsum(np.random.default_rng(2).uniform(0.05, 0.3, 8))
    frames = simulate(catalog, paper_camera, 8, seed=12, times_s=times)
    tracker = Tracker(solver)  # no dt_s: the frames' own times
    results = [tracker.feed(x, y, f, time_s=t) for (x, y, f, _, _), t in zip(frames, times)]
    for r, (_, _, f, hip, _) in zip(results[2:], frames[2:]):
        assert r.ok and r.mode == "track" and score(r, f, hip)[1] == 0
        assert np.all(np.abs(r.rate_deg_s - np.degrees(OMEGA_RAD_S)) <= 3 * r.rate_sigma_deg_s)
    d = frame_result_to_dict(results[-1])  # the identify JSON writer takes a TrackResult as it is
    assert d["method"] == "track" and d["status"] == "identified" and d["n_identified"] >= 20
    assert d["acceptance"]["n_trials"] == 1 and d["attitude"]["sigma_roll_arcsec"] > 0
    with pytest.raises(ValueError, match="not after"):
        tracker.feed(frames[0][0], frames[0][1], frames[0][2], time_s=times[-1])


def test_tracked_frames_are_faster_than_lost_in_space(paper_camera, catalog, solver):
    """Reports the identify-time ratio on the same frames (no timed assertion: benchmarks/bench_track.py)."""
    frames = simulate(catalog, paper_camera, 12, seed=8)
    results = run(Tracker(solver, dt_s=DT_S), frames)
    tracked = [r.timings_ms["identify"] for r in results if r.mode == "track"]
    lis = []
    for r, (x, y, f, _, _) in zip(results, frames):
        if r.mode != "track":
            continue
        ref = solver.identify_centroids(x, y, f)
        lis.append(ref.timings_ms["identify"])
        # the same frame identified lost-in-space gives the same ids where both identify
        both = (ref.identification.hip >= 0) & (r.identification.hip >= 0)
        assert np.array_equal(ref.identification.hip[both], r.identification.hip[both])
    print(
        f"\nidentify median: tracked {np.median(tracked):.2f} ms, lost-in-space {np.median(lis):.2f} ms, "
        f"ratio {np.median(tracked) / np.median(lis):.3f}"
    )
    assert len(tracked) == 10 and all(np.isfinite(tracked))


def test_three_star_frames_are_tracked_where_lost_in_space_fails(paper_camera, catalog, solver):
    sparse = {k: 3 for k in range(3, 9)}  # frames 3-8: only the three brightest stars (+ one false star)
    frames = simulate(catalog, paper_camera, 9, seed=9, n_false=1, keep_brightest=sparse)
    results = run(Tracker(solver, dt_s=DT_S), frames)
    for k in sparse:
        r, (x, y, f, hip, _) = results[k], frames[k]
        assert r.mode == "track" and r.ok, r.identification.reason
        correct, wrong, n_true = score(r, f, hip)
        assert (correct, wrong, n_true) == (3, 0, 3)
        assert not solver.identify_centroids(x, y, f).ok  # lost-in-space cannot
    # the lost-in-space form of the test (refitted residuals, three free matches) cannot accept three stars
    strict = run(Tracker(solver, dt_s=DT_S, acceptance="fit"), frames)
    assert all(strict[k].ok for k in range(3)) and not strict[3].ok and strict[3].mode == "track"
    assert "false-match test" in strict[3].identification.reason and strict[3].identification.R_cam_icrs is None


def test_blank_and_random_frames_fail_and_the_next_frame_recovers(paper_camera, catalog, solver):
    frames = simulate(catalog, paper_camera, 12, seed=10)
    rng = np.random.default_rng(1)
    frames[4] = (np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0, int), frames[4][4])  # blank
    q = rng.uniform(0, 1023, (200, 2))  # a frame of random blobs (stray light): no star at all
    frames[8] = (q[:, 0], q[:, 1], rng.uniform(0, 1, 200), np.full(200, -1), frames[8][4])
    results = run(Tracker(solver, dt_s=DT_S), frames)
    assert not results[4].ok and results[4].mode == "none" and "no usable stars" in results[4].identification.reason
    assert results[5].mode == "lost_in_space" and results[5].ok
    assert results[6].mode == "track" and results[6].ok and results[6].predicted_from == 5
    assert not results[8].ok and results[8].mode == "track" and results[8].identification.n_identified == 0
    assert results[9].mode == "lost_in_space" and results[9].ok and results[10].mode == "track"
    for r, (_, _, f, hip, _) in zip(results, frames):
        assert score(r, f, hip)[1] == 0
        assert r.ok == (r.index not in (4, 8))


def test_drifted_camera_tracks_as_well_as_nominal(paper_camera, catalog, solver):
    f0 = paper_camera.focal_length_px
    actual = paper_camera.with_pinhole_terms(1.02 * f0, paper_camera.cx_px + 10.0, paper_camera.cy_px)
    frames = simulate(catalog, actual, 10, seed=11)
    results = run(Tracker(solver, dt_s=DT_S), frames)
    assert [r.mode for r in results[2:]] == ["track"] * 8
    for r, (_, _, f, hip, _) in zip(results, frames):
        assert r.ok, r.identification.reason
        correct, wrong, n_true = score(r, f, hip)
        assert wrong == 0 and correct >= 0.9 * n_true
        cam = r.identification.camera_for(paper_camera)
        assert abs(cam.focal_length_px / (1.02 * f0) - 1) < 1e-3  # the in-frame fit carried forward
        assert r.identification.residual_rms_arcsec < 20.0
    r = results[-1]
    assert np.all(np.abs(r.rate_deg_s - np.degrees(OMEGA_RAD_S)) <= 3 * r.rate_sigma_deg_s + 1e-4)


def test_tracker_bad_input(solver):
    with pytest.raises(ValueError, match="dt_s"):
        Tracker(solver, dt_s=0.0)
    with pytest.raises(ValueError, match="acceptance"):
        Tracker(solver, acceptance="maybe")
    t = Tracker(solver)
    with pytest.raises(ValueError, match="flux"):
        t.feed([1.0, 2.0], [1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="time_s"):
        t.feed([1.0], [1.0], time_s=float("nan"))


def test_image_level_sequence_tracks(paper_camera, catalog, solver):
    from startrack.render import Renderer
    from startrack.scene import load_scene

    renderer = Renderer(load_scene("paper/test1"))
    tracker = Tracker(solver)
    rng = np.random.default_rng(5)
    R0 = R_from_radec_roll(80.0, 20.0, 30.0)
    for k in range(4):
        fr = renderer.render(rotation_exp(-OMEGA_RAD_S * DT_S * k) @ R0, rng, frame_index=k)
        r = tracker.feed_image(fr.image, time_s=k * DT_S, name=f"frame{k}")
        assert r.ok, r.identification.reason
        assert r.mode == ("track" if k >= 2 else "lost_in_space")
        assert {"read", "centroid", "identify"} <= set(r.timings_ms)
        from startrack.app.truth import score_against_truth

        s = score_against_truth(r.x_px, r.y_px, r.identification.hip, fr.truth)
        assert s["wrong"] == 0 and s["correct"] >= 0.9 * s["detected_truth"]
