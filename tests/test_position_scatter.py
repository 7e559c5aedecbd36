"""``[optics] position_scatter_px`` (issue 19): the renderer moves each star's image (and its trail) by N(0, s²)
per axis after the flux draws, the truth lists where the light lands, the centroider finds it there; the
fit's scatter from real, own and scattered RMS (startrack.app.twin.position_scatter)."""

import numpy as np
import pytest

from startrack.app.twin.position_scatter import position_scatter
from startrack.render import Renderer, frame_attitude, frame_rng
from startrack.scene import parse_scene

SCENE = """
[camera]
width_px = 400
height_px = 300
focal_length_px = 600.0
[catalog]
mag_limit = 6.5
[false_stars]
max_count = 3
[frames]
seed = 5
"""


def _signal(text, index=0):
    r = Renderer(parse_scene(text))
    R = frame_attitude(r.scene, index, frame_rng(5, index))
    return r.signal_e(R, frame_rng(5, index))


def _xy(stars):
    return np.array([[s["x"], s["y"]] for s in stars])


def test_scatter_moves_each_star_by_its_sigma_and_keeps_the_false_stars():
    s = 2.0
    offsets = []
    for i in range(4):
        _, _, s0, k0 = _signal(SCENE, i)
        _, _, s1, k1 = _signal(SCENE + f"[optics]\nposition_scatter_px = {s}\n", i)
        assert k0 == k1  # drawn before the scatter: the same false stars
        assert [a["hip"] for a in s0] == [b["hip"] for b in s1]
        assert [a["flux_e"] for a in s0] == [b["flux_e"] for b in s1]
        offsets.append(_xy(s1) - _xy(s0))
    d = np.concatenate(offsets)
    assert d.shape[0] >= 30
    assert np.all(np.abs(d.mean(axis=0)) < 3 * s / np.sqrt(d.shape[0]))
    np.testing.assert_allclose(d.std(axis=0), s, rtol=3 / np.sqrt(2 * d.shape[0]) + 0.05)
    assert abs(np.corrcoef(d[:, 0], d[:, 1])[0, 1]) < 3 / np.sqrt(d.shape[0])  # x and y drawn apart


def test_the_centroider_finds_the_moved_stars_where_the_truth_lists_them():
    from scipy.spatial import cKDTree

    from startrack.centroid import extract_centroids

    text = SCENE + "[optics]\nposition_scatter_px = 3.0\n[sensor]\nhot_pixel_count = 0\n"
    sc = parse_scene(text)
    r = Renderer(sc)
    rng = frame_rng(5, 1)
    fr = r.render(frame_attitude(sc, 1, rng), rng)
    c = extract_centroids(fr.image)
    bright = [s for s in fr.truth["stars"] if s["flux_e"] > 3e4 and 5 < s["x"] < 395 and 5 < s["y"] < 295]
    assert len(bright) >= 5
    dist, _ = cKDTree(np.column_stack([c.x, c.y])).query(_xy(bright))
    assert np.all(dist < 0.5)  # the light lands where the truth says, not at the camera model's point


def test_a_trail_moves_with_its_star():
    rate = "[motion]\nangular_rate_deg_per_s = [0.0, 0.5, 0.0]\n"
    _, _, s0, _ = _signal(SCENE + rate)
    _, _, s1, _ = _signal(SCENE + rate + "[optics]\nposition_scatter_px = 1.5\n")
    for a, b in zip(s0, s1):
        move = np.array([b["x"] - a["x"], b["y"] - a["y"]])
        np.testing.assert_allclose(np.subtract(b["trail_px"], a["trail_px"]), [move, move], atol=1e-9)


def test_unused_scatter_renders_the_same_bytes_and_bad_values_are_refused():
    sc0, sc1 = parse_scene(SCENE), parse_scene(SCENE + "[optics]\nposition_scatter_px = 0.0\n")
    rng0, rng1 = frame_rng(5, 0), frame_rng(5, 0)
    a = Renderer(sc0).render(frame_attitude(sc0, 0, rng0), rng0).image
    b = Renderer(sc1).render(frame_attitude(sc1, 0, rng1), rng1).image
    assert a.tobytes() == b.tobytes()
    with pytest.raises(ValueError, match="position_scatter_px = -1.0 is not allowed"):
        parse_scene(SCENE + "[optics]\nposition_scatter_px = -1.0\n")


def test_fitted_scatter_recovers_a_known_one():
    rng = np.random.default_rng(2)
    own = rng.uniform(0.8, 1.5, 6)
    k, s_true, s1 = 0.8, 2.2, 1.7  # the RMS grows as own² + 2 k s²
    real = np.sqrt(own**2 + 2 * k * s_true**2)
    scattered = np.sqrt(own**2 + 2 * k * s1**2)
    s, sd, k_fit = position_scatter(real, own, scattered, s1)
    assert k_fit == pytest.approx(k)
    assert s == pytest.approx(s_true)
    assert sd == pytest.approx(0.0, abs=1e-9)
    # a real RMS no larger than the twin's own: no scatter; frames missing on a side are left out
    assert position_scatter(own * 0.9, own, scattered, s1)[0] == 0.0
    real[0] = np.nan
    assert position_scatter(real, own, scattered, s1)[0] == pytest.approx(s_true)
    assert position_scatter([np.nan], [1.0], [1.0], 1.0)[0] == 0.0


def test_the_bound_adds_the_scatter_to_the_centroid_sigma():
    """evaluate's Cramér–Rao bound of a scene whose stars scatter: σ² = σ_centroid² + s² per axis, and the
    known-camera bound, linear in σ, grows by that ratio."""
    from startrack.app.evaluate.records import _TruthBound
    from startrack.attitude import R_from_radec_roll
    from startrack.camera import Camera

    cam = Camera.pinhole(2000.0, 1001, 1001)
    R = R_from_radec_roll(40.0, 20.0, 10.0)
    rng = np.random.default_rng(4)
    txy = rng.uniform(50, 950, (12, 2))
    truth = {"stars": [{"hip": 10 + i, "x": x, "y": y, "mag": 4.0} for i, (x, y) in enumerate(txy)]}
    q = txy + rng.normal(0, 0.1, txy.shape)
    sig_c = np.full(12, 0.2)
    hip = np.arange(10, 22)
    rec = {"ok": True, "boresight_error_arcsec": 1.0}
    plain = _TruthBound(truth, cam, R, (q[:, 0], q[:, 1], sig_c), 1.5).fields(rec, q[:, 0], q[:, 1], hip)
    moved = _TruthBound(truth, cam, R, (q[:, 0], q[:, 1], sig_c), 1.5, 0.6).fields(rec, q[:, 0], q[:, 1], hip)
    assert plain["bound_sigma_px"] == pytest.approx(0.2)
    assert moved["bound_sigma_px"] == pytest.approx(np.hypot(0.2, 0.6))
    ratio = moved["boresight_bound_known_camera_arcsec"] / plain["boresight_bound_known_camera_arcsec"]
    assert ratio == pytest.approx(np.hypot(0.2, 0.6) / 0.2, rel=1e-9)
