"""Scale-out of `startrack evaluate`: runs per second against workers, local processes and a Dask cluster.

Prints one row per (backend, workers): the wall time of ``--runs`` vector-level runs of
the chosen paper tests, the runs per second in steady state (the Dask cluster is started
and its workers warmed by a first evaluation that is not timed; the local pool starts its
processes in every evaluation, so its row includes that start-up, shown apart in the
"startup s" column), the chunk size chosen (:func:`startrack.app.evaluate.runs.default_chunk_runs`)
and whether the summary equals the first row's (timings aside). More workers than
cores are simulated by more worker processes on the same cores.

Then the overhead per chunk on the Dask cluster: the same runs in chunks of one run
against one chunk per worker (the difference in worker time per extra chunk), and the round trip of
an empty task.

Usage: .venv/bin/python benchmarks/bench_scale.py [--runs 200] [--tests 1] [--algorithms pyramid,ndsia]
       [--workers 1,2,4]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

from startrack.app.evaluate import EvalConfig, discover_tests, evaluate
from startrack.app.evaluate.runs import default_chunk_runs, usable_cpus


def _strip(rows) -> str:
    drop = ("time_ms", "centroid_ms", "t_avg_ms", "t_median_ms")
    return json.dumps([{k: v for k, v in r.items() if k not in drop} for r in rows], sort_keys=True)


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def _row(backend, w, n_runs, wall, startup, chunk, same) -> None:
    print(f"{backend:>12} {w:>7} {n_runs:>5} {wall:>7.1f} {startup:>9} {n_runs / wall:>7.1f} {chunk:>5} {same:>6}")


def _pool_rows(cases, cfg, workers, n_runs, base):
    for w in workers:
        if w > usable_cpus():
            continue  # the CLI caps local processes at the CPU count
        _, startup = _timed(lambda w=w: evaluate(cases, replace(cfg, runs=1), workers=w, progress=False))
        res, wall = _timed(lambda w=w: evaluate(cases, cfg, workers=w, progress=False))
        base = base or _strip(res.summary)
        _row(
            "processes",
            w,
            n_runs,
            wall,
            f"{startup:.1f}",
            default_chunk_runs(cfg.runs, w),
            "yes" if _strip(res.summary) == base else "NO",
        )
    return base


def _dask_rows(cases, cfg, workers, n_runs, base):
    from startrack.app.distributed import dask_client

    for w in workers:
        with dask_client("local", w) as client:
            _, startup = _timed(lambda: evaluate(cases, cfg, progress=False, scheduler=client))  # warms workers
            res, wall = _timed(lambda: evaluate(cases, cfg, progress=False, scheduler=client))
            _row(
                "dask local",
                w,
                n_runs,
                wall,
                f"({startup:.1f})",
                default_chunk_runs(cfg.runs, w),
                "yes" if _strip(res.summary) == base else "NO",
            )
            if w == max(workers):
                _chunk_overhead(client, cases, cfg, n_runs)


def _chunk_overhead(client, cases, cfg, n_runs) -> None:
    """Worker time per extra chunk: chunks of one run against one chunk per worker (all workers busy in both)."""
    w = len(client.nthreads())
    big_runs = -(-cfg.runs // w)
    _, one = _timed(lambda: evaluate(cases, cfg, progress=False, scheduler=client, chunk_runs=1))
    _, big = _timed(lambda: evaluate(cases, cfg, progress=False, scheduler=client, chunk_runs=big_runs))
    n_one, n_big = n_runs, -(-cfg.runs // big_runs) * len(cases)
    print(
        f"\nDask, {w} workers: chunks of 1 run {one:.2f} s ({n_one} chunks), of {big_runs} runs {big:.2f} s "
        f"({n_big} chunks): {1e3 * (one - big) * w / max(n_one - n_big, 1):.1f} ms of worker time per extra chunk"
    )
    futs = [client.submit(int, i, pure=False) for i in range(200)]
    t0 = time.perf_counter()
    client.gather(futs)
    t_sub = time.perf_counter() - t0
    t0 = time.perf_counter()
    client.gather([client.submit(int, i, pure=False) for i in range(200)])
    print(
        f"empty task: {1e3 * (time.perf_counter() - t0) / 200:.2f} ms per task submitted and gathered "
        f"(200 tasks; first batch {1e3 * t_sub / 200:.2f} ms)"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200, help="runs per test (vector level)")
    ap.add_argument("--tests", default="1")
    ap.add_argument("--algorithms", default="pyramid,ndsia")
    ap.add_argument("--workers", default="1,2,4")
    args = ap.parse_args(argv)
    cases = discover_tests("scenes/paper", args.tests)
    cfg = EvalConfig(runs=args.runs, algorithms=tuple(args.algorithms.split(",")), sweep_test=None)
    workers = [int(w) for w in args.workers.split(",")]
    n_runs = args.runs * len(cases)
    print(f"{usable_cpus()} CPU(s); tests {args.tests}, algorithms {args.algorithms}, vector level")
    print(
        f"{'backend':>12} {'workers':>7} {'runs':>5} {'wall s':>7} {'startup s':>9} {'runs/s':>7} {'chunk':>5} "
        f"{'same':>6}"
    )
    base = _pool_rows(cases, cfg, workers, n_runs, None)
    _dask_rows(cases, cfg, workers, n_runs, base)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
