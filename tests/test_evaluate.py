"""startrack.app.evaluate and `startrack evaluate`: small seeded Monte-Carlo runs of the paper's tests."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from _helpers import first_difference, without

from startrack.app import evaluate as ev
from startrack.attitude import attitude_error_deg, random_attitudes
from startrack.cli import main as cli_main
from startrack.render.vectors import observe_scene_vectors

PAPER_DIR = Path(__file__).resolve().parents[1] / "scenes" / "paper"


def _differ(a, b) -> str | None:
    """Where two result lists first differ, timings aside (floats within 1e-6 relative)."""
    drop = ("time_ms", "centroid_ms", "t_avg_ms", "t_median_ms")
    return first_difference(without(a, drop), without(b, drop))


@pytest.fixture(scope="module")
def small_run():
    """Tests 1 and 6, 8 runs, Pyramid + NDSIA at the vector level, with the Table 4 sweep."""
    cases = ev.discover_tests(PAPER_DIR, "1,6")
    cfg = ev.EvalConfig(runs=8, algorithms=("pyramid", "pyramid-paper", "ndsia"), seed=3)
    return cases, cfg, ev.evaluate(cases, cfg, workers=1, progress=False)


def test_discover_paper_tests_folder_and_packaged():
    cases = ev.discover_tests(PAPER_DIR)
    assert [c.number for c in cases] == list(range(1, 9))
    assert all(c.is_paper for c in cases)
    assert cases[7].scene.centroid_noise.sigma_arcsec == 15.0  # Test 8: the larger centroid error
    packaged = ev.discover_tests("scenes/paper/", (3, 7))
    assert [c.number for c in packaged] == [3, 7]
    one = ev.discover_tests(PAPER_DIR / "test4.toml")
    assert [c.number for c in one] == [4]


def test_user_scene_names_are_not_test_numbers(tmp_path):
    """``test<N>.toml`` is Test N; ``feb16.toml`` is not Test 16: other names follow the highest N."""
    text = (PAPER_DIR / "test2.toml").read_text()
    for name in ("test2.toml", "feb16.toml", "esa.toml"):
        (tmp_path / name).write_text(text)
    cases = ev.discover_tests(tmp_path)
    assert {c.scene.source.rsplit("/", 1)[-1]: c.number for c in cases} == {
        "test2.toml": 2,
        "esa.toml": 3,
        "feb16.toml": 4,
    }
    assert [c.number for c in ev.discover_tests(tmp_path / "feb16.toml")] == [1]
    assert [c.number for c in ev.discover_tests(tmp_path / "test2.toml")] == [2]


def test_parse_tests():
    assert ev.parse_tests("1,3,7") == (1, 3, 7)
    assert ev.parse_tests("1-3, 8,2") == (1, 2, 3, 8)
    assert ev.parse_tests("") is None
    for bad in ("1,x", "3-1", "1;2"):
        with pytest.raises(ValueError, match="--tests"):
            ev.parse_tests(bad)


def test_bad_inputs_give_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no_such_folder"):
        ev.discover_tests(tmp_path / "no_such_folder")
    with pytest.raises(FileNotFoundError, match="no scene files"):
        ev.discover_tests(tmp_path)
    with pytest.raises(ValueError, match=r"no test 9 .*found tests 1, 2, 3, 4, 5, 6, 7, 8"):
        ev.discover_tests(PAPER_DIR, "1,9")
    (tmp_path / "test1.toml").write_text("[camera]\nwidth_px = 10\n")
    with pytest.raises(ValueError, match="test1.toml"):
        ev.discover_tests(tmp_path)
    with pytest.raises(ValueError, match="unknown algorithm"):
        ev.EvalConfig(algorithms=("pyramid", "tetra9"))
    with pytest.raises(ValueError, match="runs"):
        ev.EvalConfig(runs=0)
    with pytest.raises(ValueError, match="levels"):
        ev.EvalConfig(levels=("pixels",))


def test_cli_bad_input_exit_code(tmp_path, capsys):
    out = str(tmp_path / "out")
    assert cli_main(["evaluate", str(tmp_path / "missing"), "--runs", "1", "-o", out]) == 2
    assert "missing" in capsys.readouterr().err
    assert cli_main(["evaluate", str(PAPER_DIR), "--runs", "1", "--tests", "one", "-o", out]) == 2
    assert "--tests" in capsys.readouterr().err
    assert cli_main(["evaluate", str(PAPER_DIR), "--runs", "1", "--algorithms", "pyramid,foo", "-o", out]) == 2
    assert "foo" in capsys.readouterr().err
    assert cli_main(["evaluate", str(PAPER_DIR), "--runs", "1", "--false-fields", "-1", "-o", out]) == 2
    assert "--false-fields" in capsys.readouterr().err
    assert not Path(out).exists()


def test_table_shape_and_sane_values(small_run):
    _, cfg, res = small_run
    t3 = res.rows(level="vectors", table="3")
    assert [(r["test"], r["algorithm"]) for r in t3] == [
        (t, a) for t in (1, 6) for a in ("pyramid", "pyramid-paper", "ndsia")
    ]
    assert all(r["runs"] == cfg.runs for r in res.summary)
    p1 = res.rows(level="vectors", table="3", test=1, algorithm="pyramid")[0]
    # Test 1 is the nominal camera: Pyramid identifies (nearly) every run, every one correctly
    assert p1["n_id_pct"] >= 75.0
    assert p1["n_lt3_pct"] == 100.0
    assert p1["precision_pct"] == 100.0 and p1["wrong_ids"] == 0
    assert 0.5 < p1["attitude_error_median_arcsec"] < 60.0  # ~15 stars with 10" noise
    assert p1["paper"] == {"n_id_pct": 100.0, "n_lt3_pct": 100.0, "t_avg_ms": 0.139}
    for r in res.summary:
        assert 0.0 <= r["n_id_pct"] <= 100.0
        assert r["correct_stars"] <= r["identified_stars"] and r["correct_stars"] <= r["true_stars"]
        assert r["t_avg_ms"] > 0
    # Table 4: the sweep's σ = 10" row is Test 6's Pyramid row (same frames, same σ), as in the paper
    t4 = res.rows(level="vectors", table="4")
    assert [(r["algorithm"], r["sigma_arcsec"]) for r in t4] == [
        (a, s) for a in ("pyramid", "pyramid-paper") for s in ev.SWEEP_SIGMAS_ARCSEC
    ]
    assert all(r["test"] == 6 for r in t4)
    # the paper's Pyramid only drops checks: wherever strict Pyramid completes, it completes too
    by_run = {}
    for r in res.records:
        if r["algorithm"] in ev.PYRAMIDS:
            by_run.setdefault((r["table"], r["test"], r["run"], r["sigma_arcsec"]), {})[r["algorithm"]] = r["ok"]
    assert all(v["pyramid-paper"] for v in by_run.values() if v["pyramid"])
    assert sum(v["pyramid-paper"] for v in by_run.values()) > 0
    keys = ("run", "ok", "attitude_error_arcsec", "n_identified", "n_correct", "n_wrong")
    sweep10 = [
        {k: r[k] for k in keys}
        for r in res.records
        if r["table"] == "4" and r["sigma_arcsec"] == 10.0 and r["algorithm"] == "pyramid"
    ]
    test6 = [
        {k: r[k] for k in keys}
        for r in res.records
        if r["table"] == "3" and r["test"] == 6 and r["algorithm"] == "pyramid"
    ]
    assert sweep10 == test6 and len(test6) == cfg.runs
    assert t4[-1]["paper"]["n_id_pct"] == 99.9


def test_records_match_independent_recomputation(small_run):
    cases, cfg, res = small_run
    case = cases[0]
    recs = [r for r in res.records if r["test"] == 1 and r["algorithm"] == "pyramid"]
    assert [r["run"] for r in recs] == list(range(cfg.runs))
    solver = ev.solver_for(case.scene, "pyramid")
    for r in recs[:3]:
        rng = np.random.default_rng([cfg.seed, 1, r["run"]])
        R = random_attitudes(rng, 1)[0]
        obs = observe_scene_vectors(case.scene, R, rng)
        ident = solver.identify_vectors(obs.vectors_cam[:30])
        assert r["ok"] == ident.ok
        assert r["n_true"] == int(np.count_nonzero(obs.hip[:30] >= 0))
        assert r["n_spikes"] == int(np.count_nonzero(obs.hip[:30] < 0))
        if ident.ok:
            assert r["attitude_error_arcsec"] == pytest.approx(attitude_error_deg(ident.R_cam_icrs, R) * 3600)
            good = (ident.hip >= 0) & (ident.hip == obs.hip[:30])
            assert r["n_correct"] == int(np.count_nonzero(good))


def test_workers_give_identical_results():
    cases = ev.discover_tests(PAPER_DIR, "1,3")
    cfg = ev.EvalConfig(runs=4, algorithms=("pyramid", "ndsia"), seed=11, sweep_test=None)
    one = ev.evaluate(cases, cfg, workers=1, progress=False, chunk_runs=1)
    two = ev.evaluate(cases, cfg, workers=2, progress=False, chunk_runs=1)
    assert _differ(one.records, two.records) is None
    assert _differ(one.summary, two.summary) is None
    other = ev.evaluate(
        cases, ev.EvalConfig(runs=4, algorithms=("pyramid", "ndsia"), seed=12, sweep_test=None), progress=False
    )
    assert _differ(other.records, one.records) is not None  # the seed matters


def test_report_files(small_run, tmp_path):
    _, _, res = small_run
    paths = ev.write_report(res, tmp_path / "rep", "startrack evaluate scenes/paper/ --runs 8")
    md = paths["markdown"].read_text()
    assert "## Table 3 (vector level)" in md and "## Table 4 (vector level)" in md
    assert "(41.7)" in md and "(84.2)" in md  # the paper's values beside ours
    assert "Reproduce with: `startrack evaluate scenes/paper/ --runs 8`" in md
    # the bound columns and the paragraph with the σ the vector level's bound assumes (from the scenes)
    assert "| err/bound median | err/bound p99 |" in md and "| err/σ median | err/σ p99 |" in md
    s_px = res.tests[0]["centroid_sigma_px_per_axis"]
    assert 0.05 < s_px < 0.2 and f"10″ → {round(s_px, 4):g} px" in md
    p1 = res.rows(level="vectors", table="3", test=1, algorithm="pyramid")[0]
    assert f"| {p1['boresight_bound_known_camera_median_arcsec']:.2f} | {p1['error_over_bound_median']:.3g} |" in md
    names = {p.name for p in paths["figures"]}
    assert {
        "fig_test1_pyramid.png",
        "fig_test1_pyramid-paper.png",
        "fig_test1_ndsia.png",
        "fig_test6_pyramid.png",
    } <= names
    for p in paths["figures"]:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"({p.name})" in md
    data = json.loads(paths["json"].read_text())
    assert len(data["records"]) == len(res.records)
    assert data["summary"][0]["runs"] == 8 and "cpu" in data["machine"]
    assert "false_match" not in data and "False matches" not in md  # off by default
    docs = ev.write_report(res, tmp_path / "docs", "cmd", figures_subdir="figures", with_records=False)
    assert all(p.parent.name == "figures" for p in docs["figures"])
    assert "](figures/fig_test1_pyramid.png)" in docs["markdown"].read_text()
    assert "records" not in json.loads(docs["json"].read_text())


def test_cli_end_to_end(tmp_path, capsys):
    out = tmp_path / "report"
    assert (
        cli_main(
            [
                "evaluate",
                str(PAPER_DIR / "test1.toml"),
                "--runs",
                "3",
                "--algorithms",
                "pyramid",
                "--no-progress",
                "-o",
                str(out),
            ]
        )
        == 0
    )
    assert (out / "results.md").is_file() and (out / "fig_test1_pyramid.png").is_file()
    data = json.loads((out / "results.json").read_text())
    assert data["command"].startswith("startrack evaluate ") and "--runs 3" in data["command"]
    assert [r["test"] for r in data["summary"]] == [1]
    assert "test 1" in capsys.readouterr().out


def test_ctrl_c_while_the_report_is_written_says_how_to_finish(tmp_path, capsys, monkeypatch):
    import startrack.app.evaluate as ev

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(ev, "write_report", interrupted)
    out = tmp_path / "report"
    argv = ["evaluate", str(PAPER_DIR / "test1.toml"), "--runs", "2", "--algorithms", "pyramid", "--no-progress"]
    assert cli_main([*argv, "-o", str(out)]) == 130
    err = capsys.readouterr().err
    assert "interrupted (Ctrl-C) before the report was complete" in err and "--resume" in err
    assert not (out / "results.json").exists() and len(list((out / "chunks").glob("*.json"))) >= 1
    monkeypatch.undo()
    assert cli_main([*argv, "--resume", "-o", str(out)]) == 0  # the runs kept: the report written from them
    assert "resumed from" in capsys.readouterr().err and (out / "results.json").is_file()


def test_image_level_same_attitudes_and_peers():
    cases = ev.discover_tests(PAPER_DIR, "1")
    cfg = ev.EvalConfig(
        runs=2, levels=("vectors", "images"), algorithms=("pyramid",), seed=5, sweep_test=None, peer_timeout_ms=500.0
    )
    res = ev.evaluate(cases, cfg, progress=False)
    vec = [r for r in res.records if r["level"] == "vectors"]
    img = [r for r in res.records if r["level"] == "images" and r["algorithm"] == "pyramid"]
    assert len(vec) == len(img) == 2
    for v, i in zip(vec, img):
        assert i["n_centroids"] >= i["n_true"] > 0
        if v["ok"] and i["ok"]:  # the same sky: both attitudes are the run's true one
            assert v["attitude_error_arcsec"] < 120 and i["attitude_error_arcsec"] < 120
        if i["ok"]:  # the bound of the identified true stars, with the measured (or centroider's) σ
            assert 3 <= i["bound_n_stars"] <= i["n_identified"] and 0 < i["bound_sigma_px"] < 1.0
            assert 0 < i["boresight_bound_known_camera_arcsec"] <= i["boresight_bound_arcsec"]
            assert np.isfinite(i["boresight_error_over_bound"]) and i["boresight_error_over_bound"] > 0
    peers = ev.available_peers()
    got = sorted({r["algorithm"] for r in res.records if r["table"] == "peers"})
    assert got == sorted("peer:" + p for p in peers)
    if not peers:
        pytest.skip("no peer (cedar-solve, tetra3rs) installed")
    for r in res.records:
        if r["table"] == "peers" and r["ok"]:
            assert r["attitude_error_arcsec"] < 3 * 3600
            assert r["boresight_error_over_sigma"] is None  # a peer states no σ
            if r["bound_n_stars"] is not None:
                assert r["boresight_error_over_bound"] > 0 and r["boresight_bound_arcsec"] > 0
    assert any(r["boresight_error_over_bound"] for r in res.records if r["table"] == "peers")


def test_an_exception_is_recorded_not_fatal(monkeypatch):
    cases = ev.discover_tests(PAPER_DIR, "2")
    solver = ev.solver_for(cases[0].scene, "pyramid")
    rng = ev.run_rng(0, 2, 1)
    v_run1 = observe_scene_vectors(cases[0].scene, random_attitudes(rng, 1)[0], rng).vectors_cam[:30]

    def flaky(v, method=None):
        if v.shape == v_run1.shape and np.array_equal(v, v_run1):
            raise RuntimeError("boom in run 1")
        return type(solver).identify_vectors(solver, v, method)

    monkeypatch.setattr(solver, "identify_vectors", flaky)
    res = ev.evaluate(cases, ev.EvalConfig(runs=3, algorithms=("pyramid",), sweep_test=None), progress=False)
    bad = [r for r in res.records if r.get("error")]
    assert [(r["run"], r["ok"], r["error"]) for r in bad] == [(1, False, "RuntimeError: boom in run 1")]
    assert res.summary[0]["errors"] == 1 and res.summary[0]["runs"] == 3
    assert "raised an exception" in ev.results_markdown(res, "cmd", machine=ev.machine_description())


def test_summarize_by_hand():
    def rec(run, ok, err, ident, correct, true, t, reason=""):
        r = {
            "level": "vectors",
            "table": "3",
            "test": 2,
            "run": run,
            "algorithm": "ndsia",
            "sigma_arcsec": 10.0,
            "ok": ok,
            "method": "ndsia" if ok else "",
            "attitude_error_arcsec": err,
            "n_true": true,
            "n_identified": ident,
            "n_correct": correct,
            "n_wrong": ident - correct,
            "time_ms": t,
            "residual_rms_arcsec": 5.0 if ok else None,
        }
        return dict(r, reason=reason) if reason else r

    rows = ev.summarize(
        [
            rec(0, True, 10.0, 5, 5, 6, 1.0),
            rec(1, True, 20.0, 4, 3, 5, 2.0),
            rec(2, True, 4 * 3600.0, 4, 0, 4, 3.0),
            rec(3, False, None, 0, 0, 5, 6.0, "time budget of 3000 ms exhausted"),
        ]
    )
    (r,) = rows
    assert (r["runs"], r["completed"]) == (4, 3)
    assert r["n_id_pct"] == 75.0 and r["n_lt3_pct"] == pytest.approx(200 / 3) and r["correct_pct"] == 50.0
    assert r["t_avg_ms"] == 3.0 and r["t_median_ms"] == 2.5
    assert r["precision_pct"] == pytest.approx(800 / 13) and r["recall_pct"] == pytest.approx(40.0)
    assert (r["wrong_ids"], r["runs_with_wrong"], r["time_budget_failures"]) == (5, 2, 1)
    assert r["attitude_error_median_arcsec"] == 20.0
    assert r["answered_by"] == {"ndsia": 3}
    assert r["paper"] == {"n_id_pct": 79.4, "n_lt3_pct": 100.0, "t_avg_ms": 3.799}


@pytest.fixture(scope="module")
def false_run():
    """Test 1, 6 random fields (half of them dense), Pyramid selected (auto runs besides it)."""
    cases = ev.discover_tests(PAPER_DIR, "1")
    cfg = ev.EvalConfig(runs=1, algorithms=("pyramid",), seed=4, sweep_test=None, false_fields=6, false_dense_share=0.5)
    return cases, cfg, ev.evaluate(cases, cfg, progress=False)


def test_false_fields_seeding_and_geometry(false_run):
    cases, cfg, res = false_run
    fr = res.false_records
    assert [(r["field"], r["algorithm"]) for r in fr] == [(f, a) for f in range(6) for a in ("auto", "pyramid")]
    nominal = cases[0].scene.nominal_camera()
    lo, hi = cfg.false_field_stars
    for r in fr[::2]:
        # the same seed gives the same field, drawn independently of the evaluation
        xy, v, dense = ev.random_field(
            nominal,
            ev.field_rng(cfg.seed, 1, r["field"]),
            cfg.false_field_stars,
            cfg.false_dense_share,
            cfg.false_dense_max_stars,
        )
        xy2, _, _ = ev.random_field(
            nominal,
            np.random.default_rng([cfg.seed, 1, 1_000_000 + r["field"]]),
            cfg.false_field_stars,
            cfg.false_dense_share,
            cfg.false_dense_max_stars,
        )
        assert np.array_equal(xy, xy2)
        assert (r["n_stars"], r["dense"]) == (len(v), dense)
        assert (hi < len(v) <= cfg.false_dense_max_stars) if dense else (lo <= len(v) <= hi)
        assert np.all((xy >= -0.5) & (xy < [nominal.width_px - 0.5, nominal.height_px - 0.5]))
        assert np.allclose(np.linalg.norm(v, axis=1), 1.0)
        assert np.allclose(nominal.project(v), xy, atol=1e-6)  # unprojected with the nominal camera
        # the record is what the solver answers for that field
        ident = ev.solver_for(cases[0].scene, "auto").identify_vectors(v)
        assert r["identified"] == ident.ok
    other = ev.random_field(nominal, ev.field_rng(cfg.seed + 1, 1, 0))[0]
    first = ev.random_field(nominal, ev.field_rng(cfg.seed, 1, 0))[0]
    assert other.shape != first.shape or not np.allclose(other, first)  # the seed matters


def test_false_fields_counting(false_run):
    _, cfg, res = false_run
    rows = {(s["test"], s["algorithm"]): s for s in res.false_summary}
    assert set(rows) == {(1, "auto"), (1, "pyramid"), (None, "auto"), (None, "pyramid")}
    for alg in ("auto", "pyramid"):
        mine = [r for r in res.false_records if r["algorithm"] == alg]
        for key in ((1, alg), (None, alg)):
            s = rows[key]
            assert s["fields"] == cfg.false_fields == len(mine)
            assert s["identified"] == sum(r["identified"] for r in mine)
            assert s["dense_fields"] == sum(r["dense"] for r in mine) and 0 < s["dense_fields"] < 6
            assert s["n_stars_max"] == max(r["n_stars"] for r in mine)
    # by hand: the largest reported false-match probability over identified fields only
    recs = [
        {
            "test": 2,
            "field": k,
            "algorithm": "auto",
            "n_stars": 20,
            "dense": k == 3,
            "identified": ok,
            "n_identified": 5 if ok else 0,
            "false_match_probability": p,
            "time_ms": 1.0,
        }
        for k, (ok, p) in enumerate([(True, 1e-12), (False, 0.5), (True, None), (True, 3e-10), (False, None)])
    ]
    (row, total) = ev.summarize_false(recs)
    assert row == dict(total, test=2)
    assert (row["fields"], row["identified"], row["identified_dense"], row["identified_stars"]) == (5, 3, 1, 15)
    assert row["identified_pct"] == 60.0 and row["max_false_match_probability"] == 3e-10
    assert row["identified_upper95_pct"] > 60.0
    none = ev.summarize_false([dict(r, identified=False) for r in recs])[0]
    assert none["max_false_match_probability"] is None
    assert none["identified_upper95_pct"] == pytest.approx(100 * (1 - 0.05 ** (1 / 5)))  # 0 of 5: 1 - 0.05^(1/n)


def test_false_fields_report_and_workers(false_run, tmp_path):
    cases, cfg, res = false_run
    paths = ev.write_report(res, tmp_path, "cmd", figures=False)
    md = paths["markdown"].read_text()
    assert "## False matches on random fields" in md and "6 random fields per test" in md
    data = json.loads(paths["json"].read_text())
    assert data["false_match"]["fields_per_test"] == 6
    assert [r["identified"] for r in data["false_match"]["summary"]] == [r["identified"] for r in res.false_summary]
    assert len(data["false_match"]["records"]) == len(res.false_records)
    two = ev.evaluate(cases, cfg, workers=2, progress=False, chunk_runs=2)
    assert _differ(two.false_records, res.false_records) is None


# ---- the attitude error against the Cramér–Rao bound ------------------------------------------------------------
def _fd_boresight_bound_arcsec(camera, R, r_icrs, sigma_px, free_camera: bool) -> float:
    """Brute-force boresight bound: Fisher matrix of the pixel predictions by central differences, inverted.

    Parameters f, cx, cy (px, when ``free_camera``) and a small rotation w (rad, ``R ← exp([w×]) R``).
    """
    from startrack.geometry import ARCSEC_PER_RAD, rotation_exp

    f0, cx0, cy0 = camera.focal_length_px, camera.cx_px, camera.cy_px

    def predict(t):
        cam = camera.with_pinhole_terms(f0 + t[0], cx0 + t[1], cy0 + t[2])
        return cam.project(r_icrs @ (rotation_exp(t[3:]) @ R).T).ravel()

    cols = []
    for i in range(6) if free_camera else range(3, 6):
        h = 1e-3 if i < 3 else 1e-6
        d = np.zeros(6)
        d[i] = h
        cols.append((predict(d) - predict(-d)) / (2 * h))
    J = np.array(cols).T / sigma_px
    s = np.linalg.norm(J, axis=0)
    cov = np.linalg.inv((J / s).T @ (J / s)) / np.outer(s, s)
    return float(np.sqrt(cov[-3, -3] + cov[-2, -2]) * ARCSEC_PER_RAD)


def test_bound_fields_in_records_and_summary(small_run):
    _, _, res = small_run
    from startrack.app.evaluate.bounds import BOUND_KEYS

    assert all(set(BOUND_KEYS) <= set(r) for r in res.records)
    for r in res.records:
        if not r["ok"]:
            assert all(r[k] is None for k in BOUND_KEYS)
    new = (
        "error_over_bound_median",
        "error_over_bound_p99",
        "error_over_sigma_median",
        "error_over_sigma_p99",
        "boresight_bound_median_arcsec",
        "boresight_bound_known_camera_median_arcsec",
        "error_over_known_camera_bound_median",
        "bound_sigma_median_px",
    )
    assert all(set(new) <= set(r) for r in res.summary)
    good = [r for r in res.records if r["ok"] and r["test"] == 1 and r["algorithm"] == "pyramid"]
    assert len(good) >= 4
    for r in good:
        assert np.isfinite(r["boresight_error_over_bound"]) and r["boresight_error_over_bound"] > 0
        assert r["boresight_error_over_bound"] == pytest.approx(
            r["boresight_error_arcsec"] / r["boresight_bound_arcsec"]
        )
        # freeing f, cx, cy can only loosen the bound
        assert r["boresight_bound_known_camera_arcsec"] <= r["boresight_bound_arcsec"]
        assert r["bound_n_stars"] == r["n_correct"]  # Test 1: every identified star is a correct one
        assert r["boresight_error_over_sigma"] > 0  # Pyramid's final fit states its covariance
    assert all(
        r["boresight_error_over_sigma"] is None for r in res.records if r["ok"] and r["algorithm"] == "pyramid-paper"
    )  # the paper's Pyramid states none
    # the nominal camera, Eq. 2 noise: Pyramid's attitude is nearly efficient, err/bound(known) ~ sqrt(ln 2)
    row = res.rows(level="vectors", table="3", test=1, algorithm="pyramid")[0]
    assert 0.3 < row["error_over_known_camera_bound_median"] < 2.5
    assert row["error_over_bound_median"] == pytest.approx(
        float(np.median([r["boresight_error_over_bound"] for r in good]))
    )


def test_record_bound_equals_brute_force(small_run):
    """A Test 1 record (actual = nominal camera): its bounds are the brute-force ones of its true stars."""
    from startrack.calibrate.synthetic import sigma_px_per_axis

    cases, cfg, res = small_run
    scene = cases[0].scene
    solver = ev.solver_for(scene, "pyramid")
    rec = next(r for r in res.records if r["ok"] and r["test"] == 1 and r["algorithm"] == "pyramid")
    rng = np.random.default_rng([cfg.seed, 1, rec["run"]])
    R = random_attitudes(rng, 1)[0]
    obs = observe_scene_vectors(scene, R, rng)
    n = min(len(obs), solver.config.max_stars)
    ident = solver.identify_vectors(obs.vectors_cam[:n])
    sel = (ident.hip >= 0) & (obs.hip[:n] >= 0)
    r_icrs = scene.load_catalog().vectors_icrs[obs.catalog_rows[:n][sel]]
    actual = scene.actual_camera()
    sigma_px = sigma_px_per_axis(scene.centroid_noise.sigma_arcsec, actual)
    assert rec["bound_sigma_px"] == pytest.approx(sigma_px)
    assert rec["boresight_bound_known_camera_arcsec"] == pytest.approx(
        _fd_boresight_bound_arcsec(actual, R, r_icrs, sigma_px, False), rel=1e-5
    )
    assert rec["boresight_bound_arcsec"] == pytest.approx(
        _fd_boresight_bound_arcsec(actual, R, r_icrs, sigma_px, True), rel=1e-3
    )


def test_true_stars_of_image_by_hand():
    """Identified centroids near truth stars: their true directions, the centroider's σ or the measured scatter."""
    from startrack.app.evaluate.bounds import true_stars_of_image
    from startrack.camera import Camera

    cam = Camera.pinhole(2000.0, 1001, 1001, 505.0, 497.0)
    R = random_attitudes(np.random.default_rng(2), 1)[0]
    txy = np.array([[100.0, 120.0], [800.0, 300.0], [450.0, 900.0], [600.0, 610.0]])
    truth = {"stars": [{"hip": 10 + i, "x": x, "y": y, "mag": 4.0} for i, (x, y) in enumerate(txy)]}
    off = np.array([[0.3, 0.0], [0.0, -0.3], [-0.3, 0.0], [5.0, 5.0]])  # the last is no star (> 1.5 px off)
    q = txy + off
    hip = np.array([10, 11, 99, 13])  # a wrong HIP still names a true star
    r, sig = true_stars_of_image(q[:, 0], q[:, 1], hip, truth, cam, R)
    assert r.shape == (3, 3)
    np.testing.assert_allclose(cam.project(r @ R.T), txy[:3], atol=1e-6)
    assert sig == pytest.approx(np.sqrt(3 * 0.09 / 6))  # RMS per axis over both axes
    per_star = np.array([0.05, 0.07, 0.09, 0.11])
    r2, sig2 = true_stars_of_image(
        q[:, 0], q[:, 1], np.array([10, -1, 12, 13]), truth, cam, R, centroids=(q[:, 0], q[:, 1], per_star)
    )
    np.testing.assert_allclose(sig2, [0.05, 0.09])
    assert r2.shape == (2, 3)


