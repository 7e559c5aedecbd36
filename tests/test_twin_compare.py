"""The twin's frames against the real ones (startrack.app.twin.compare): stars where the real frame has them,
the real frame's own sky level.

"Real" frames are rendered by a camera whose principal point is 6, -4 px off the nominal one; the
solver, given the nominal camera, fits the offset inside each frame, so its attitude refers to that
fitted camera. The twin scene has the nominal camera: rendered at the solver's attitude every star
would shift by ~7 px; at the attitude refitted to the twin's camera (``twin_sources``) the twin's
stars must fall within 0.5 px of the real frame's identified centroids. Frames at two sky levels
replayed with their own ``sky_e_per_s`` must show the real background pair by pair (2 %); a fit
report (``SCENE.fit.json``) gives ``--attitudes-from`` each frame's attitude, exposure and sky.
"""

from __future__ import annotations

import io
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np
import pytest

from startrack.cli import main

SCENE = """
[camera]
width_px = 512
height_px = 384
focal_length_px = 2000.0
[sensor]
exposure_s = 1.0
gain_e_per_adu = 2.0
bias_adu = 100.0
[background]
sky_e_per_s = {sky}
[catalog]
mag_limit = 6.5
render_mag_limit = 8.5
[attitude]
mode = "fixed"
ra_deg = [83.8, 280.0]
dec_deg = [-5.0, 38.0]
roll_deg = [0.0, 40.0]
[frames]
count = 2
seed = {seed}
"""
OFFSET = "[perturbation]\ndelta_x_px = 6.0\ndelta_y_px = -4.0\n"
SKY = (150.0, 900.0)


def _simulate(scene, out):
    with redirect_stdout(io.StringIO()), redirect_stderr(io.StringIO()):
        assert main(["simulate", str(scene), "-o", str(out), "-q"]) == 0


@pytest.fixture(scope="module")
def measured(tmp_path_factory):
    """Four 'real' frames (two at each sky level) measured with the nominal camera, and the twin scene."""
    from startrack.app.solver import Solver, SolverConfig
    from startrack.app.twin.measure import measure_frame
    from startrack.scene import load_scene

    root = tmp_path_factory.mktemp("twin-compare")
    frames, skies = [], []
    for k, sky in enumerate(SKY):
        (root / f"real{k}.toml").write_text(SCENE.format(sky=sky, seed=k + 1) + OFFSET)
        _simulate(root / f"real{k}.toml", root / f"real{k}")
        frames += sorted((root / f"real{k}").glob("frame_*.png"))
        skies += [sky, sky]
    (root / "twin.toml").write_text(SCENE.format(sky=500.0, seed=9))
    twin = load_scene(root / "twin.toml")
    solver = Solver(twin.nominal_camera(), SolverConfig())
    fms = [measure_frame(solver, p) for p in frames]
    assert all(f.identified for f in fms)
    return root, twin, fms, skies


def _replay(twin, fms, skies, out):
    from startrack.app.twin.compare import twin_sources
    from startrack.app.twin.replay import replay

    return replay(twin, twin_sources(twin, fms, [1.0] * len(fms), skies), out)


def test_twin_stars_land_on_the_real_frames_identified_centroids(measured, tmp_path):
    root, twin, fms, skies = measured
    result = _replay(twin, fms, skies, tmp_path / "twin")
    cam = twin.actual_camera()
    for f, rf in zip(fms, result.frames):
        px, r_icrs, hip = f.result.matched()
        rendered = {s["hip"]: (s["x"], s["y"]) for s in rf.truth["stars"]}
        common = [i for i, h in enumerate(hip) if int(h) in rendered]
        assert len(common) >= 0.9 * len(hip) and len(common) >= 20
        twin_px = np.array([rendered[int(hip[i])] for i in common])
        d = np.hypot(*(twin_px - px[common]).T)
        assert np.median(d) < 0.5, (f.name, np.median(d))
        # the solver's own attitude, through the twin's camera, would put them ~7 px off (the test can fail)
        shifted = cam.project(r_icrs @ np.asarray(f.identified_R_cam_icrs).T)
        assert np.median(np.hypot(*(shifted - px).T)) > 3.0
        assert rf.truth["source_identification"]["refitted_to_scene_camera"]


