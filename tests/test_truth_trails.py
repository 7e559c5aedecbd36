"""The truth of a trailed star is where its light is: along the trail it swept during the exposure.

Regression of the feb16 camera twin fitted with star trails ([motion], ~6 px trails): 8 identified
centroids in 20 image-level runs, each on its own star's trail 1.5-2.4 px from the mid-exposure
position (a faint trail's centroid falls anywhere along it), were scored wrong by a point match
within MATCH_RADIUS_PX. The renderer records each trail's ends (``trail_px``) and the scoring
measures a centroid's distance to the trail.
"""

import numpy as np
import pytest

from startrack.app.truth import (
    MATCH_RADIUS_PX,
    nearest_true_hip,
    score_against_truth,
    true_hip_of_centroids,
    truth_star_flux,
    truth_star_trails,
    truth_stars,
)
from startrack.attitude import R_from_radec_roll
from startrack.centroid import extract_centroids
from startrack.render import Renderer
from startrack.scene import parse_scene

SIGMA_PX = 1.1
SCENE = f"""
[camera]
width_px = 400
height_px = 400
focal_length_px = 1100.0
[optics]
psf_sigma_px = {SIGMA_PX}
[catalog]
mag_limit = 6.5
render_mag_limit = 8.0
[sensor]
exposure_s = 1.0
zero_point_photons_per_s = 8000.0
read_noise_e = 0.5
dark_current_e_per_s = 0.0
full_well_e = 1e6
[background]
sky_e_per_s = 1.0
[false_stars]
max_count = 40
mag_min = 4.0
mag_max = 6.0
[motion]
angular_rate_deg_per_s = [0.2, 0.25, 0.3]
[frames]
count = 1
seed = 3
"""


def _segment_distance(q, a, b):
    """Brute force: distance (N, M) from points q (N, 2) to segments a-b (M, 2), by dense sampling."""
    t = np.linspace(0.0, 1.0, 2001)
    pts = a[None, :, :] + t[:, None, None] * (b - a)[None, :, :]  # (T, M, 2)
    return np.linalg.norm(q[:, None, None, :] - pts[None], axis=-1).min(axis=1)


def test_nearest_true_hip_with_trails_matches_brute_force():
    rng = np.random.default_rng(4)
    a = rng.uniform(0, 60, (40, 2))
    b = a + rng.normal(0, 4, (40, 2))
    b[:5] = a[:5]  # untrailed stars: a point
    q = rng.uniform(0, 60, (300, 2))
    hip = np.arange(100, 140)
    d = _segment_distance(q, a, b)
    expect = np.where(d.min(axis=1) <= MATCH_RADIUS_PX, hip[d.argmin(axis=1)], -1)
    got = nearest_true_hip(q, 0.5 * (a + b), hip, MATCH_RADIUS_PX, np.stack([a, b], axis=1))
    close = np.sort(d, axis=1)
    clear = np.abs(close[:, 0] - MATCH_RADIUS_PX) > 1e-2  # off the sampling's resolution
    clear &= (close[:, 1] - close[:, 0]) > 1e-2
    assert clear.sum() > 250 and np.array_equal(got[clear], expect[clear])
    assert (expect >= 0).sum() > 40


def test_a_centroid_along_its_trail_is_its_star_and_one_beside_it_is_not():
    star = np.array([[50.0, 50.0]])
    trail = np.array([[[47.0, 50.0], [53.0, 50.0]]])  # 6 px along x
    truth = {"stars": [{"hip": 7, "x": 50.0, "y": 50.0, "mag": 5.0, "flux_e": 100.0, "trail_px": trail[0].tolist()}]}
    q = np.array([[52.3, 50.2], [50.0, 52.0], [54.2, 50.0], [70.0, 70.0]])
    assert true_hip_of_centroids(q, star, [7], [100.0], trail_px=trail).tolist() == [7, -1, 7, -1]
    assert true_hip_of_centroids(q, star, [7], [100.0]).tolist() == [-1, -1, -1, -1]  # a point: 2.3 px off
    sc = score_against_truth(q[:, 0], q[:, 1], [7, 7, -1, 7], truth)
    assert (sc["correct"], sc["wrong"]) == (1, 2)


