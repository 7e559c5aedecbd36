"""The whole evaluation over a process pool or a Dask cluster: chunks of runs, their records gathered and sorted.

One run's records (vector level, image level, peers) are built in
:mod:`startrack.app.evaluate.records` (:func:`run_one`, :func:`run_rng`, re-exported
here). :func:`evaluate` runs chunks of runs (and of
random fields, :mod:`startrack.app.evaluate.falsematch`) in local worker processes or on a
Dask cluster (:mod:`startrack.app.distributed`), writes each finished chunk to disk when
given an output folder (:mod:`startrack.app.evaluate.chunks`, for ``--resume``), and sorts
the records (each once) so that they depend neither on the workers nor on the chunking.
"""

from __future__ import annotations

import os
import signal
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import closing, contextmanager
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

import numpy as np

from startrack.app.evaluate import chunks, falsematch, lifeline, state
from startrack.app.evaluate.config import EvalConfig, TestCase
from startrack.app.evaluate.records import (  # noqa: F401 (re-exported: a run's records live there)
    run_one,
    run_rng,
)
from startrack.app.evaluate.stats import summarize
from startrack.attitude import random_attitudes
from startrack.io_util import updated_environ


def _run_chunk(case: TestCase, runs: range, config: EvalConfig, kind: str = "runs") -> tuple[str, list[dict]]:
    """``(kind, records)`` of a chunk of runs (``kind="runs"``) or of random fields (``"false"``)."""
    out = []
    for r in runs:
        out += run_one(case, r, config) if kind == "runs" else falsematch.field_records(case, r, config)
    return kind, out


WARM_FRAMES = 1
"""Frames identified per test and algorithm by :func:`_warm`. One loads every database and kernel a
test's algorithm uses; a second cost a 30-run evaluation ~0.3 s (~8 % of its wall time) and did not
lower the first timed runs' times (their mean within 0.1 ms of the later runs' either way)."""


def _warm(config: EvalConfig, cases) -> None:
    """Build databases and compile numba kernels before any timed identification (own seeds, not the runs')."""
    from startrack.render.vectors import observe_scene_vectors

    for case in cases:
        parts = state.scene_parts(case.scene)
        for alg in config.algorithms:
            s = state.solver_for(case.scene, alg, extend=config.extend)
            for k in range(WARM_FRAMES):
                rng = np.random.default_rng([2**31 - 1, k])
                obs = observe_scene_vectors(
                    case.scene,
                    random_attitudes(rng, 1)[0],
                    rng,
                    catalog=parts["catalog"],
                    nominal=parts["nominal"],
                    actual=parts["actual"],
                )
                state.identify_with(alg, s, obs.vectors_cam[: s.config.max_stars])


def _worker_init(
    config: EvalConfig, cases, ignore_sigint: bool = True, die_with_parent: bool = False, warm: bool = True
) -> None:
    """Set up a worker process: one BLAS thread, databases built and kernels compiled (``warm``; a forked
    worker has them from its parent).

    A pool's workers ignore Ctrl-C (the parent ends them), so that an interrupted
    evaluation prints no traceback per process; they are born with it blocked
    (:func:`~startrack.app.evaluate.lifeline.children_without_sigint`). With ``die_with_parent``
    (a local pool's workers) the worker exits when its parent process ends, also when the parent
    was killed (:func:`~startrack.app.evaluate.lifeline.die_with_parent`).
    """
    if die_with_parent:
        lifeline.die_with_parent()
    _record_compiled_types_at_exit()
    if ignore_sigint:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.environ.update(state.SINGLE_THREAD_ENV)
    state.limit_blas_threads()
    if warm:
        _warm(config, cases)


def _record_compiled_types_at_exit() -> None:
    """Kernel argument types this worker compiles are recorded for the next build when it ends
    (:mod:`startrack.compiled`): a forked process ends by ``os._exit``, without ``atexit``, but with
    multiprocessing's finalizers."""
    from multiprocessing import util

    from startrack import compiled

    util.Finalize(None, compiled.record_signatures, exitpriority=0)


def _start_method() -> str:
    """How local workers start: ``fork`` on Linux, ``spawn`` elsewhere.

    A forked worker starts with its parent's imports, databases and compiled kernels (the parent
    warms once, :func:`_warm`), where a spawned one imports and loads them again: ~0.5 s of wall
    time per evaluation here, a quarter of a short one. Elsewhere (macOS) ``fork`` is unsafe
    beside the system's frameworks. The parent runs no thread when it forks (the progress bar's
    monitor thread is off: :func:`_bar`).
    """
    import sys

    return "fork" if sys.platform.startswith("linux") else "spawn"


