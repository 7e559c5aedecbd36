"""startrack evaluate's local worker pool: forked workers (Linux) give the spawned ones' results and record
the kernel types they compile; the per-process memos of solvers and databases return what they were given."""

import pickle
import sys
from concurrent.futures import ProcessPoolExecutor

import pytest
from _helpers import first_difference, without

from startrack.app import evaluate as ev
from startrack.app.evaluate import runs, state

PAPER = "paper"

linux = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="local workers fork on Linux only")


def _mark(path):
    path.joinpath(f"{__import__('os').getpid()}").write_text("recorded")


def _noop(x):
    return x


@linux
def test_forked_workers_record_the_kernel_types_they_compiled(tmp_path, monkeypatch):
    """A forked worker ends by os._exit (no atexit): multiprocessing's finalizer records its types."""
    import functools
    import multiprocessing as mp

    from startrack import compiled

    monkeypatch.setattr(compiled, "record_signatures", functools.partial(_mark, tmp_path))
    assert runs._start_method() == "fork"
    with ProcessPoolExecutor(
        2, mp_context=mp.get_context("fork"), initializer=runs._record_compiled_types_at_exit
    ) as ex:
        assert list(ex.map(_noop, range(4))) == list(range(4))
    assert len(list(tmp_path.iterdir())) == 2  # one record per worker


@linux
def test_spawned_workers_give_the_forked_results(monkeypatch):
    cases = ev.discover_tests(PAPER, "2")
    cfg = ev.EvalConfig(runs=3, algorithms=("auto",), seed=3, sweep_test=None)
    forked = ev.evaluate(cases, cfg, workers=2, progress=False, chunk_runs=1)
    monkeypatch.setattr(runs, "_start_method", lambda: "spawn")
    spawned = ev.evaluate(cases, cfg, workers=2, progress=False, chunk_runs=1)
    drop = ("time_ms", "centroid_ms", "t_avg_ms", "t_median_ms")  # timings; floats within 1e-6 (see _helpers)
    assert first_difference(without(forked.records, drop), without(spawned.records, drop)) is None
    assert any(r["ok"] for r in forked.records)


def test_solver_asks_the_store_for_each_database_once():
    from startrack.app.databases import DatabaseStore
    from startrack.app.solver import Solver
    from startrack.scene import load_scene

    calls = {"pyramid": 0, "triangles": 0}

    class Counting(DatabaseStore):
        def pyramid(self, *a, **k):
            calls["pyramid"] += 1
            return super().pyramid(*a, **k)

        def triangles(self, *a, **k):
            calls["triangles"] += 1
            return super().triangles(*a, **k)

    solver = Solver(load_scene("paper/test1").nominal_camera(), databases=Counting())
    first, nd = solver.pyramid_db, solver.nd_db
    assert solver.pyramid_db is first and solver.nd_db is nd and solver.pyramid_db is first
    assert calls == {"pyramid": 1, "triangles": 1}
    limit = solver.nd_mag_limit
    assert solver.nd_db is nd and solver.nd_mag_limit == limit


def test_solver_for_returns_the_solver_of_the_scene_it_is_given():
    case = ev.discover_tests(PAPER, "1")[0]
    a = state.solver_for(case.scene, "pyramid")
    assert state.solver_for(case.scene, "pyramid") is a
    copy = pickle.loads(pickle.dumps(case.scene))  # what a worker receives with each chunk
    assert copy is not case.scene and state.solver_for(copy, "pyramid") is a  # the same solver, by content
    other = case.scene.with_section("identify", epsilon_factor=4.0)
    assert state.solver_for(other, "pyramid") is not a
    assert state.solver_for(case.scene, "ndsia") is not a
