"""End to end: simulate -> centroid -> identify, scored against the renderer's truth."""

import json

import numpy as np
import pytest

from startrack.app.solver import Solver, SolverConfig, default_mag_limit
from startrack.app.truth import score_against_truth
from startrack.cli import main
from startrack.render import Renderer
from startrack.scene import load_scene


def _score(res, truth):
    return score_against_truth(res.x_px, res.y_px, res.identification.hip, truth)


@pytest.fixture(scope="module")
def test1_frames():
    scene = load_scene("paper/test1").with_frames(count=6, seed=11)
    r = Renderer(scene)
    return scene, [r.render_index(i) for i in range(6)]


def test_paper_test1_images_precision_and_recall(test1_frames):
    scene, frames = test1_frames
    solver = Solver(scene.nominal_camera(), SolverConfig(mag_limit=scene.catalog.mag_limit, sigma_arcsec=10.0))
    n_truth = n_correct = 0
    for fr in frames:
        res = solver.identify_image(fr.image)
        assert res.ok, res.identification.reason
        s = _score(res, fr.truth)
        assert s["wrong"] == 0
        n_truth += s["detected_truth"]
        n_correct += s["correct"]
        assert (
            np.degrees(
                np.arccos(
                    np.clip(
                        (np.trace(res.identification.R_cam_icrs @ np.array(fr.truth["R_cam_icrs"]).T) - 1) / 2, -1, 1
                    )
                )
            )
            < 0.01
        )
    assert n_correct >= 0.9 * n_truth


def test_noise_only_and_spike_only_images_fail(test1_frames):
    scene, _ = test1_frames
    rng = np.random.default_rng(3)
    solver = Solver(scene.nominal_camera(), SolverConfig(mag_limit=scene.catalog.mag_limit, sigma_arcsec=10.0))
    noise = rng.normal(1000, 10, (1024, 1024)).clip(0).astype(np.uint16)
    assert not solver.identify_image(noise).ok
    # only false stars: random sharp blobs
    img = noise.copy()
    yy, xx = np.mgrid[-3:4, -3:4]
    for x, y in rng.uniform(20, 1000, (12, 2)).astype(int):
        img[y - 3 : y + 4, x - 3 : x + 4] += (20000 * np.exp(-(xx**2 + yy**2) / 2)).astype(np.uint16)
    res = solver.identify_image(img)
    assert not res.ok and res.identification.R_cam_icrs is None


def test_identify_cli_on_simulate_folder_and_centroid_list(tmp_path, capsys):
    out = tmp_path / "sim"
    assert main(["simulate", "paper/test1", "-o", str(out), "--frames", "2", "--seed", "5", "--quiet"]) == 0
    capsys.readouterr()
    imgs = sorted(str(p) for p in out.glob("frame_*.png"))
    assert main(["identify", *imgs, "--json", "--mag-limit", "5.1", "--sigma-arcsec", "10"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert [d["image"] for d in data] == imgs
    for d in data:
        assert d["status"] == "identified" and d["method"] == "pyramid"
        assert {"R_cam_icrs", "quaternion_wxyz", "ra_deg", "dec_deg", "roll_deg"} <= set(d["attitude"])
        truth = json.loads((out / (d["image"].rsplit("/", 1)[1][:-4] + ".json")).read_text())
        assert abs(d["attitude"]["ra_deg"] - truth["ra_deg"]) * np.cos(np.radians(truth["dec_deg"])) < 0.01
        assert all({"x", "y", "flux", "hip"} <= set(s) for s in d["stars"])
        assert {"centroid", "identify", "total"} <= set(d["timings_ms"])
    # the same stars as a centroid list
    stars = [{"x": s["x"], "y": s["y"], "flux": s["flux"]} for s in data[0]["stars"]]
    cl = tmp_path / "stars.json"
    cl.write_text(json.dumps(stars))
    assert (
        main(
            [
                "identify",
                "--centroids",
                str(cl),
                "--camera",
                str(out / "nominal.cameramodel"),
                "--json",
                "--mag-limit",
                "5.1",
                "--sigma-arcsec",
                "10",
            ]
        )
        == 0
    )
    d2 = json.loads(capsys.readouterr().out)[0]
    assert [s["hip"] for s in d2["stars"]] == [s["hip"] for s in data[0]["stars"]]


def test_identify_cli_bad_input(tmp_path, capsys):
    cam = tmp_path / "c.cameramodel"
    assert main(["camera", "--focal-px", "2803.9", "--size", "1024x1024", "-o", str(cam)]) == 0
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"not a png")
    cl = tmp_path / "c.json"
    cl.write_text(json.dumps([{"x": 1.0}]))
    capsys.readouterr()
    assert main(["identify", str(bad), "--camera", str(cam)]) == 1
    assert "broken.png" in capsys.readouterr().err
    assert main(["identify", "--centroids", str(cl), "--camera", str(cam)]) == 1
    assert "'x' and 'y'" in capsys.readouterr().err
    assert main(["identify", str(bad)]) == 2  # no camera anywhere
    assert "--camera" in capsys.readouterr().err


def test_default_mag_limit_scales_with_fov():
    from startrack.camera import Camera

    wide = default_mag_limit(Camera.from_mm(50.47, 0.018, 1024, 1024))
    narrow = default_mag_limit(Camera.pinhole(13000.0, 1392, 1040))
    assert 4.5 < wide < 6.0 < narrow


def test_solver_config_bad_input():
    with pytest.raises(ValueError, match="method"):
        SolverConfig(method="magic")
    with pytest.raises(ValueError, match="sigma_arcsec"):
        SolverConfig(sigma_arcsec=-1)


def test_demo_scene_drifted_camera_precision_and_recall():
    """The demo camera is 2 % long and its axis moved: Pyramid alone fails, the chain identifies."""
    scene = load_scene("demo").with_frames(count=4, seed=2)
    r = Renderer(scene)
    solver = Solver(scene.nominal_camera())
    n_truth = n_correct = 0
    for i in range(4):
        fr = r.render_index(i)
        res = solver.identify_image(fr.image)
        assert res.ok, res.identification.reason
        assert res.identification.method != "pyramid"
        s = _score(res, fr.truth)
        assert s["wrong"] == 0
        n_truth += s["detected_truth"]
        n_correct += s["correct"]
    assert n_correct >= 0.9 * n_truth


def test_epsilon_factor_reaches_the_range_searches(paper_camera):
    """A scene's [identify] epsilon_factor sets ε = factor · σ in Pyramid (through SolverConfig.n_sigma)."""
    from startrack.app.evaluate.state import solver_for
    from startrack.attitude import R_from_radec_roll
    from startrack.render.vectors import observe_vectors

    plain = solver_for(load_scene("paper/test1"), "pyramid")  # cached first: same source and name
    scene = load_scene("paper/test1").with_section("identify", epsilon_factor=4.5)
    solver = solver_for(scene, "pyramid")
    assert solver.config.n_sigma == 4.5 and plain.config.n_sigma == 3.0
    rng = np.random.default_rng(2)
    obs = observe_vectors(solver.catalog, R_from_radec_roll(83.8, -5.4, 20.0), paper_camera, paper_camera, 10.0, rng)
    res = solver.identify_vectors(obs.vectors_cam)
    assert res.ok and res.info["n_sigma"] == 4.5
    with pytest.raises(ValueError, match="n_sigma"):
        SolverConfig(n_sigma=0.0)