def test_each_twin_frame_has_its_real_frames_sky(measured, tmp_path):
    from startrack.centroid import extract_centroids
    from startrack.frames import read_image

    root, twin, fms, skies = measured
    own = _replay(twin, fms, skies, tmp_path / "own")
    one = _replay(twin, fms, None, tmp_path / "one")
    for f, sky, a, b in zip(fms, skies, own.frames, one.frames):
        real = float(f.result.centroids.background_adu)
        assert a.truth["sky_e_per_s"] == sky and b.truth["sky_e_per_s"] == 500.0
        bg_own = float(extract_centroids(read_image(a.image_path)).background_adu)
        bg_one = float(extract_centroids(read_image(b.image_path)).background_adu)
        assert abs(bg_own / real - 1) < 0.02, (f.name, bg_own, real)
        assert abs(bg_one / real - 1) > 0.3  # one sky level for all frames misses every one of them


def test_a_fit_report_gives_each_frame_its_attitude_exposure_and_sky(measured, tmp_path):
    import json

    from startrack.app.twin.compare import twin_sources
    from startrack.app.twin.replay_sources import attitude_sources

    root, twin, fms, skies = measured
    ref = twin_sources(twin, fms, [1.0] * len(fms), skies)
    rows = [
        {
            "name": f.name,
            "identified": True,
            "R_cam_icrs": s.R_cam_icrs.tolist() if k else None,  # the first row as an older report: no attitude
            "exposure_s": 0.5 + k,
            "sky_e_per_s": sky,
            "identified_stars": f.n_identified,
        }
        for k, (f, s, sky) in enumerate(zip(fms, ref, skies))
    ]
    rows = [dict(r, name=f"{Path(f.path).parent.name}/{f.name}") for r, f in zip(rows, fms)]  # under the folder
    rows.append({"name": "gone.png", "identified": False, "reason": "too few stars"})
    report = tmp_path / "twin.fit.json"
    report.write_text(json.dumps({"format": "startrack.fit-scene/1", "folder": str(root), "frames": rows}))
    sources, mode = attitude_sources(twin, report)
    assert mode == "fit-json" and len(sources) == len(fms) + 1
    assert [s.sky_e_per_s for s in sources[:-1]] == skies
    assert [s.exposure_s for s in sources[:-1]] == [0.5 + k for k in range(len(fms))]
    assert not sources[-1].ok and "too few stars" in sources[-1].reason
    for s, r in zip(sources[:-1], ref):
        assert s.ok and np.allclose(s.R_cam_icrs, r.R_cam_icrs, atol=1e-9)
    assert sources[0].attitude_source == "identified" and sources[1].attitude_source == "fit-json"


def test_read_noise_brings_the_median_noise_ratio_to_one():
    from startrack.app.twin.matching import read_noise_for_ratio

    rng = np.random.default_rng(4)
    real = rng.uniform(2.0, 10.0, 9)
    rest = rng.uniform(0.5, 2.0, 9) ** 2  # ADU²: what is not read noise in the twin's variance
    g, r0 = 1.7, 3.0
    sim = np.sqrt(rest + (r0 / g) ** 2)
    r = read_noise_for_ratio(sim, real, r0, g)
    assert abs(np.median(np.sqrt(rest + (r / g) ** 2) / real) - 1) < 1e-6
    # brute force over a grid: the smallest read noise whose median ratio reaches 1
    grid = np.linspace(0, 60, 60001)
    med = np.median(np.sqrt(rest + (grid[:, None] / g) ** 2) / real, axis=1)
    assert abs(grid[np.argmax(med >= 1)] - r) < 2e-3
    assert read_noise_for_ratio(real * 1.5, real, r0, g) == 0.0  # noisier already: no read noise left to take
    # clipped at 0 (the measured noise below the read noise itself): the noise scales with the read noise
    r = read_noise_for_ratio([0.29, 0.29, 0.29], [0.33, 0.33, 0.33], 0.408, 1.0)
    assert abs(r - 0.408 * 0.33 / 0.29) < 1e-6