def _frame(seed):
    sc = parse_scene(SCENE, "trailed")
    rng = np.random.default_rng(seed)
    R = R_from_radec_roll(rng.uniform(0, 360), rng.uniform(-60, 60), rng.uniform(0, 360))
    return sc, Renderer(sc), R, rng


def test_trail_ends_bound_the_rendered_light_and_its_centre_is_the_truth_position():
    sc, rend, R, rng = _frame(1)
    idx, val, stars, _ = rend.signal_e(R, rng, n_spikes=0)
    W, H = rend.shape[1], rend.shape[0]
    xy, _ = truth_stars({"stars": stars})
    trails = truth_star_trails({"stars": stars})
    flux = truth_star_flux({"stars": stars})
    px, py = idx % W, idx // W
    checked = 0
    for i in np.argsort(-flux):
        a, b = trails[i]
        L = np.linalg.norm(b - a)
        others = np.delete(xy, i, axis=0)
        inside = np.all((xy[i] > 20) & (xy[i] < np.array([W, H]) - 20))
        if not inside or (len(others) and np.min(np.linalg.norm(others - xy[i], axis=1)) < 25):
            continue
        box = (np.abs(px - xy[i, 0]) < 12) & (np.abs(py - xy[i, 1]) < 12)
        w = val[box]
        p = np.column_stack([px[box], py[box]]).astype(float)
        c = w @ p / w.sum()
        u = (b - a) / L
        along = (p - c) @ u
        assert np.linalg.norm(c - 0.5 * (a + b)) < 0.05  # the light centre: the trail's middle
        assert np.linalg.norm(c - xy[i]) < 0.05  # and the recorded (mid-exposure) position
        assert (w @ along**2) / w.sum() == pytest.approx(L**2 / 12 + SIGMA_PX**2, rel=0.08)  # uniform along it
        checked += 1
        if checked == 5:
            break
    assert checked >= 3 and 5.0 < L < 9.0


def _light_at(q, a, b, flux, sigma_px):
    """Light density (e/px²) of Gaussian trails a-b (M, 2) of total ``flux`` at points q (N, 2)."""
    t = (np.arange(64) + 0.5) / 64
    pts = a[None] + t[:, None, None] * (b - a)[None]  # (T, M, 2)
    r2 = np.sum((q[:, None, None, :] - pts[None]) ** 2, axis=-1)  # (N, T, M)
    return (np.exp(-0.5 * r2 / sigma_px**2).mean(axis=1) * flux) / (2 * np.pi * sigma_px**2)


@pytest.mark.parametrize("seed", [6, 7, 8])
def test_the_centroids_of_a_trailed_frame_with_false_stars_are_scored_by_the_light_they_measure(seed):
    """Each centroid's true star is the source whose light dominates there (stars' trails, false stars' spots)."""
    sc, rend, R, rng = _frame(seed)
    fr = rend.render(R, rng)
    c = extract_centroids(fr.image)
    q = np.column_stack([c.x, c.y])
    xy, hip = truth_stars(fr.truth)
    trails = truth_star_trails(fr.truth)
    flux = truth_star_flux(fr.truth)
    sp = np.array([[s["x"], s["y"]] for s in fr.truth["spikes"]], float).reshape(-1, 2)
    spf = np.array([s["flux_e"] for s in fr.truth["spikes"]], float)
    star_light = _light_at(q, trails[:, 0], trails[:, 1], flux, SIGMA_PX)
    spike_light = _light_at(q, sp, sp, spf, SIGMA_PX)
    light = np.concatenate([star_light, spike_light], axis=1)
    top = np.sort(light, axis=1)
    dominant = np.argmax(light, axis=1)
    clear = top[:, -1] > 4 * top[:, -2]  # one source's light clearly dominates there
    got = true_hip_of_centroids(q, xy, hip, flux, trail_px=trails)
    of_star = clear & (dominant < len(hip))
    of_spike = clear & (dominant >= len(hip))
    assert of_star.sum() >= 5 and np.array_equal(got[of_star], hip[dominant[of_star]])
    assert of_spike.sum() >= 10
    # the case the trails fix: a star's centroid farther than the match radius from its mid-exposure position
    off = np.linalg.norm(q[of_star] - xy[dominant[of_star]], axis=1) > MATCH_RADIUS_PX
    assert off.any()


