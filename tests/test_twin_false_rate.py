"""The twin's own false detections (startrack.app.twin.false_rate): counted without false stars, not drawn twice."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from startrack.app.twin.false_rate import false_count, twin_false_detections
from startrack.app.twin.measure import FALSE_RADIUS_PX, FrameMeasurement
from startrack.scene import parse_scene

SCENE = """
[scene]
name = "false-rate"
[camera]
width_px = 320
height_px = 256
focal_length_px = 1200.0
[sensor]
read_noise_e = 3.0
hot_pixel_count = {hot}
hot_pixel_e_per_s = 20000.0
hot_pixel_seed = 3
[catalog]
render_mag_limit = 6.5
[false_stars]
max_count = {false}
mag_min = 2.0
mag_max = 3.0
[attitude]
mode = "random"  # each frame's own attitude, from the frame's generator
[frames]
count = 2
seed = 2
"""


def test_false_count_is_the_detections_beyond_the_radius_of_every_star():
    stars = np.array([[10.0, 10.0], [50.0, 50.0]])
    x = np.array([10.5, 13.0, 50.0, 52.5, 200.0])
    y = np.array([10.0, 10.0, 51.9, 50.0, 5.0])
    assert false_count(x, y, stars, 2.0) == 3  # 3 px, 2.5 px and far away
    assert false_count(x, y, stars, 3.5) == 1
    assert false_count(x, y, np.zeros((0, 2)), 2.0) == 5  # no stars: every detection
    assert false_count([], [], stars, 2.0) == 0


def test_frames_draw_their_false_detections_less_the_twins_own():
    fm = FrameMeasurement(name="f", path="f.png", shape=(4, 4), identified=True, false_flux_adu=np.ones(31))
    assert fm.false_stars_drawn == 31
    fm.twin_false_detections = 12
    assert fm.false_stars_drawn == 19
    fm.twin_false_detections = 40  # the twin's own exceed the real frame's: none drawn
    assert fm.false_stars_drawn == 0


def _scene_file(tmp_path, hot: int, false: int):
    path = tmp_path / f"s{hot}_{false}.toml"
    path.write_text(SCENE.format(hot=hot, false=false))
    return path


def _brute_false(scene_path, i: int, radius_px: float, max_count=None) -> int:
    """Detections of frame ``i`` farther than the radius from every rendered star, by a distance matrix."""
    from startrack.app.truth import truth_stars
    from startrack.centroid import extract_centroids
    from startrack.render import Renderer
    from startrack.scene import load_scene

    scene = load_scene(scene_path)
    if max_count is not None:
        scene = scene.with_section("false_stars", max_count=max_count)
    fr = Renderer(scene).render_index(i)
    c = extract_centroids(fr.image)
    xy, _ = truth_stars(fr.truth)
    d = np.hypot(c.x[:, None] - xy[None, :, 0], c.y[:, None] - xy[None, :, 1])
    return int(np.count_nonzero(d.min(axis=1) > radius_px))


def test_the_twins_own_false_detections_leave_its_false_stars_out(tmp_path):
    frames = [SimpleNamespace(camera_rms_px=float("nan")), SimpleNamespace(camera_rms_px=1.5)]
    from startrack.scene import load_scene

    path = _scene_file(tmp_path, 15, 40)
    t = load_scene(path).sensor.exposure_s  # each frame at the scene's exposure, as the brute force renders it
    got = twin_false_detections(path, frames, [t, t])
    radii = [FALSE_RADIUS_PX, 3.0]  # 2 px, or twice the frame's RMS residual where larger
    assert got == [_brute_false(path, i, r, max_count=0) for i, r in enumerate(radii)]
    # the scene's own false stars would have been counted: the twin renders them, the count leaves them out
    with_false = [_brute_false(path, i, r) for i, r in enumerate(radii)]
    assert sum(with_false) >= sum(got) + 10
    assert twin_false_detections(tmp_path / "missing.toml", frames, [t, t]) is None


def test_the_replay_draws_a_fit_reports_false_stars_less_the_twins_own(tmp_path):
    from startrack.app.twin.replay_sources import sources_from_fit_report

    sc = parse_scene(SCENE.format(hot=0, false=10), "false-rate")
    row = {"name": "f.png", "identified": True, "R_cam_icrs": np.eye(3).tolist(), "false_detections": 31}
    for extra, want in (({}, 31), ({"false_stars_drawn": 7}, 7)):  # an older report: its false detections
        (tmp_path / "f.fit.json").write_text(json.dumps({"folder": str(tmp_path), "frames": [{**row, **extra}]}))
        assert sources_from_fit_report(tmp_path / "f.fit.json", sc)[0].false_stars == want


@pytest.mark.parametrize("own", [0, 5])
def test_the_false_star_count_says_what_it_counts(own):
    from startrack.app.twin.terms import _false_what

    frames = [SimpleNamespace(identified=True, twin_false_detections=own, false_flux_adu=np.ones(9))]
    text = _false_what(frames)
    assert text.startswith("false stars to draw") == bool(own) and ("median 5.0" in text) == bool(own)
