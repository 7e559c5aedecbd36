"""Throughput of `startrack evaluate`: runs per second per level and worker count, and what a run costs.

Prints, for the vector and the image level, the wall time of ``--runs-vectors``
/ ``--runs-images`` runs of the chosen paper tests (all four algorithms, the
Table 4 sweeps when Test 6 is included, peers at image level) with 1 and 2
worker processes, the runs per second (start-up included: with worker
processes every evaluation starts its pool, imports and builds databases; the
"startup" column is a one-run evaluation's wall time), and whether the results
(timings aside) are identical for both worker counts ("NO" is expected only
when an identification ran out of a time budget or the code changed meanwhile:
both are printed).
The mean identification time per algorithm and the centroiding time per frame
come from the same runs.

Usage: .venv/bin/python benchmarks/bench_evaluate.py [--runs-vectors 300] [--runs-images 50] [--tests 1,6]
       [--levels vectors,images]
       [--workers 1,2]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from startrack.app.evaluate import EvalConfig, discover_tests, evaluate


def _strip(rows):
    drop = ("time_ms", "centroid_ms", "t_avg_ms", "t_median_ms")
    return json.dumps([{k: v for k, v in r.items() if k not in drop} for r in rows], sort_keys=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs-vectors", type=int, default=300, help="runs per test at the vector level")
    ap.add_argument("--runs-images", type=int, default=50, help="runs per test at the image level")
    ap.add_argument("--tests", default="1,6")
    ap.add_argument("--levels", default="vectors,images")
    ap.add_argument("--workers", default="1,2")
    args = ap.parse_args(argv)
    cases = discover_tests("scenes/paper", args.tests)
    workers = [int(w) for w in args.workers.split(",")]
    print(
        f"{'level':>8} {'workers':>7} {'runs':>5} {'wall s':>7} {'startup s':>9} {'runs/s':>7} {'same as 1 worker':>16}"
    )
    details = {}
    for level in args.levels.split(","):
        runs = args.runs_vectors if level == "vectors" else args.runs_images
        cfg = EvalConfig(runs=runs, levels=(level,), peers=True)
        base = None
        for w in workers:
            # start-up (processes, imports, databases, numba) shown by a one-run evaluation; with one worker
            # the databases then stay in this process, so the timed evaluation has no start-up; with worker
            # processes every evaluation starts a new pool, so its wall time includes one
            t0 = time.perf_counter()
            evaluate(cases, EvalConfig(runs=1, levels=(level,), peers=True), workers=w, progress=False)
            startup = time.perf_counter() - t0
            t0 = time.perf_counter()
            res = evaluate(cases, cfg, workers=w, progress=False)
            wall = time.perf_counter() - t0
            n = len(cases) * runs
            rate = n / wall
            same = "—"
            # peers have time limits, so only our algorithms are compared across worker counts
            ours = [r for r in res.records if r["table"] != "peers"]
            if base is None:
                base = ours
                details[level] = res
            else:
                same = "yes" if _strip(ours) == _strip(base) else "NO"
                if res.code_changed:
                    same += " (code changed meanwhile)"
                budget = sum(r["time_budget_failures"] for r in res.summary)
                if budget:
                    same += f" ({budget} time-budget failures)"
            print(f"{level:>8} {w:>7} {runs:>5} {wall:>7.1f} {startup:>9.1f} {rate:>7.1f} {same:>16}", flush=True)
    for level, res in details.items():
        print(f"\n{level} level, mean time per run (ms), 1 worker:")
        for row in res.rows(level=level):
            if row["table"] in ("3", "peers"):
                print(f"  test {row['test']} {row['algorithm']:>18}: {row['t_avg_ms']:8.3f}")
        if level == "images":
            c = [r["centroid_ms"] for r in res.records if r["level"] == "images" and r["algorithm"] == "pyramid"]
            if c:
                print(f"  centroiding (once per frame): {np.mean(c):.1f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
