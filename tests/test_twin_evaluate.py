"""`startrack evaluate` on a fitted scene (issue 19 item 6): Tables 3-4-style results for the user's camera.

Three frames are simulated with a known camera, ``fit-scene`` fits a scene to them, and
``startrack evaluate SCENE.toml`` runs it 3 times at both levels: the scene loads as one test, the
runs identify at the image level with the fitted camera, the vector level draws the fitted centroid
error (``[centroid_noise] sigma_arcsec``, the real frames' residual), and no paper value is shown
beside a scene that is not the paper's.
"""

from __future__ import annotations

import io
import json
from contextlib import redirect_stderr, redirect_stdout

from startrack.cli import main

SCENE = """
[scene]
name = "user-camera"
[camera]
width_px = 512
height_px = 384
focal_length_px = 1600.0
[sensor]
exposure_s = 1.0
gain_e_per_adu = 2.0
bias_adu = 100.0
read_noise_e = 5.0
[background]
sky_e_per_s = 400.0
[catalog]
mag_limit = 6.0
render_mag_limit = 8.0
[attitude]
mode = "fixed"
ra_deg = [83.8, 280.0, 10.0]
dec_deg = [-5.0, 38.0, 60.0]
roll_deg = [0.0, 40.0, 100.0]
[frames]
count = 3
seed = 2
"""


def _cli(argv) -> tuple[int, str]:
    err = io.StringIO()
    with redirect_stdout(io.StringIO()), redirect_stderr(err):
        rc = main([str(a) for a in argv])
    return rc, err.getvalue()


def test_evaluate_runs_a_fitted_scene(tmp_path):
    (tmp_path / "user.toml").write_text(SCENE)
    assert _cli(["simulate", tmp_path / "user.toml", "-o", tmp_path / "frames", "-q"])[0] == 0
    scene = tmp_path / "twin" / "camera.toml"
    rc, err = _cli(
        ["fit-scene", tmp_path / "frames", "-o", scene, "--camera", tmp_path / "frames" / "nominal.cameramodel", "-q"]
    )
    assert rc == 0, err
    fit = json.loads(scene.with_name("camera.fit.json").read_text())
    sigma = fit["estimates"]["centroid_noise.sigma_arcsec"]
    assert sigma["status"] == "measured" and 0.1 < sigma["value"] < 60.0  # ~0.05-0.3 px at 129″/px
    out = tmp_path / "eval"
    argv = ["evaluate", scene, "--runs", "3", "--level", "both", "--no-peers", "--algorithms", "pyramid,auto"]
    rc, err = _cli([*argv, "--no-figures", "-q", "-o", out])
    assert rc == 0, err
    res = json.loads((out / "results.json").read_text())
    (test,) = res["tests"]
    assert test["number"] == 1 and not test["paper"]
    assert abs(test["centroid_sigma_arcsec"] - sigma["value"]) < 1e-6
    # the star-ID assumes the σ with which the solver identified the frames (its default from the plate scale)
    assumed_sigma = fit["estimates"]["identify.assumed_sigma_arcsec"]["value"]
    assert abs(test["assumed_sigma_arcsec"] - assumed_sigma) < 1e-6 and assumed_sigma > 0
    rows = [r for r in res["summary"] if r["test"] == 1 and r["table"] == "3"]
    assert {(r["level"], r["algorithm"]) for r in rows} == {
        (lv, a) for lv in ("vectors", "images") for a in ("pyramid", "auto")
    }
    assert all(r["runs"] == 3 and r["paper"] is None for r in rows)
    images = [r for r in rows if r["level"] == "images"]
    assert all(r["completed"] >= 2 and r["wrong_ids"] == 0 for r in images)  # the user's camera identifies
    md = (out / "results.md").read_text()
    assert "camera twin of 3 identified real frame(s)" in md and "(100.0)" not in md


def test_vector_level_spikes_take_the_scenes_magnitude_range():
    """A fitted scene states its false stars' magnitudes (``[false_stars] mag_min``/``mag_max``): the vector
    level draws them there; without ``mag_max`` (the paper's scenes) over the catalogue's range, as before."""
    import numpy as np

    from startrack.render.vectors import observe_scene_vectors
    from startrack.scene import parse_scene

    base = SCENE + "[false_stars]\nmax_count = 200\n"
    R = np.eye(3)
    twin = parse_scene(base + "mag_min = 7.0\nmag_max = 8.5\n", "twin")
    paper = parse_scene(base, "paper-like")
    cat = paper.load_catalog()
    for scene, lo, hi in ((twin, 7.0, 8.5), (paper, float(cat.mag.min()), cat.mag_limit)):
        obs = [observe_scene_vectors(scene, R, np.random.default_rng(s), catalog=cat) for s in range(5)]
        mags = np.concatenate([o.mag for o in obs])
        spikes = np.concatenate([o.hip < 0 for o in obs])
        assert spikes.sum() > 100
        assert mags[spikes].min() >= lo and mags[spikes].max() <= hi
        assert mags[spikes].max() - mags[spikes].min() > 0.8 * (hi - lo)