@pytest.mark.parametrize("seed", [0, 1])
def test_one_truth_match_per_frame_scores_and_bounds_every_answer_alike(seed):
    """startrack evaluate matches a frame's centroids with the truth once (match_truth) and scores every
    algorithm's answer from it: the same scores and bound star sets as matching afresh per answer."""
    from startrack.app.evaluate.bounds import true_stars_of_image
    from startrack.app.truth import match_truth

    sc, rend, R, rng = _frame(seed)
    fr = rend.render(R, rng)
    c = extract_centroids(fr.image)
    x, y = np.asarray(c.x, float), np.asarray(c.y, float)
    m = match_truth(x, y, fr.truth)
    _, hip_true = truth_stars(fr.truth)
    answers = [
        m.true_hip,  # every centroid named as its true star
        np.where(rng.random(x.size) < 0.5, m.true_hip, -1),  # half of them
        np.where(m.true_hip >= 0, np.roll(m.true_hip, 1), 17),  # wrong names, and false stars named
        np.full(x.size, -1),
    ]
    assert (m.true_hip >= 0).sum() >= 5
    for hip in answers:
        assert m.score(hip) == score_against_truth(x, y, hip, fr.truth)
        r0, s0 = true_stars_of_image(x, y, hip, fr.truth, rend.actual, R)
        r1, s1 = true_stars_of_image(x, y, hip, fr.truth, rend.actual, R, nearest_star=m.nearest_star)
        assert np.array_equal(r0, r1) and (s0 == s1 if s0 is None or s1 is None else np.array_equal(s0, s1))
    assert m.score(answers[0])["wrong"] == 0 and m.score(answers[2])["correct"] < m.score(answers[0])["correct"]
    assert hip_true.size > 0


def test_the_match_radius_follows_a_broad_psf_and_keeps_1_5_px_for_sharp_ones():
    """A camera twin's faint trailed stars of PSF σ 2.25 px have their centroids 1.5-2.2 px off their own
    trails: within the scene's σ they are that star's; sharp scenes keep MATCH_RADIUS_PX."""
    from startrack.app.truth import match_radius_px

    assert match_radius_px(1.0) == MATCH_RADIUS_PX == match_radius_px(None)
    assert match_radius_px(1.2, 0.2) == MATCH_RADIUS_PX
    assert match_radius_px(2.25) == 2.25 and match_radius_px(1.4, 0.5) == pytest.approx(2.1)
    trail = np.array([[[47.0, 50.0], [53.0, 50.0]]])
    truth = {"stars": [{"hip": 7, "x": 50.0, "y": 50.0, "mag": 6.5, "flux_e": 50.0, "trail_px": trail[0].tolist()}]}
    q = np.array([[51.0, 51.9], [48.0, 47.3], [60.0, 50.0]])  # 1.9 and 2.7 px off the trail; one far away
    tight = score_against_truth(q[:, 0], q[:, 1], [7, 7, 7], truth)
    broad = score_against_truth(q[:, 0], q[:, 1], [7, 7, 7], truth, match_radius_px(2.25))
    assert (tight["correct"], tight["wrong"]) == (0, 3)
    assert (broad["correct"], broad["wrong"]) == (1, 2)
