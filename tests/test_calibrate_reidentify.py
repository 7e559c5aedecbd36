"""A calibration never makes identification worse silently (startrack.app.reidentify, calibrate --force).

Simulated demo frames (the nominal camera 2 % off in f): the actual camera identifies them at least as
well as the nominal one, with a smaller reprojection RMS; a camera 3 % off the other way is worse, and
``startrack calibrate`` then writes nothing (exit 1) unless ``--force``.
"""

import json
from pathlib import Path

import pytest

from startrack.app.calibrate_folder import list_images
from startrack.app.solver import Solver, SolverConfig
from startrack.camera import Camera
from startrack.cli import main


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "frames"
    scene = Path(__file__).resolve().parents[1] / "scenes" / "demo.toml"
    assert main(["simulate", str(scene), "-o", str(out), "--frames", "3", "--seed", "1", "--quiet"]) == 0
    nominal = Camera.read(out / "nominal.cameramodel")
    solver = Solver(nominal, SolverConfig())
    results = [solver.identify_image(p, name=p.name) for p in list_images(out)]
    assert all(r.ok for r in results)
    return out, solver, results


def _bad(camera: Camera) -> Camera:
    """The actual camera with f 3 % short: worse than the nominal (2 % long)."""
    return camera.with_pinhole_terms(0.97 * camera.focal_length_px, camera.cx_px, camera.cy_px)


def test_actual_camera_is_not_worse(demo):
    from startrack.app.reidentify import compare_reidentification

    folder, solver, results = demo
    actual = Camera.read(folder / "actual.cameramodel")
    check = compare_reidentification(solver, actual, results)
    assert not check.worse and check.reasons == []
    for method in ("pyramid", "auto"):
        assert check.identified("calibrated", method) >= check.identified("nominal", method)
    assert check.identified("calibrated", "pyramid") == 3
    # the nominal f is 2 % off: ~5 px at the edges; the actual camera leaves the centroid noise
    assert check.common_stars >= 60
    assert check.rms_calibrated_px < 0.1 < 1.0 < check.rms_nominal_px
    d = check.to_dict()
    assert {(p["camera"], p["method"]) for p in d["passes"]} == {
        ("nominal", "auto"),
        ("nominal", "pyramid"),
        ("calibrated", "pyramid"),
        ("calibrated", "auto"),
    }
    assert json.dumps(d)  # plain data


def test_a_worse_camera_is_flagged(demo):
    from startrack.app.reidentify import compare_reidentification

    folder, solver, results = demo
    bad = _bad(Camera.read(folder / "actual.cameramodel"))
    check = compare_reidentification(solver, bad, results)
    assert check.worse
    assert check.rms_calibrated_px > 1.05 * check.rms_nominal_px or any("identifies" in r for r in check.reasons)
    with pytest.raises(ValueError):
        compare_reidentification(solver, bad, results, rms_tolerance=-1)


@pytest.fixture
def worse_calibration(monkeypatch):
    """``calibrate`` compares a 3 %-short camera with the nominal one in place of its calibrated camera."""
    import startrack.app.reidentify as mod

    real = mod.compare_reidentification

    def fake(solver, calibrated, results, **kw):
        return real(solver, _bad(calibrated), results, **kw)

    monkeypatch.setattr(mod, "compare_reidentification", fake)


def test_calibrate_refuses_a_worse_camera_unless_forced(demo, tmp_path, capsys, worse_calibration):
    folder = demo[0]
    out, rep = tmp_path / "c.cameramodel", tmp_path / "r.json"
    assert main(["calibrate", str(folder), "-o", str(out), "--report", str(rep), "-q"]) == 1
    err = capsys.readouterr().err
    assert not out.exists()
    assert "worse than the nominal one" in err and "--force" in err
    report = json.loads(rep.read_text())
    assert report["written"] is False and report["reidentification"]["worse"] is True
    assert main(["calibrate", str(folder), "-o", str(out), "--report", str(rep), "-q", "--force"]) == 0
    report = json.loads(rep.read_text())
    assert report["written"] is True and out.exists()
    assert any("--force" in w for w in report["warnings"])
    assert "WARNING" in out.read_text().split("{")[0]  # in the model's note (comment lines)


def test_calibrate_writes_a_better_camera_and_reports_the_comparison(demo, tmp_path, capsys):
    folder = demo[0]
    out = tmp_path / "c.cameramodel"
    assert main(["calibrate", str(folder), "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "the default method (auto) identifies 3/3 with the nominal camera, 3/3 with the calibrated one" in text
    report = json.loads((tmp_path / "report.json").read_text())
    re = report["reidentification"]
    assert re["worse"] is False and re["rms_calibrated_px"] < re["rms_nominal_px"]
    assert report["identified_after"]["pyramid"] == 3
