"""``startrack evaluate --rrd FILE`` / ``--rerun``: the evaluation in rerun (startrack.app.evaluate.recording)."""

import json
import warnings

import numpy as np

from startrack.app import viz
from startrack.app.evaluate import recording
from startrack.app.truth import MATCH_RADIUS_PX, nearest_true_hip
from startrack.cli import main

TINY = ["paper/test1", "--runs", "2", "--algorithms", "pyramid,auto", "--sweep-test", "0", "--no-figures", "-q"]


def _entities(path) -> set | None:
    """The entity paths of an .rrd file, read back with rerun's own reader (None where this rerun has none)."""
    import rerun as rr

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        for mod in ("recording", "dataframe"):
            load = getattr(getattr(rr, mod, None), "load_recording", None)
            if load is not None:
                rec = load(str(path))
                return {str(c.entity_path) for c in rec.schema().component_columns()}
    return None


def test_rrd_is_a_recording_of_the_summary_and_first_runs(tmp_path, monkeypatch, capsys):
    logged = []
    real = viz.log_sample_identification

    def spy(v, prefix, catalogue_px, catalogue_hip, observed_px, hip, true_hip):
        logged.append((prefix, np.array(hip), np.array(true_hip)))
        real(v, prefix, catalogue_px, catalogue_hip, observed_px, hip, true_hip)

    monkeypatch.setattr(viz, "log_sample_identification", spy)
    out, rrd = tmp_path / "out", tmp_path / "eval.rrd"
    assert main(["evaluate", *TINY, "-o", str(out), "--rrd", str(rrd)]) == 0
    assert f"recording {rrd}" in capsys.readouterr().err
    data = rrd.read_bytes()
    assert len(data) > 1000 and data[:3] == b"RRF"  # rerun's RRD magic ("RRF2" in 0.23)
    entities = _entities(rrd)
    if entities is not None:
        for name in (
            "/evaluate/vectors/pyramid/n_id_pct",
            "/evaluate/vectors/auto/attitude_error_median_arcsec",
            "/evaluate/vectors/test1/bars/n_id_pct",
            "/evaluate/vectors/test1/pyramid/attitude_error_histogram",
            "/evaluate/vectors/test1/summary",
            "/evaluate/vectors/test1/run0/pyramid/catalogue",
            "/evaluate/vectors/test1/run0/auto/identified",
        ):
            assert name in entities, name
    # the sample frames are the records' run 0, identified again: the same counts as results.json
    records = json.loads((out / "results.json").read_text())["records"]
    assert [p for p, *_ in logged] == [f"evaluate/vectors/test1/run0/{a}" for a in ("pyramid", "auto")]
    for prefix, hip, true_hip in logged:
        alg = prefix.rsplit("/", 1)[1]
        (rec,) = [r for r in records if r["run"] == 0 and r["algorithm"] == alg and r["level"] == "vectors"]
        assert rec["n_identified"] == np.count_nonzero(hip >= 0) > 0
        assert rec["n_correct"] == np.count_nonzero((hip >= 0) & (hip == true_hip))


def test_rrd_that_is_an_output_or_input_is_refused(tmp_path, capsys):
    out = tmp_path / "out"
    scene = tmp_path / "test1.toml"
    from startrack.scene import load_scene

    scene.write_text(load_scene("paper/test1").to_toml())
    for target in (out / "results.json", out / "results.md", scene):
        rc = main(["evaluate", str(scene), *TINY[1:], "-o", str(out), "--rrd", str(target)])
        err = capsys.readouterr().err
        assert rc == 2 and "would overwrite the" in err, err
    assert not (out / "results.json").exists()  # refused before any work


def test_rerun_viewer_failure_is_reported_before_any_work(tmp_path, monkeypatch, capsys):
    def no_viewer(port):
        raise RuntimeError("the viewer exited with status 1: no display")

    monkeypatch.setattr(viz, "_spawn_viewer", no_viewer)
    rc = main(["evaluate", *TINY, "-o", str(tmp_path / "out"), "--rerun"])
    err = capsys.readouterr().err
    assert rc == 2 and "could not start the rerun viewer" in err and "no display" in err
    assert not (tmp_path / "out" / "results.json").exists()


def test_error_histogram_counts_by_brute_force():
    rng = np.random.default_rng(4)
    errors = list(10 ** rng.uniform(-2, 7, 500)) + [None, float("nan")]
    counts = recording.error_histogram(errors)
    edges = recording.HISTOGRAM_EDGES_LOG10_ARCSEC
    lg = np.log10([e for e in errors if e is not None and np.isfinite(e)])
    expect = [np.count_nonzero((lg >= lo) & (lg < hi)) for lo, hi in zip(edges[:-1], edges[1:])]
    expect[0] += np.count_nonzero(lg < edges[0])  # out of range: into the end bins
    expect[-1] += np.count_nonzero(lg >= edges[-1])
    assert counts.tolist() == expect and counts.sum() == 500


def test_nearest_true_hip_by_brute_force():
    rng = np.random.default_rng(2)
    stars = rng.uniform(0, 100, (40, 2))
    hip = np.arange(1000, 1040)
    q = np.vstack([stars[:10] + rng.normal(0, 0.3, (10, 2)), rng.uniform(0, 100, (30, 2))])
    got = nearest_true_hip(q, stars, hip)
    d = np.linalg.norm(q[:, None, :] - stars[None, :, :], axis=2)
    expect = np.where(d.min(axis=1) <= MATCH_RADIUS_PX, hip[d.argmin(axis=1)], -1)
    assert np.array_equal(got, expect) and np.all(got[:10] == hip[:10])
    assert nearest_true_hip(q, np.zeros((0, 2)), []).tolist() == [-1] * len(q)


def test_image_level_sample_has_the_image(tmp_path):
    rrd = tmp_path / "e.rrd"
    args = ["evaluate", "paper/test1", "--runs", "1", "--level", "images", "--no-peers", "--algorithms", "pyramid"]
    assert main([*args, "--sweep-test", "0", "--no-figures", "-q", "-o", str(tmp_path / "o"), "--rrd", str(rrd)]) == 0
    entities = _entities(rrd)
    if entities is not None:
        assert {"/evaluate/images/test1/run0/image", "/evaluate/images/test1/run0/image/pyramid/identified"} <= entities
