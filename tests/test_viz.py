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
    img = (np.arange(64 * 48, dtype=np.uint16).reshape(48, 64) * 7)
    for i in range(3):
        v.set_frame(i)
        v.log_image("frame/image", img)
        v.log_points("frame/image/stars", [[10.0, 20.0], [30.0, 5.0]], labels=["HIP 1", "HIP 2"],
                     colors=[0, 255, 0], radii=3.0)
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
