"""The Python API (startrack/api.py, docs/api.md): the same answers as the commands, option routing, bad input,
a cheap ``import startrack``, and the examples of docs/api.md run as doctests."""

import doctest
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from _helpers import first_difference

import startrack
from startrack import api

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("numpy", "scipy", "numba", "llvmlite", "mrcal", "cv2")
CLI = "import sys; from startrack.cli import main; sys.exit(main(sys.argv[1:]))"


def _cli(*argv: str) -> str:
    """stdout of ``startrack ARGV...`` run in a fresh interpreter (no state shared with the API's cache)."""
    out = subprocess.run([sys.executable, "-c", CLI, *argv], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    return out.stdout


def _comparable(d: dict) -> dict:
    """An identify JSON object without its wall-clock timings, through JSON like the CLI's."""
    return {k: v for k, v in json.loads(json.dumps(d)).items() if k != "timings_ms"}


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """One frame of the packaged demo scene, written to a folder."""
    folder = tmp_path_factory.mktemp("demo")
    return startrack.simulate("demo", output=folder, frames=1, seed=5)


def test_identify_image_equals_the_cli_json(demo):
    path = demo.image_paths[0]
    cli = json.loads(_cli("identify", str(path), "--json"))
    assert len(cli) == 1 and cli[0]["status"] == "identified"
    res = startrack.identify_image(str(path))  # camera: nominal.cameramodel beside the image, as the CLI
    assert res.ok
    assert first_difference(_comparable(res.to_dict()), _comparable(cli[0])) is None
    a, ca = res.attitude, cli[0]["attitude"]
    for key in ("ra_deg", "dec_deg", "roll_deg", "center_ra_deg", "center_dec_deg", "sigma_boresight_arcsec"):
        assert getattr(a, key) == pytest.approx(ca[key], rel=1e-6), key
    np.testing.assert_allclose(a.R_cam_icrs, ca["R_cam_icrs"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.quaternion_wxyz, ca["quaternion_wxyz"], rtol=0, atol=1e-12)
    assert [s.hip for s in res.stars] == [s["hip"] for s in cli[0]["stars"] if s["hip"] is not None]
    # and the answer is the truth's: HIP numbers of the rendered stars, boresight within a few arcsec
    truth = demo.frames[0].truth
    true_hip = {s["hip"] for s in truth["stars"]}
    assert res.n_identified >= 20 and all(s.hip in true_hip for s in res.stars)
    R_true = np.array(truth["R_cam_icrs"])
    cos = np.clip((np.trace(R_true @ a.R_cam_icrs.T) - 1) / 2, -1, 1)
    # the demo camera's axis moved 9.4 px (680″): one frame recovers it to its stated σ
    err_arcsec = np.degrees(np.arccos(cos)) * 3600
    assert err_arcsec < 200 and err_arcsec < 4 * np.hypot(a.sigma_boresight_arcsec, a.sigma_roll_arcsec)


def test_camera_path_and_object_give_the_same_answer(demo, tmp_path):
    image = demo.frames[0].image
    path = demo.output / "nominal.cameramodel"
    by_path = startrack.identify_image(image, camera=path)
    by_str = startrack.identify_image(image, camera=str(path))
    by_object = startrack.identify_image(image, camera=startrack.Camera.read(path))
    assert by_path.ok
    ref = _comparable(by_object.to_dict())
    assert first_difference(ref, _comparable(by_path.to_dict())) is None
    assert first_difference(ref, _comparable(by_str.to_dict())) is None
    # the demo's nominal camera built in code from its datasheet (scenes/demo.toml [camera]): the file keeps
    # fewer digits of f, so the answer agrees to rounding
    built = startrack.identify_image(image, camera=startrack.Camera.from_mm(50.47, 0.018, 1024, 1024))
    assert [s.hip for s in built.stars] == [s.hip for s in by_path.stars]
    np.testing.assert_allclose(built.attitude.R_cam_icrs, by_path.attitude.R_cam_icrs, atol=1e-9)


def test_solvers_are_cached_per_camera_and_configuration(demo):
    cam = startrack.Camera.read(demo.output / "nominal.cameramodel")
    first = api.get_solver(cam, startrack.SolverConfig(method="pyramid"))
    same = api.get_solver(
        startrack.Camera.read(demo.output / "nominal.cameramodel"), startrack.SolverConfig(method="pyramid")
    )
    assert same is first
    assert api.get_solver(cam, startrack.SolverConfig(method="ndsia")) is not first
    assert (
        api.get_solver(cam.with_pinhole_terms(cam.focal_length_px * 1.01), startrack.SolverConfig(method="pyramid"))
        is not first
    )
    api.clear_cache()
    assert api.get_solver(cam, startrack.SolverConfig(method="pyramid")) is not first


def test_options_go_to_their_owner(demo):
    solver, cent = api.split_options({"method": "pyramid", "max_stars": 12, "k_sigma": 8.0, "refine": "gaussian"})
    assert solver == {"method": "pyramid", "max_stars": 12}
    assert cent == {"k_sigma": 8.0, "refine": "gaussian"}
    image = demo.frames[0].image
    default = startrack.identify_image(image, camera=demo.nominal)
    strict = startrack.identify_image(image, camera=demo.nominal, k_sigma=40.0, method="ndsia")
    assert strict.frame.x_px.size < default.frame.x_px.size  # the centroider got k_sigma
    assert api.get_solver(demo.nominal, startrack.SolverConfig(method="ndsia")).config.method == "ndsia"
    assert strict.method is None or strict.method.startswith("ndsia")  # the solver got method


@pytest.mark.parametrize(
    "func, kwargs, bad",
    [
        ("identify_image", {"k_sgma": 5.0}, "k_sgma"),
        ("identify_image", {"methd": "pyramid", "method": "pyramid"}, "methd"),
        ("identify_centroids", {"k_sigma": 5.0}, "k_sigma"),  # a centroid option has no place there
        ("calibrate_folder", {"refine": "gaussian"}, "refine"),
    ],
)
def test_unknown_option_is_a_type_error_naming_it(demo, func, kwargs, bad):
    args = {
        "identify_image": (demo.frames[0].image,),
        "identify_centroids": ([1.0, 2.0, 3.0], [4.0, 5.0, 6.0]),
        "calibrate_folder": (demo.output,),
    }[func]
    with pytest.raises(TypeError, match=f"'{bad}'"):
        getattr(startrack, func)(*args, camera=demo.nominal, **kwargs)


@pytest.mark.parametrize("camera", [3, 2803.9, {"f": 2803.9}, None])
def test_bad_camera_is_a_type_error(demo, camera):
    with pytest.raises(TypeError, match="camera"):
        startrack.identify_image(demo.frames[0].image, camera=camera)
    with pytest.raises(TypeError, match="camera"):
        startrack.identify_centroids([1.0, 2.0, 3.0], [4.0, 5.0, 6.0], camera=camera)


def test_bad_scene_and_option_values(tmp_path):
    with pytest.raises(TypeError, match="scene"):
        startrack.simulate(42)
    with pytest.raises(FileNotFoundError, match="nosuch"):
        startrack.simulate("nosuch")
    with pytest.raises(ValueError, match="n_sigma"):
        startrack.identify_centroids(
            [1.0, 2.0, 3.0], [4.0, 5.0, 6.0], camera=startrack.Camera.pinhole(1000.0, 64, 64), n_sigma=-1.0
        )
    with pytest.raises(FileNotFoundError):
        startrack.identify_image(tmp_path / "none.png", camera=tmp_path / "none.cameramodel")


def test_simulate_writes_the_cli_folder(tmp_path):
    sim = startrack.simulate("demo", output=tmp_path / "api", frames=1, seed=7)
    _cli("simulate", "demo", "-o", str(tmp_path / "cli"), "--frames", "1", "--seed", "7", "--quiet")
    names = sorted(p.name for p in (tmp_path / "cli").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "api").iterdir())
    for name in names:
        api, cli = (tmp_path / side / name for side in ("api", "cli"))
        if name.endswith(".json"):  # floats to 1e-9 (numpy's SIMD sums differ in the last bit with memory alignment)
            assert first_difference(json.loads(api.read_text()), json.loads(cli.read_text()), rel=1e-9) is None, name
        else:
            assert api.read_bytes() == cli.read_bytes(), name
    unwritten = startrack.simulate(startrack.load_scene("demo"), frames=1, seed=7)
    assert unwritten.output is None and unwritten.image_paths == []
    np.testing.assert_array_equal(unwritten.frames[0].image, sim.frames[0].image)
    written = json.loads((tmp_path / "cli" / "frame_0000.json").read_text())
    truth = json.loads(json.dumps(unwritten.frames[0].truth))  # as JSON holds it (tuples as lists)
    same_keys = {k: v for k, v in written.items() if k in truth}
    assert first_difference(truth, same_keys, rel=1e-9) is None  # floats to 1e-9, as the files above
    assert written["hot_pixels"] and written["stars"]


def test_calibrate_folder_with_a_camera_object(tmp_path):
    sim = startrack.simulate("demo", output=tmp_path / "frames", frames=3, seed=2)
    report = startrack.calibrate_folder(tmp_path / "frames", camera=sim.nominal, output=tmp_path / "cal.cameramodel")
    assert report["written"], report["not_written"]
    fitted = startrack.Camera.read(tmp_path / "cal.cameramodel")
    assert abs(fitted.focal_length_px - sim.actual.focal_length_px) < 0.5
    assert Path(report["report_path"]) == tmp_path / "report.json"


def test_import_startrack_is_cheap():
    code = (
        "import startrack, sys, json\nnames = dir(startrack)\nassert 'identify_image' in names, names\n"
        "assert set(startrack.__all__) <= set(names)\nassert not hasattr(startrack, 'no_such_name')\n"
        "print(json.dumps(sorted(sys.modules)))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    loaded = {m.split(".")[0] for m in json.loads(out.stdout.splitlines()[-1])}
    assert "startrack" in loaded
    assert not loaded & set(HEAVY), sorted(loaded & set(HEAVY))
    # the names load on first use
    code = "import startrack, sys\nf = startrack.identify_image\nprint('startrack.api' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"


def test_exports_are_the_library_objects():
    from startrack.app.solver import SolverConfig
    from startrack.camera import Camera
    from startrack.scene import Scene, load_scene

    assert startrack.Camera is Camera and startrack.Scene is Scene and startrack.load_scene is load_scene
    assert startrack.SolverConfig is SolverConfig
    for name in startrack.__all__:
        assert getattr(startrack, name) is not None


def test_docs_api_examples(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # the examples' mkdtemp() lands in tmp_path
    result = doctest.testfile(
        str(ROOT / "docs" / "api.md"),
        module_relative=False,
        optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE,
    )
    assert result.attempted > 20
    assert result.failed == 0


def test_simulate_writes_the_scenes_output_format(tmp_path):
    """``[output] file_format`` reaches the API's files as it reaches the CLI's (FITS with the exposure card)."""
    from astropy.io import fits

    text = (ROOT / "scenes" / "demo.toml").read_text().replace("count = 10", "count = 1")
    scene = tmp_path / "fits.toml"
    scene.write_text(text + '\n[output]\nfile_format = "fits"\n')
    sim = startrack.simulate(str(scene), output=tmp_path / "out")
    (path,) = sim.image_paths
    assert path.suffix in (".fits", ".fit")
    with fits.open(path) as hdul:
        assert hdul[0].header["EXPTIME"] == pytest.approx(sim.scene.sensor.exposure_s)
        np.testing.assert_array_equal(hdul[0].data, sim.frames[0].image)
