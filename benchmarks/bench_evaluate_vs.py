"""`startrack evaluate` throughput against an earlier revision: runs per second at the same settings.

Issue 13 asks for ``startrack evaluate`` runs per second ≥ 3× those of the code the issue was measured on
(``BASELINE_REV``, the last commit before it was filed). This script checks the baseline revision out
into a temporary git worktree, gives each revision its own cache folder (warmed first by a small
evaluation, so that database builds are not timed), then runs the same command
``startrack evaluate scenes/paper/ --runs N --level L --workers W --seed 0 --no-peers --no-figures``
with each revision's own code and scene files, alternately (A, B, A, B: load on a shared machine
slows both alike), and prints the median wall times, runs per second (runs × tests over the
wall time of the whole process, start-up included) and their ratio, with the identification rate
of every summary row of both revisions side by side so that speed is compared at equal work.
Each run count of ``--runs`` is timed: the difference between two gives what an extra run costs
each revision, start-up and warm-up excluded, which is the ratio a long evaluation tends to.

Usage: .venv/bin/python benchmarks/bench_evaluate_vs.py [--rev aecb017] [--runs 50,200] [--levels vectors,images]
       [--workers 2] [--repeat 2] [--markdown docs/performance.md]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BASELINE_REV = "aecb017"  # 2026-12-12, the tree the speed issue's numbers were measured on
STAGES = ("render", "centroid", "identify", "calibrate")
SECTION = "## Evaluate throughput against the issue's baseline"
CLI = "import sys; from startrack.cli import main; sys.exit(main(sys.argv[1:]))"


def checkout(rev: str, into: Path) -> Path:
    """A worktree of ``rev`` at ``into`` whose stage folders import as ``startrack.<stage>`` from PYTHONPATH.

    The packages map ``startrack.render`` to the top-level ``render/`` folder (pyproject's package-dir);
    an uninstalled checkout gets the same by links inside ``startrack/``.
    """
    subprocess.run(
        ["git", "-C", str(ROOT), "worktree", "add", "--detach", "-f", str(into), rev], check=True, capture_output=True
    )
    for stage in STAGES:
        link = into / "startrack" / stage
        if (into / stage).is_dir() and not link.exists():
            link.symlink_to(Path("..") / stage)
    return into


def run_evaluate(code: Path, cache: Path, out: Path, runs: int, level: str, workers: int) -> float:
    """Wall seconds of one ``startrack evaluate`` process of the code at ``code`` (its own scenes)."""
    env = dict(os.environ, PYTHONPATH=str(code), STARTRACK_CACHE_DIR=str(cache))
    cmd = [
        sys.executable,
        "-c",
        CLI,
        "evaluate",
        str(code / "scenes" / "paper"),
        "--runs",
        str(runs),
        "--level",
        level,
        "--workers",
        str(workers),
        "--seed",
        "0",
        "--no-peers",
        "--no-figures",
        "--no-progress",
        "-o",
        str(out),
    ]
    t0 = time.perf_counter()
    # the cwd is outside both trees: a cwd holding a startrack/ folder would shadow PYTHONPATH
    done = subprocess.run(cmd, env=env, cwd=tempfile.gettempdir(), capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"evaluate failed ({code}):\n{done.stderr[-2000:]}")
    return wall


def summary_rates(out: Path) -> dict:
    """``{(level, table, test, algorithm, σ): identification rate %}`` of an evaluation's results.json."""
    rows = json.loads((out / "results.json").read_text())["summary"]
    return {
        (r["level"], str(r.get("table")), int(r["test"]), r["algorithm"], r.get("sigma_arcsec")): r.get("n_id_pct")
        for r in rows
    }


def measure(args, base_code: Path, tmp: Path) -> tuple[list[dict], list[str]]:
    """Per level and run count: median wall times of both revisions (alternating) and the rows' rates compared."""
    codes = {"baseline": base_code, "current": ROOT}
    caches = {k: tmp / f"cache_{k}" for k in codes}
    for k, code in codes.items():  # databases and kernels built before anything is timed
        print(f"warming {k} ({code}) ...", flush=True)
        run_evaluate(code, caches[k], tmp / f"warm_{k}", 2, "both", args.workers)
    rows, notes = [], []
    for level in args.levels.split(","):
        for runs in args.runs:
            walls = {k: [] for k in codes}
            for rep in range(args.repeat):
                for k in codes if rep % 2 == 0 else reversed(list(codes)):
                    out = tmp / f"{k}_{level}_{runs}_{rep}"
                    walls[k].append(run_evaluate(codes[k], caches[k], out, runs, level, args.workers))
                    print(f"  {level} {runs} runs {k} rep {rep}: {walls[k][-1]:.1f} s", flush=True)
            rates = {k: summary_rates(tmp / f"{k}_{level}_{runs}_0") for k in codes}
            n_tests = len({key[2] for key in rates["current"]})
            med = {k: statistics.median(w) for k, w in walls.items()}
            rows.append(
                {
                    "level": level,
                    "runs_per_test": runs,
                    "runs": runs * n_tests,
                    "wall_s": med,
                    "runs_per_s": {k: runs * n_tests / med[k] for k in codes},
                    "ratio": med["baseline"] / med["current"],
                }
            )
            notes.append(_rate_note(f"{level}, {runs} runs", rates))
        notes += _marginal_notes([r for r in rows if r["level"] == level])
    return rows, notes


def _rate_note(label: str, rates: dict) -> str:
    """The summary rows whose identification rate differs between the revisions."""
    common = sorted(set(rates["baseline"]) & set(rates["current"]))
    differ = [
        (key, rates["baseline"][key], rates["current"][key])
        for key in common
        if rates["baseline"][key] != rates["current"][key]
    ]
    return f"{label}: {len(common)} summary rows in both; identification rate differs in {len(differ)}" + "".join(
        f"; table {tb} test {t} {a} σ {sg}″: {x}% → {y}%" for (_, tb, t, a, sg), x, y in differ
    )


def _marginal_notes(rows: list[dict]) -> list[str]:
    """Per pair of run counts of one level: the wall time an extra run costs each revision (start-up and
    warm-up cancel out), and their ratio: what runs per second tend to in a long evaluation."""
    out = []
    for a, b in zip(rows, rows[1:]):
        extra = b["runs"] - a["runs"]
        if extra <= 0:
            continue
        ms = {k: (b["wall_s"][k] - a["wall_s"][k]) / extra * 1e3 for k in ("baseline", "current")}
        ratio = ms["baseline"] / ms["current"] if ms["current"] > 0 else float("nan")
        out.append(
            f"{a['level']}, from {a['runs_per_test']} to {b['runs_per_test']} runs: an extra run × test costs "
            f"{ms['baseline']:.2f} ms (baseline) and {ms['current']:.2f} ms (current) of wall time, "
            f"{ratio:.2f}× (start-up and warm-up excluded: the ratio of a long evaluation)"
        )
    return out


def table(rows: list[dict]) -> list[str]:
    """The measurements as markdown lines."""
    out = [
        "| level | runs per test | runs (runs × tests) | baseline wall s | current wall s | baseline runs/s | "
        "current runs/s | current / baseline | target ≥ 3× |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        w, s = r["wall_s"], r["runs_per_s"]
        out.append(
            f"| {r['level']} | {r['runs_per_test']} | {r['runs']} | {w['baseline']:.1f} | {w['current']:.1f} | "
            f"{s['baseline']:.1f} | {s['current']:.1f} | {r['ratio']:.2f}× | {'met' if r['ratio'] >= 3 else 'missed'} |"
        )
    return out


def write_section(path: Path, lines: list[str]) -> None:
    """Replace (or append) this script's section of ``path``, keeping every other section."""
    text = path.read_text(encoding="utf-8") if path.exists() else ""
    head, sep, rest = text.partition("\n" + SECTION)
    if sep:  # drop the old section up to the next "## "
        nxt = rest.find("\n## ")
        rest = rest[nxt:] if nxt >= 0 else ""
    path.write_text(head.rstrip() + "\n\n" + "\n".join(lines).rstrip() + "\n" + rest, encoding="utf-8")


def _run_counts(text: str) -> list[int]:
    """``"50,200"`` -> ``[50, 200]`` (ascending, each at least 1)."""
    try:
        counts = sorted({int(t) for t in text.split(",") if t.strip()})
    except ValueError:
        raise argparse.ArgumentTypeError(f"runs must be comma-separated integers, got {text!r}") from None
    if not counts or counts[0] < 1:
        raise argparse.ArgumentTypeError(f"runs must be at least 1, got {text!r}")
    return counts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rev", default=BASELINE_REV, help=f"the baseline revision (default {BASELINE_REV})")
    ap.add_argument(
        "--runs",
        type=_run_counts,
        default=[50, 200],
        help="runs per test, comma-separated: each count is timed (default 50,200: the second pair of times "
        "gives the cost of an extra run, without start-up)",
    )
    ap.add_argument("--levels", default="vectors,images", help="levels, each timed on its own (default both)")
    ap.add_argument("--workers", type=int, default=2, help="worker processes of each evaluation (default 2)")
    ap.add_argument("--repeat", type=int, default=2, help="timed evaluations per revision and level (default 2)")
    ap.add_argument("--markdown", metavar="FILE.md", help="also write the section into this page")
    args = ap.parse_args(argv)
    if args.repeat < 1 or args.workers < 1:
        ap.error("--runs, --repeat and --workers must be at least 1")
    started = datetime.datetime.now(datetime.UTC)
    head = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    with tempfile.TemporaryDirectory(prefix="bench_evaluate_vs_") as tmp_name:
        tmp = Path(tmp_name)
        base = checkout(args.rev, tmp / "baseline")
        try:
            rows, notes = measure(args, base, tmp)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)], capture_output=True)
    command = "python benchmarks/bench_evaluate_vs.py " + " ".join(argv if argv is not None else sys.argv[1:])
    lines = [
        SECTION,
        "",
        f"Generated by `{command.strip()}` on {head} against {args.rev}, {started:%Y-%m-%d %H:%M} UTC, "
        f"{os.cpu_count()} CPU(s): `startrack evaluate scenes/paper/ --runs RUNS --level LEVEL --workers "
        f"{args.workers} --seed 0 --no-peers --no-figures`, each revision with its own code, scenes and warm "
        f"cache, median of {args.repeat} alternating whole-process runs (start-up included).",
        "",
        *table(rows),
        "",
        *[f"- {n}" for n in notes],
    ]
    print("\n".join(lines))
    if args.markdown:
        write_section(Path(args.markdown), lines)
        print(f"wrote {args.markdown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