@dataclass
class EvalResult:
    """Records of every run and their summaries (see :func:`~startrack.app.evaluate.stats.summarize`).

    ``false_records`` and ``false_summary`` are the false-match Monte-Carlo's
    (:mod:`startrack.app.evaluate.falsematch`; empty when ``config.false_fields`` is 0).
    """

    config: EvalConfig
    tests: list  # TestCase.describe() of each test
    records: list = field(repr=False)
    summary: list = field(default_factory=list)
    peers: list = field(default_factory=list)
    wall_s: float = 0.0
    workers: int = 1
    code: dict = field(default_factory=dict)  # code_version() when the evaluation started
    code_changed: bool = False  # the checkout's commit or modified files changed while it ran
    false_records: list = field(default_factory=list, repr=False)
    false_summary: list = field(default_factory=list)
    complete: bool = True  # False: stopped part-way (see EvaluationIncomplete)
    resumed_chunks: int = 0  # chunk files an evaluation resumed from

    def rows(
        self, level: str | None = None, table: str | None = None, test: int | None = None, algorithm: str | None = None
    ) -> list[dict]:
        """Summary rows matching the given keys."""
        return [
            r
            for r in self.summary
            if (level is None or r["level"] == level)
            and (table is None or r["table"] == table)
            and (test is None or r["test"] == test)
            and (algorithm is None or r["algorithm"] == algorithm)
        ]


def _segments(todo: list[int], chunk: int) -> list[range]:
    """Runs ``todo`` (sorted) as ranges of consecutive runs, at most ``chunk`` long."""
    out, i = [], 0
    while i < len(todo):
        j = i
        while j + 1 < len(todo) and todo[j + 1] == todo[j] + 1 and j + 1 - i < chunk:
            j += 1
        out.append(range(todo[i], todo[j] + 1))
        i = j + 1
    return out


