"""rerun logging helpers: a saved recording holds what was logged, where it was logged; disabled is a no-op."""

import numpy as np
import pytest

from startrack.app import viz
from startrack.attitude import R_from_radec_roll

rr = pytest.importorskip("rerun")


def _column(rec, entity):
    view = rec.view(index=viz.FRAME_TIMELINE, contents=entity)
    return view.select().read_all()


def test_recording_round_trip(tmp_path):
    path = tmp_path / "t.rrd"
    v = viz.init("startrack test", rrd=path)
    assert v.enabled
    img = np.arange(64 * 48, dtype=np.uint16).reshape(48, 64) * 7
    for i in range(3):
        v.set_frame(i)
        v.log_image("frame/image", img)
        v.log_points(
            "frame/image/stars", [[10.0, 20.0], [30.0, 5.0]], labels=["HIP 1", "HIP 2"], colors=[0, 255, 0], radii=3.0
        )
        v.log_attitude("frame/attitude", R_from_radec_roll(10.0 * i, 20.0, 30.0))
    v.close()
    assert path.stat().st_size > img.nbytes * 3  # three uncompressed images at least

    rec = rr.dataframe.load_recording(str(path))
    paths = {c.entity_path for c in rec.schema().component_columns()}
    assert {"/frame/image", "/frame/image/stars", "/frame/attitude/text", "/frame/attitude/ra_deg"} <= paths
    t = _column(rec, "/frame/image/stars")
    assert t.num_rows == 3
    pos_col = [c for c in t.column_names if "Position2D" in c or "positions" in c.lower()][0]
    pos = np.array(t.column(pos_col)[0].as_py())
    # startrack pixel (0, 0) is the centre of the top-left pixel; rerun's is at (0.5, 0.5)
    np.testing.assert_allclose(pos, [[10.5, 20.5], [30.5, 5.5]])
    ra = _column(rec, "/frame/attitude/ra_deg")
    ra_col = [c for c in ra.column_names if "Scalar" in c or "scalars" in c.lower()][0]
    vals = [np.ravel(x.as_py())[0] for x in ra.column(ra_col)]
    np.testing.assert_allclose(vals, [0.0, 10.0, 20.0], atol=1e-9)


def test_disabled_viz_is_a_no_op(tmp_path):
    v = viz.init("nothing")
    assert not v.enabled
    v.set_frame(1)
    v.log_image("a", np.zeros((4, 4), np.uint16))
    v.log_points("b", [[1, 2]], labels=["x"])
    v.log_attitude("c", np.eye(3))
    v.log_scalar("d", 1.0)
    v.close()
    assert list(tmp_path.iterdir()) == []


def test_from_args_reads_the_cli_options(tmp_path):
    class A:
        rrd = str(tmp_path / "sub" / "x.rrd")
        rerun = False

    with viz.from_args(A(), "t") as v:
        assert v.enabled and v.rrd_path == tmp_path / "sub" / "x.rrd"
        v.log_text("note", "hello")
    assert (tmp_path / "sub" / "x.rrd").is_file()

    class B:
        rrd = None
        rerun = False

    assert not viz.from_args(B(), "t").enabled


def test_identification_residuals_are_drawn_through_the_fitted_camera(tmp_path):
    """After an in-frame camera fit, the logged residual arrows are the JSON's residuals (not the nominal camera's)."""
    from startrack.app.output import frame_result_to_dict
    from startrack.app.solver import Solver, SolverConfig
    from startrack.camera import Camera
    from startrack.render.vectors import observe_vectors

    nominal = Camera.pinhole(2803.9, 1024, 1024)
    actual = Camera.pinhole(2803.9 * 1.02, 1024, 1024, cx_px=521.74, cy_px=501.26)  # Test 7's drift
    solver = Solver(nominal, SolverConfig(sigma_arcsec=10.0, mag_limit=5.1))
    rng = np.random.default_rng(7)
    obs = observe_vectors(solver.catalog, R_from_radec_roll(83.8, -5.4, 20.0), nominal, actual, 10.0, rng)
    res = solver.identify_centroids(obs.px[:, 0], obs.px[:, 1])
    assert res.ok and res.identification.camera_fit is not None, res.identification.reason
    d = frame_result_to_dict(res)
    fit = d["camera_fit"]
    path = tmp_path / "id.rrd"
    gain = 100.0
    with viz.init("t", rrd=path) as v:
        viz.log_identification(v, 0, res, residual_gain=gain)
    rec = rr.dataframe.load_recording(str(path))
    t = _column(rec, f"/identify/image/residuals_x{gain:g}")
    col = [c for c in t.column_names if "Vector2D" in c or "vectors" in c.lower()][0]
    arrows_px = np.array(t.column(col)[0].as_py()) / gain
    # the JSON's residuals: catalogue stars through the fitted camera, minus the centroids
    cam = nominal.with_pinhole_terms(fit["focal_length_px"], fit["cx_px"], fit["cy_px"])
    R = np.array(d["attitude"]["R_cam_icrs"])
    ids = [s for s in d["stars"] if s["hip"] is not None]
    r = res.catalog.vectors_of(np.array([s["hip"] for s in ids]))
    expected = cam.project(r @ R.T) - np.array([[s["x"], s["y"]] for s in ids])
    np.testing.assert_allclose(arrows_px, expected, atol=1e-6)
    assert np.sqrt(np.mean(np.sum(arrows_px**2, axis=1))) < 0.5  # the nominal camera's would be 10-40 px


def test_identification_logs_the_camera_on_the_sky(tmp_path):
    from startrack.app.solver import Solver, SolverConfig
    from startrack.camera import Camera
    from startrack.render.vectors import observe_vectors

    cam = Camera.pinhole(2803.9, 1024, 1024)
    solver = Solver(cam, SolverConfig(sigma_arcsec=10.0, mag_limit=5.1))
    obs = observe_vectors(solver.catalog, R_from_radec_roll(83.8, -5.4, 20.0), cam, cam, 10.0, np.random.default_rng(1))
    res = solver.identify_centroids(obs.px[:, 0], obs.px[:, 1])
    assert res.ok
    path = tmp_path / "sky.rrd"
    with viz.init("t", rrd=path) as v:
        viz.log_identification(v, 0, res)
    rec = rr.dataframe.load_recording(str(path))
    paths = {c.entity_path for c in rec.schema().component_columns()}
    assert {"/sky/stars", "/sky/identified", "/sky/camera"} <= paths
    t = _column(rec, "/sky/identified")
    col = [c for c in t.column_names if "Position3D" in c or "positions" in c.lower()][0]
    pts = np.array(t.column(col)[0].as_py())
    assert pts.shape == (res.identification.n_identified, 3)
    assert np.allclose(np.linalg.norm(pts, axis=1), 1.0, atol=1e-6)
    # every identified star is within the field of view of the logged boresight
    assert np.all(pts @ res.identification.R_cam_icrs[2] > np.cos(np.radians(15.0)))
