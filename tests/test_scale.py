"""Scale-out: evaluations on a Dask cluster, chunk files and --resume, identify over a folder on a cluster.

Dask tests use a LocalCluster on loopback only and skip when dask.distributed is not installed.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest
from _helpers import first_difference, without

from startrack.app import evaluate as ev
from startrack.app.evaluate import runs
from startrack.cli import main as cli_main

PAPER_DIR = Path(__file__).resolve().parents[1] / "scenes" / "paper"
TIMING = ("time_ms", "centroid_ms", "t_avg_ms", "t_median_ms")


def _differ(a, b) -> str | None:
    """Where two result lists first differ, timings aside (floats within 1e-6 relative)."""
    return first_difference(without(a, TIMING), without(b, TIMING))


def _same(a, b) -> None:
    assert _differ(a.records, b.records) is None
    assert _differ(a.summary, b.summary) is None


@pytest.fixture(scope="module")
def small():
    """2 tests x 4 runs, vector level, two algorithms, no sweep."""
    cases = ev.discover_tests(PAPER_DIR, "1,3")
    cfg = ev.EvalConfig(runs=4, algorithms=("pyramid", "ndsia"), seed=5, sweep_test=None)
    return cases, cfg


@pytest.fixture(scope="module")
def reference(small):
    """The uninterrupted in-process evaluation."""
    cases, cfg = small
    return ev.evaluate(cases, cfg, workers=1, progress=False)


@pytest.fixture(scope="module")
def client():
    distributed = pytest.importorskip("distributed")
    from startrack.app.distributed import local_cluster

    with local_cluster(2) as cluster, distributed.Client(cluster) as c:
        yield c


# ---- no Dask needed ---------------------------------------------------------------------------
def test_missing_dask_names_the_extra(monkeypatch):
    from startrack.app.distributed import DaskUnavailable, require_distributed

    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    with pytest.raises(DaskUnavailable, match=r"startrack\[distributed\].*scripts/setup.sh"):
        require_distributed()


def test_scheduler_address_is_checked():
    from startrack.app.distributed import SchedulerError, check_address

    assert check_address("local") == "local"
    assert check_address(" tcp://127.0.0.1:8786 ") == "tcp://127.0.0.1:8786"
    for bad in ("127.0.0.1:8786", "http://x:1", "tcp://", ""):
        with pytest.raises(SchedulerError, match="expected 'local' or a Dask scheduler address"):
            check_address(bad)


def test_segments_and_tasks_skip_done_runs(small):
    cases, cfg = small
    assert runs._segments([0, 1, 2, 5, 6, 9], 2) == [range(0, 2), range(2, 3), range(5, 7), range(9, 10)]
    done = {("runs", 1, 1), ("runs", 1, 2), ("runs", 3, 0)}
    got = [(c.number, list(rr)) for c, rr, _ in runs._tasks(cases, cfg, 1, 3, done)]
    assert got == [(1, [0]), (1, [3]), (3, [1, 2, 3])]


def test_chunk_files_and_resume_give_the_same_summary(small, reference, tmp_path, monkeypatch):
    cases, cfg = small
    full = ev.evaluate(cases, cfg, progress=False, chunk_runs=1, out_dir=tmp_path)
    _same(full, reference)
    files = sorted((tmp_path / "chunks").glob("*.json"))
    assert len(files) == 8  # 2 tests x 4 runs, one run per chunk
    for p in files[1::3]:
        p.unlink()
    calls = []
    real = runs.run_one
    monkeypatch.setattr(
        runs, "run_one", lambda case, r, config: calls.append((case.number, r)) or real(case, r, config)
    )
    resumed = ev.evaluate(cases, cfg, progress=False, chunk_runs=2, out_dir=tmp_path, resume=True)
    _same(resumed, reference)
    assert resumed.resumed_chunks == 8 - len(files[1::3])
    assert len(calls) == len(files[1::3])  # only the missing runs ran


def test_interrupted_run_then_resume(small, reference, tmp_path, monkeypatch):
    cases, cfg = small
    real = runs.run_one
    calls = []

    def stop_at_third(case, r, config):
        calls.append(r)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(case, r, config)

    monkeypatch.setattr(runs, "run_one", stop_at_third)
    with pytest.raises(runs.EvaluationIncomplete) as info:
        ev.evaluate(cases, cfg, progress=False, chunk_runs=1, out_dir=tmp_path)
    assert info.value.interrupted and not info.value.result.complete
    assert len(info.value.result.records) == 2 * 2  # two finished runs x two algorithms
    assert len(list((tmp_path / "chunks").glob("*.json"))) == 2
    monkeypatch.setattr(runs, "run_one", real)
    resumed = ev.evaluate(cases, cfg, progress=False, chunk_runs=3, out_dir=tmp_path, resume=True)
    assert resumed.complete and resumed.resumed_chunks == 2
    _same(resumed, reference)


def test_overlapping_chunks_are_counted_once_and_other_settings_ignored(small, reference, tmp_path):
    cases, cfg = small
    ev.evaluate(cases, cfg, progress=False, chunk_runs=2, out_dir=tmp_path / "a")
    ev.evaluate(cases, cfg, progress=False, chunk_runs=1, out_dir=tmp_path / "b")
    for p in (tmp_path / "b" / "chunks").glob("*.json"):  # the same runs again, chunked otherwise
        shutil.copy(p, tmp_path / "a" / "chunks" / p.name)
    both = ev.evaluate(cases, cfg, progress=False, out_dir=tmp_path / "a", resume=True)
    assert both.resumed_chunks == 8 + 4
    _same(both, reference)
    other = ev.EvalConfig(runs=4, algorithms=("pyramid", "ndsia"), seed=6, sweep_test=None)
    again = ev.evaluate(cases, other, progress=False, out_dir=tmp_path / "a", resume=True)
    assert again.resumed_chunks == 0  # another seed: no chunk file matches
    assert _differ(again.records, reference.records) is not None


def test_resume_extends_the_run_count(small, reference, tmp_path):
    cases, cfg = small
    fewer = ev.EvalConfig(runs=2, algorithms=cfg.algorithms, seed=cfg.seed, sweep_test=None)
    ev.evaluate(cases, fewer, progress=False, chunk_runs=1, out_dir=tmp_path)
    more = ev.evaluate(cases, cfg, progress=False, out_dir=tmp_path, resume=True)
    assert more.resumed_chunks == 4
    _same(more, reference)


def test_cli_workers_cap_partial_output_and_unwritable(tmp_path, capsys, monkeypatch):
    scene = str(PAPER_DIR / "test1.toml")
    base = ["evaluate", scene, "--runs", "2", "--algorithms", "pyramid", "--no-progress", "--no-figures"]
    monkeypatch.setattr(runs, "usable_cpus", lambda: 1)  # one CPU: --workers 64 runs in this process
    assert cli_main(base + ["--workers", "64", "-o", str(tmp_path / "a")]) == 0
    err = capsys.readouterr().err
    assert "--workers 64: capped at the 1 CPU(s)" in err
    assert json.loads((tmp_path / "a" / "results.json").read_text())["workers"] == 1

    def interrupt(case, r, config):
        raise KeyboardInterrupt

    monkeypatch.setattr(runs, "run_one", interrupt)
    assert cli_main(base + ["-o", str(tmp_path / "b")]) == 130
    err = capsys.readouterr().err
    assert "interrupted" in err and "--resume" in err
    partial = json.loads((tmp_path / "b" / runs.PARTIAL_NAME).read_text())
    assert partial["complete"] is False and partial["runs_done"] == 0 and partial["runs_total"] == 2
    assert not (tmp_path / "b" / "results.json").exists()

    (tmp_path / "file").write_text("x")
    assert cli_main(base + ["-o", str(tmp_path / "file" / "out")]) == 2
    assert "cannot write there" in capsys.readouterr().err


# ---- on a Dask cluster ------------------------------------------------------------------------
def test_unreachable_scheduler_is_a_clear_error_before_any_work(small, tmp_path, capsys):
    pytest.importorskip("distributed")
    from startrack.app.distributed import SchedulerError

    cases, cfg = small
    with pytest.raises(SchedulerError, match=r"cannot reach the Dask scheduler at tcp://127.0.0.1:1 within 2 s"):
        ev.evaluate(cases, cfg, progress=False, scheduler="tcp://127.0.0.1:1", timeout_s=2.0, out_dir=tmp_path)
    assert not list(tmp_path.glob("chunks/*.json"))
    code = cli_main(
        [
            "evaluate",
            str(PAPER_DIR / "test1.toml"),
            "--runs",
            "1",
            "--no-progress",
            "-o",
            str(tmp_path / "o"),
            "--scheduler",
            "tcp://127.0.0.1:1",
            "--connect-timeout",
            "2",
        ]
    )
    assert code == 2 and "cannot reach the Dask scheduler" in capsys.readouterr().err


def test_same_summary_on_the_pool_and_on_dask_whatever_the_chunking(small, client, tmp_path):
    cases, cfg = small
    pool = ev.evaluate(cases, cfg, workers=2, progress=False)
    dask = ev.evaluate(cases, cfg, progress=False, scheduler=client)
    dask1 = ev.evaluate(cases, cfg, progress=False, scheduler=client, chunk_runs=1, out_dir=tmp_path)
    _same(dask, pool)
    _same(dask1, pool)
    assert len(list((tmp_path / "chunks").glob("*.json"))) == 8
    # the workers built their solvers once: the warm-up key is in each worker's state
    warmed = client.run(lambda: sum(1 for k in runs.state._STATE if isinstance(k, tuple) and k[0] == "warm"))
    assert set(warmed.values()) <= {1} and sum(warmed.values()) >= 1


def test_cli_local_cluster_matches_local_processes(tmp_path):
    pytest.importorskip("distributed")
    scene = str(PAPER_DIR / "test1.toml")
    base = ["evaluate", scene, "--runs", "3", "--algorithms", "pyramid", "--no-progress", "--no-figures", "--seed", "2"]
    assert cli_main(base + ["-o", str(tmp_path / "p")]) == 0
    assert (
        cli_main(base + ["--scheduler", "local", "--workers", "2", "--chunk-runs", "1", "-o", str(tmp_path / "d")]) == 0
    )
    p, d = (json.loads((tmp_path / x / "results.json").read_text()) for x in "pd")
    assert _differ(p["summary"], d["summary"]) is None


def test_identify_folder_on_a_cluster_equals_local(client, tmp_path):
    from startrack.app.distributed import identify_folder_distributed, identify_map_distributed
    from startrack.app.output import frame_result_to_dict
    from startrack.app.solver import Solver, SolverConfig
    from startrack.camera import Camera

    frames = tmp_path / "frames"
    assert cli_main(["simulate", "paper/test1", "-o", str(frames), "--frames", "3", "--seed", "4", "--quiet"]) == 0
    paths = sorted(frames.glob("*.png")) + [frames / "missing.png"]
    cam = frames / "nominal.cameramodel"
    cfg = SolverConfig(method="pyramid")
    got = list(identify_folder_distributed(paths, cam, cfg, client, chunk_size=2))
    solver = Solver(Camera.read(cam), cfg)
    want = [frame_result_to_dict(solver.identify_image(p, name=str(p)), cfg) for p in paths[:-1]]
    strip = [{k: v for k, v in d.items() if k != "timings_ms"} for d in got]
    # the same answers; floats within 1e-6 (a Dask worker computes with one BLAS thread)
    assert first_difference(strip[:-1], [{k: v for k, v in d.items() if k != "timings_ms"} for d in want]) is None
    assert strip[-1]["status"] == "error" and "missing.png" in strip[-1]["image"]
    assert any(d["n_identified"] >= 4 for d in got[:-1])
    unordered = list(identify_folder_distributed(paths, cam, cfg, client, chunk_size=1, ordered=False))
    assert sorted(d["image"] for d in unordered) == sorted(d["image"] for d in got)
    results = list(identify_map_distributed(client, cam, cfg)(paths))
    assert [r.ok for r in results[:-1]] == [d["attitude"] is not None for d in want]
    assert isinstance(results[-1], OSError) and "missing.png" in str(results[-1])


_DIE_ONCE = """
import os
import startrack.app.evaluate.runs as R
_real = R.run_one
def _die_once(case, r, config, _real=_real, _mark={mark!r}):
    try:  # created atomically: of two workers at this point at once, one dies (a check, then a create, let both)
        os.close(os.open(_mark, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return _real(case, r, config)
    os._exit(1)  # the worker process dies in the middle of its chunk
R.run_one = _die_once
"""


def test_a_worker_that_dies_mid_chunk_has_its_chunk_rerun_once(small, client, tmp_path):
    cases, cfg = small
    pool = ev.evaluate(cases, cfg, progress=False, scheduler=client)
    mark = tmp_path / "died"
    client.run(exec, _DIE_ONCE.format(mark=str(mark)), {})
    again = ev.evaluate(cases, cfg, progress=False, scheduler=client, chunk_runs=1, out_dir=tmp_path / "o")
    assert mark.exists()  # a worker did die
    _same(again, pool)
    keys = [(r["test"], r["run"], r["algorithm"]) for r in again.records]
    assert len(keys) == len(set(keys)) == 2 * 4 * 2


def test_identify_cli_on_a_local_cluster(tmp_path, capsys):
    """``identify --scheduler local`` gives the same JSON as the local run (timings aside)."""
    pytest.importorskip("distributed")
    import json

    from startrack.cli import main

    sim = tmp_path / "sim"
    assert main(["simulate", "paper/test1", "-o", str(sim), "--frames", "2", "--seed", "4", "--quiet"]) == 0
    frames = sorted(str(p) for p in sim.glob("frame_*.png"))
    capsys.readouterr()
    assert main(["identify", *frames, "--json", "--quiet"]) == 0
    local = json.loads(capsys.readouterr().out)
    assert main(["identify", *frames, "--json", "--quiet", "--scheduler", "local", "--workers", "1"]) == 0
    remote = json.loads(capsys.readouterr().out)
    # identical answers; numbers to the last digits only (a Dask worker computes with one BLAS thread)
    import numpy as np

    assert [d["status"] for d in remote] == [d["status"] for d in local] == ["identified"] * 2
    for r, lo in zip(remote, local):
        assert [st["hip"] for st in r["stars"]] == [st["hip"] for st in lo["stars"]]
        np.testing.assert_allclose(r["attitude"]["R_cam_icrs"], lo["attitude"]["R_cam_icrs"], atol=1e-10)
    assert main(["identify", *frames, "--track", "--scheduler", "local"]) == 2


def test_calibrate_cli_on_a_local_cluster(tmp_path, capsys):
    """``calibrate --scheduler local``: identification on the cluster, the fit here, the same camera."""
    pytest.importorskip("distributed")
    import numpy as np

    from startrack.camera import Camera
    from startrack.cli import main

    sim = tmp_path / "sim"
    assert main(["simulate", "demo", "-o", str(sim), "--frames", "3", "--seed", "2", "--quiet"]) == 0
    a, b = tmp_path / "a.cameramodel", tmp_path / "b.cameramodel"
    assert main(["calibrate", str(sim), "-o", str(a), "--quiet", "--model", "pinhole"]) == 0
    assert (
        main(
            [
                "calibrate",
                str(sim),
                "-o",
                str(b),
                "--quiet",
                "--model",
                "pinhole",
                "--scheduler",
                "local",
                "--workers",
                "1",
            ]
        )
        == 0
    )
    np.testing.assert_allclose(Camera.read(b).intrinsics, Camera.read(a).intrinsics, rtol=1e-7)
    assert (
        main(
            [
                "calibrate",
                str(sim),
                "--scheduler",
                "tcp://127.0.0.1:1",
                "-o",
                str(tmp_path / "c.cameramodel"),
                "--quiet",
            ]
        )
        == 2
    )