def default_chunk_runs(n: int, workers: int) -> int:
    """Runs per chunk when none is given: about four chunks per worker, at most 50 runs."""
    return max(1, min(50, n // (4 * workers) or 1))


def _tasks(cases, config: EvalConfig, workers: int, chunk_runs: int | None, done=frozenset()) -> list[tuple]:
    """(case, range, kind) chunks: the runs of every test, then its random fields; runs in ``done`` skipped."""
    tasks = []
    for kind in chunks.KINDS:
        n = chunks.count_of(config, kind)
        if not n:
            continue
        size = chunk_runs or default_chunk_runs(n, workers)
        for c in cases:
            todo = [r for r in range(n) if (kind, c.number, r) not in done]
            tasks += [(c, rr, kind) for rr in _segments(todo, size)]
    return tasks


def usable_cpus() -> int:
    """CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def cap_workers(workers: int) -> tuple[int, str]:
    """``(workers, "")``, or the CPU count and a message when ``workers`` exceeds it (local processes)."""
    n = usable_cpus()
    if workers > n:
        return n, f"--workers {workers}: capped at the {n} CPU(s) this machine gives the process"
    return workers, ""


def _stop_pool(ex: ProcessPoolExecutor, finished: bool) -> None:
    """Shut the pool down; when it did not finish (Ctrl-C, an error), cancel what is left and end its processes."""
    if finished:
        ex.shutdown()
        return
    procs = list((getattr(ex, "_processes", None) or {}).values())
    ex.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        p.terminate()
    for p in procs:
        p.join(timeout=5)


def _local_results(tasks, config: EvalConfig, cases, workers: int):
    """Yield ``(task, records)`` as chunks finish: here (``workers == 1``) or in worker processes."""
    method = "here" if workers == 1 else _start_method()
    limiter = None
    try:
        if method != "spawn":
            _warm(config, cases)
            # after the warm-up: it loads scipy's BLAS as well, which the limit must cover
            limiter = state.limit_blas_threads()
        if method == "here":
            for c, rr, kind in tasks:
                yield (c, rr, kind), _run_chunk(c, rr, config, kind)[1]
            return
        yield from _pool_results(tasks, config, cases, workers, method)
    finally:
        if limiter is not None:
            limiter.restore_original_limits()


def _pool_results(tasks, config: EvalConfig, cases, workers: int, method: str):
    """Yield ``(task, records)`` from a pool of ``workers`` processes started by ``method``."""
    import multiprocessing as mp

    ex = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=mp.get_context(method),
        initializer=_worker_init,
        initargs=(config, cases, True, True, method != "fork"),
    )
    finished = False
    try:
        # the processes start as work is submitted: one BLAS thread, Ctrl-C blocked from birth
        with updated_environ(state.SINGLE_THREAD_ENV), lifeline.children_without_sigint():
            futs = {ex.submit(_run_chunk, c, rr, config, kind): (c, rr, kind) for c, rr, kind in tasks}
        for f in as_completed(futs):
            yield futs[f], f.result()[1]
        finished = True
    finally:
        _stop_pool(ex, finished)


def _dask_chunk(config: EvalConfig, cases, warm_key: str, test: int, start: int, stop: int, kind: str) -> list:
    """A chunk on a Dask worker: the worker's solvers are built (and warmed) by its first chunk, then reused."""
    state.once(("warm", warm_key), partial(_worker_init, config, cases, False))  # also one BLAS thread
    case = next(c for c in cases if c.number == test)
    return _run_chunk(case, range(start, stop), config, kind)[1]


def _dask_results(tasks, config: EvalConfig, cases, client):
    """Yield ``(task, records)`` as the cluster's futures complete (chunks retried when a worker dies)."""
    import uuid

    from distributed import as_completed as dask_completed

    from startrack.app.distributed import TASK_RETRIES

    [config_f, cases_f] = client.scatter([config, list(cases)], broadcast=True, hash=False)
    warm_key = "-".join(chunks.config_hash(config, c) for c in cases)
    token = uuid.uuid4().hex[:8]
    futs = {
        client.submit(
            _dask_chunk,
            config_f,
            cases_f,
            warm_key,
            c.number,
            rr.start,
            rr.stop,
            kind,
            key=f"startrack-{kind}-test{c.number}-{rr.start}-{rr.stop}-{token}",
            retries=TASK_RETRIES,
        ): (c, rr, kind)
        for c, rr, kind in tasks
    }
    try:
        for f in dask_completed(list(futs)):
            task = futs.pop(f)
            yield task, f.result()
            f.release()
    finally:
        if futs:
            client.cancel(list(futs))


@contextmanager
def _backend(scheduler, workers: int, timeout_s: float, config: EvalConfig, cases):
    """``(results(tasks), n_workers)``: the local pool (``scheduler`` None) or a Dask cluster."""
    if scheduler is None:
        yield partial(_local_results, config=config, cases=cases, workers=workers), workers
        return
    from startrack.app.distributed import dask_client

    with dask_client(scheduler, workers, timeout_s) as client:
        n = max(1, sum(client.nthreads().values()))
        yield partial(_dask_results, config=config, cases=cases, client=client), n


def _collect(stream, got: dict, store, bar) -> int:
    """Gather the records of finished chunks (written to ``store`` as they come); chunks done."""
    from startrack.io_util import to_jsonable

    n = 0
    with closing(stream):
        for (case, rr, kind), recs in stream:
            recs = store.write(kind, case.number, rr, recs) if store is not None else to_jsonable(recs)
            got[kind] += recs
            bar.update(len(rr))
            n += 1
    return n


def _unique(records, key) -> list[dict]:
    """Records without repeats of ``key(record)`` (a chunk counted twice counts once), the first kept."""
    seen, out = set(), []
    for r in records:
        k = key(r)
        if k not in seen:
            seen.add(k)
            out.append(r)
    return out


def _run_key(r: dict) -> tuple:
    return (
        r["level"],
        r["table"],
        r["test"],
        r["run"],
        r["algorithm"],
        r["sigma_arcsec"] if r["sigma_arcsec"] is not None else -1.0,
    )


class EvaluationIncomplete(RuntimeError):
    """An evaluation stopped before its end (Ctrl-C, a chunk that failed on every retry).

    ``result`` holds the records of the chunks that finished (``result.complete`` is
    False); with an output folder they are in its chunk files too, and ``--resume``
    continues from them. ``interrupted`` is True for Ctrl-C.
    """

    def __init__(self, result: EvalResult, reason: str, interrupted: bool = False):
        super().__init__(reason)
        self.result, self.reason, self.interrupted = result, reason, interrupted


def evaluate(
    cases,
    config: EvalConfig,
    workers: int = 1,
    progress: bool = True,
    chunk_runs: int | None = None,
    *,
    scheduler=None,
    out_dir=None,
    resume: bool = False,
    timeout_s: float = 10.0,
) -> EvalResult:
    """Run every test of ``cases`` (from :func:`discover_tests`) ``config.runs`` times.

    Parameters
    ----------
    workers : int
        Local worker processes (``scheduler`` None; forked on Linux, they start with the databases
        this process loaded while warming up, spawned elsewhere each loads them once), or the
        workers of a ``scheduler="local"`` cluster.
    chunk_runs : int, optional
        Runs per chunk (default :func:`default_chunk_runs`).
    scheduler : str or distributed.Client, optional
        None: local processes; ``"local"``: a Dask ``LocalCluster``; ``tcp://HOST:PORT``: a running
        Dask scheduler (:func:`startrack.app.distributed.dask_client`).
    out_dir : path, optional
        Write every finished chunk's records to ``out_dir/chunks/``
        (:class:`~startrack.app.evaluate.chunks.ChunkStore`); without ``resume`` older chunk files
        are removed first.
    resume : bool
        Keep the matching chunk files of ``out_dir`` and run only the runs they lack.
    timeout_s : float
        Time allowed to connect to a scheduler (s).

    The records are sorted by (level, table, test, run, algorithm, σ) and each appears
    once, so they depend neither on the workers, the scheduler, the chunking nor on a
    resume. With ``config.false_fields`` > 0 the false-match Monte-Carlo runs as well.
    Raises :class:`EvaluationIncomplete` (with the finished chunks' records) when stopped
    part-way, and ``startrack.app.distributed.SchedulerError`` before any work when the
    scheduler cannot be reached.
    """
    from startrack.app.evaluate.report import code_version

    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    cases = list(cases)
    if not cases:
        raise ValueError("no tests to evaluate")
    store = chunks.ChunkStore(out_dir, cases, config) if out_dir is not None else None
    got, done, n_resumed = {k: [] for k in chunks.KINDS}, set(), 0
    if store is not None and resume:
        got, done, n_resumed = store.load()
    elif store is not None:
        store.clear()
    code = code_version()
    t0 = time.perf_counter()
    total = sum(chunks.count_of(config, k) for k in chunks.KINDS) * len(cases)
    with _backend(scheduler, workers, timeout_s, config, cases) as (results, n_workers):
        tasks = _tasks(cases, config, n_workers, chunk_runs, done)
        with _bar(total, len(done), progress) as bar:
            try:
                _collect(results(tasks), got, store, bar)
            except KeyboardInterrupt:
                raise EvaluationIncomplete(
                    _result(cases, config, got, workers, code, t0, False, n_resumed),
                    "interrupted (Ctrl-C)",
                    interrupted=True,
                ) from None
            except Exception as exc:  # noqa: BLE001 - the finished chunks are kept and reported
                raise EvaluationIncomplete(
                    _result(cases, config, got, workers, code, t0, False, n_resumed), f"{type(exc).__name__}: {exc}"
                ) from exc
    return _result(cases, config, got, workers, code, t0, True, n_resumed)


def _bar(total: int, initial: int, progress: bool):
    from tqdm import tqdm

    # this bar starts no monitor thread: local workers fork while it is open (:func:`_start_method`)
    interval, tqdm.monitor_interval = tqdm.monitor_interval, 0
    try:
        return tqdm(total=total, initial=initial, desc="evaluate", unit="run", disable=not progress, smoothing=0.05)
    finally:
        tqdm.monitor_interval = interval


def _result(cases, config, got, workers, code, t0, complete: bool, n_resumed: int) -> EvalResult:
    """The :class:`EvalResult` of the records gathered (sorted, each once)."""
    from startrack.app.evaluate.report import code_version

    wall = time.perf_counter() - t0
    records = sorted(_unique(got["runs"], _run_key), key=_run_key)
    false_records = falsematch.sort_records(_unique(got["false"], lambda r: (r["test"], r["field"], r["algorithm"])))
    peers = sorted({r["algorithm"][5:] for r in records if r["algorithm"].startswith("peer:")})
    # workers import code when they start (spawned) or first use it (forked), and Dask workers have their
    # own: a checkout edited meanwhile may mix versions
    changed = bool(code) and code_version() != code
    return EvalResult(
        config=config,
        tests=[c.describe() for c in cases],
        records=records,
        summary=summarize(records, paper_tests={c.number for c in cases if c.is_paper}),
        peers=peers,
        wall_s=wall,
        workers=workers,
        code=code,
        code_changed=changed,
        false_records=false_records,
        false_summary=falsematch.summarize_false(false_records),
        complete=complete,
        resumed_chunks=n_resumed,
    )


PARTIAL_NAME = "results.partial.json"


def write_partial(result: EvalResult, out_dir, command: str, reason: str) -> Path:
    """Write what an incomplete evaluation has (``OUT/results.partial.json``); its path.

    The summary covers only the runs that finished; ``runs_done`` says how many of
    ``runs_total``. ``--resume`` continues from the chunk files.
    """
    from startrack.io_util import atomic_write_json, to_jsonable

    path = Path(out_dir) / PARTIAL_NAME
    total = result.config.runs * len(result.tests)
    done = len({(r["test"], r["run"]) for r in result.records})
    atomic_write_json(
        path,
        to_jsonable(
            {
                "complete": False,
                "reason": reason,
                "command": command,
                "config": asdict(result.config),
                "tests": result.tests,
                "runs_done": done,
                "runs_total": total,
                "wall_s": result.wall_s,
                "summary": result.summary,
                "false_summary": result.false_summary,
                "records": result.records,
            }
        ),
    )
    return path