def test_bound_stats_by_hand():
    base = {
        "level": "vectors",
        "table": "3",
        "test": 2,
        "run": 0,
        "algorithm": "pyramid",
        "sigma_arcsec": 10.0,
        "ok": True,
        "method": "pyramid",
        "attitude_error_arcsec": 1.0,
        "n_true": 5,
        "n_identified": 5,
        "n_correct": 5,
        "n_wrong": 0,
        "time_ms": 1.0,
    }
    vals = [(0.5, 2.0, 10.0), (1.0, None, 20.0), (3.0, 1.0, 30.0)]
    recs = [
        dict(base, run=k, boresight_error_over_bound=a, boresight_error_over_sigma=b, boresight_bound_arcsec=c)
        for k, (a, b, c) in enumerate(vals)
    ] + [dict(base, run=3, ok=False, boresight_error_over_bound=None)]
    (row,) = ev.summarize(recs)
    assert row["error_over_bound_median"] == 1.0
    assert row["error_over_bound_p99"] == pytest.approx(np.percentile([0.5, 1.0, 3.0], 99))
    assert row["error_over_sigma_median"] == 1.5 and row["boresight_bound_median_arcsec"] == 20.0
    assert np.isnan(row["error_over_known_camera_bound_median"])  # no record has it


def test_the_default_sweep_runs_on_the_papers_test6_only():
    """A user's scene numbered 6 (``esa6.toml``) is not the paper's Test 6: no Table 4 rows unless asked."""
    (paper6,) = ev.discover_tests(PAPER_DIR, "6")
    sc = paper6.scene
    mine = ev.TestCase(6, dataclasses.replace(sc, scene=dataclasses.replace(sc.scene, name="esa6")))
    assert paper6.is_paper and not mine.is_paper
    base = dict(runs=1, algorithms=("pyramid",), seed=3, sweep_sigmas_arcsec=(10.0,))
    tables = {}
    for label, case, any_scene in (("paper", paper6, False), ("mine", mine, False), ("asked", mine, True)):
        res = ev.evaluate([case], ev.EvalConfig(**base, sweep_any_scene=any_scene), progress=False)
        tables[label] = sorted({r["table"] for r in res.records})
    assert tables == {"paper": ["3", "4"], "mine": ["3"], "asked": ["3", "4"]}
