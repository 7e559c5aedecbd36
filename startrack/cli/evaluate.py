"""``startrack evaluate``: the paper's Monte-Carlo tests (Tables 3 and 4, Figures 1–16), our metrics, peers."""

from __future__ import annotations

import shlex
import sys
import tempfile
from pathlib import Path

from startrack.cli import CliError, add_viz_options, viz_from_args
from startrack.cli.safety import check_output_folder

FALSE_FIELD_DEFAULTS = dict(
    false_fields=0, false_field_stars=(10, 60), false_dense_share=0.1, false_dense_max_stars=500
)
"""The false-match defaults of :class:`startrack.app.evaluate.EvalConfig` that the help quotes, repeated so that
``--help`` imports no part of the evaluation (tests/test_cli_imports.py checks they are equal)."""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "evaluate",
        help="run the paper's Monte-Carlo tests and write Tables 3/4, histograms and JSON",
        description="Run every test scene of a folder (e.g. scenes/paper/: the paper's Tests 1-8) --runs times "
        "with uniform random attitudes, identify with Pyramid (strict and with the paper's checks), NDSIA "
        "(paper's rule) and the improved auto chain, and write OUT/results.md (Table 3 and Table 4 "
        "layouts beside the paper's values, "
        "per-star precision/recall, attitude errors), OUT/results.json (every number) and attitude-"
        "error histograms OUT/fig_test<N>_<algorithm>.png. Results depend only on --seed, not on "
        "--workers.",
    )
    p.add_argument(
        "scenes",
        metavar="SCENES",
        help="folder of scene files or one scene file: test<N>.toml is Test N, other names are numbered "
        "after the highest N (one file alone: Test 1); packaged names work too (scenes/paper, paper/test3)",
    )
    p.add_argument("--runs", type=int, default=1000, help="runs per test (default 1000, as in the paper)")
    p.add_argument(
        "--level",
        choices=("vectors", "images", "both"),
        default="vectors",
        help="vectors: the paper's Eq. 2-3 model (default); images: render, centroid, identify "
        "(and run the installed peers); both",
    )
    p.add_argument("--tests", metavar="LIST", help="test numbers to run, e.g. 1,3,7 or 1-4 (default all)")
    p.add_argument(
        "--algorithms",
        default="pyramid,pyramid-paper,ndsia,auto",
        metavar="LIST",
        help="comma-separated, among pyramid (strict), pyramid-paper (the paper's checks only), "
        "ndsia (the paper's rule), auto (the improved chain); default all four",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="worker processes (default 1; local processes are capped at the CPU count); with "
        "--scheduler local, the local cluster's workers",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run on a Dask cluster: tcp://HOST:PORT of a running `dask scheduler`, or 'local' "
        "(a LocalCluster of --workers processes); default: local processes, no Dask "
        "(needs the distributed extra, see docs/scale.md)",
    )
    p.add_argument(
        "--connect-timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="seconds allowed to reach the --scheduler (default 10)",
    )
    p.add_argument(
        "--chunk-runs", type=int, metavar="N", help="runs per task (default: about 4 tasks per worker, at most 50 runs)"
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted evaluation from OUT/chunks/ (finished chunks of the same "
        "settings are kept; only the missing runs are run); without it OUT/chunks/ starts empty",
    )
    p.add_argument("--seed", type=int, default=0, help="run (test, r) uses numpy.random.default_rng([seed, test, r])")
    p.add_argument(
        "--sweep-test",
        type=int,
        default=None,
        help="test whose frames the Table 4 sweep re-runs with each selected Pyramid (default: the paper's "
        "Test 6, when it is among the tests; N: the test numbered N, whatever its scene; 0: no sweep)",
    )
    p.add_argument(
        "--sweep-sigmas",
        default="10,15,20,25,30,35,40",
        metavar="LIST",
        help="sigmas (arcsec) Pyramid assumes in the Table 4 sweep",
    )
    p.add_argument("--no-peers", action="store_true", help="do not run cedar-solve / tetra3rs at image level")
    p.add_argument("--peer-timeout-ms", type=float, default=2000.0, help="peers' time limit per frame")
    lo, hi = FALSE_FIELD_DEFAULTS["false_field_stars"]
    p.add_argument(
        "--tracking",
        type=int,
        default=0,
        metavar="N",
        help="also run N seeded sequences of each packaged tracking scene (scenes/sequence/: slow, fast, "
        "drifted) through `identify --track`'s tracker and add a tracking section "
        "(frames identified, wrong ids, tracked / lost-in-space time, rate error) (default 0: off)",
    )
    p.add_argument(
        "--false-fields",
        type=int,
        default=FALSE_FIELD_DEFAULTS["false_fields"],
        metavar="N",
        help=f"false-match Monte-Carlo: N random fields per test (points uniform over the nominal "
        f"imager, {lo}-{hi} of them, {100 * FALSE_FIELD_DEFAULTS['false_dense_share']:g} %% of the "
        f"fields dense with up to {FALSE_FIELD_DEFAULTS['false_dense_max_stars']}) given to every "
        f"selected algorithm and to auto; any identification is a false one "
        f"(default {FALSE_FIELD_DEFAULTS['false_fields']}: off)",
    )
    p.add_argument(
        "--extend",
        action="store_true",
        help="image level: also identify the remaining centroids by projection after a solve",
    )
    p.add_argument("-o", "--output", required=True, metavar="OUT/", help="output folder")
    p.add_argument(
        "--docs",
        action="store_true",
        help="write a documentation page: histograms in OUT/figures/, results.json without per-run "
        "records (e.g. -o docs/ for docs/results.md)",
    )
    p.add_argument("--no-figures", action="store_true", help="skip the histogram PNGs")
    p.add_argument(
        "-q",
        "--quiet",
        "--no-progress",
        dest="no_progress",
        action="store_true",
        help="no progress bar (--no-progress is the older name)",
    )
    add_viz_options(p)
    p.set_defaults(func=run)


def _list(text: str, what: str) -> list[str]:
    items = [s.strip() for s in str(text).split(",") if s.strip()]
    if not items:
        raise CliError(f"{what}: expected a comma-separated list, got {text!r}")
    return items


def canonical_command(args) -> str:
    """The command line that reproduces this evaluation (every option that changes a number spelled out)."""
    parts = ["startrack", "evaluate", args.scenes, "--runs", str(args.runs), "--level", args.level]
    if args.tests:
        parts += ["--tests", args.tests]
    parts += ["--algorithms", args.algorithms, "--seed", str(args.seed), "--workers", str(args.workers)]
    if args.sweep_test is not None:
        parts += ["--sweep-test", str(args.sweep_test)]
    if args.sweep_sigmas != "10,15,20,25,30,35,40":
        parts += ["--sweep-sigmas", args.sweep_sigmas]
    if args.no_peers:
        parts.append("--no-peers")
    if args.peer_timeout_ms != 2000.0:
        parts += ["--peer-timeout-ms", f"{args.peer_timeout_ms:g}"]
    if args.extend:
        parts.append("--extend")
    if args.false_fields:
        parts += ["--false-fields", str(args.false_fields)]
    if getattr(args, "tracking", 0):
        parts += ["--tracking", str(args.tracking)]
    parts += ["-o", args.output]
    if args.docs:
        parts.append("--docs")
    return shlex.join(parts)


def _check_writable(out: Path) -> None:
    """Create ``out`` and write a file there, before any work (a CliError naming the folder if not)."""
    if out.exists() and not out.is_dir():
        raise CliError(f"-o {out}: exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".startrack-write-test-"):
            pass
    except OSError as exc:
        raise CliError(f"-o {out}: cannot write there ({exc.strerror or exc})") from None


def _config(args):
    from startrack.app.evaluate import EvalConfig

    for name in ("runs", "workers"):
        if getattr(args, name) < 1:
            raise CliError(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.false_fields < 0:
        raise CliError(f"--false-fields must be >= 0, got {args.false_fields}")
    if args.tracking < 0:
        raise CliError(f"--tracking must be >= 0, got {args.tracking}")
    if args.chunk_runs is not None and args.chunk_runs < 1:
        raise CliError(f"--chunk-runs must be >= 1, got {args.chunk_runs}")
    if not args.connect_timeout > 0:
        raise CliError(f"--connect-timeout must be > 0 s, got {args.connect_timeout}")
    algorithms = tuple(_list(args.algorithms, "--algorithms"))
    try:
        sigmas = tuple(float(s) for s in _list(args.sweep_sigmas, "--sweep-sigmas"))
    except ValueError:
        raise CliError(f"--sweep-sigmas: expected numbers like 10,15,20, got {args.sweep_sigmas!r}") from None
    levels = ("vectors", "images") if args.level == "both" else (args.level,)
    try:
        return EvalConfig(
            runs=args.runs,
            levels=levels,
            algorithms=algorithms,
            seed=args.seed,
            sweep_test=(6 if args.sweep_test is None else args.sweep_test) or None,
            sweep_any_scene=args.sweep_test is not None,
            sweep_sigmas_arcsec=sigmas,
            peers=not args.no_peers,
            peer_timeout_ms=args.peer_timeout_ms,
            extend=args.extend,
            false_fields=args.false_fields,
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None


def _workers(args) -> int:
    """``--workers``, capped at the CPU count for local processes and a local cluster (with a message)."""
    from startrack.app.evaluate.runs import cap_workers

    if args.scheduler not in (None, "local"):
        return args.workers
    n, message = cap_workers(args.workers)
    if message:
        print(f"startrack evaluate: {message}", file=sys.stderr)
    return n


def _evaluate(cases, config, args, out: Path, workers: int):
    """Run the evaluation; an incomplete one writes OUT/results.partial.json and ends the command."""
    from startrack.app.distributed import DaskUnavailable, SchedulerError
    from startrack.app.evaluate.runs import EvaluationIncomplete, evaluate, write_partial

    try:
        return evaluate(
            cases,
            config,
            workers=workers,
            progress=not args.no_progress,
            chunk_runs=args.chunk_runs,
            scheduler=args.scheduler,
            out_dir=out,
            resume=args.resume,
            timeout_s=args.connect_timeout,
        )
    except (SchedulerError, DaskUnavailable) as exc:
        raise CliError(str(exc)) from None
    except EvaluationIncomplete as exc:
        path = write_partial(exc.result, out, canonical_command(args), exc.reason)
        done = len({(r["test"], r["run"]) for r in exc.result.records})
        print(
            f"startrack evaluate: {exc.reason}: stopped after {done} of {config.runs * len(cases)} runs; wrote "
            f"{path} (partial: no results.json/md); continue with the same command and --resume",
            file=sys.stderr,
        )
        raise _Stop(130 if exc.interrupted else 1) from None


class _Stop(Exception):
    """End the command with this exit code (the message is already printed)."""

    def __init__(self, code: int):
        super().__init__(code)
        self.code = code


def _add_tracking(paths: dict, args) -> None:
    """Run the tracking evaluation and add its section to results.md and its summary to results.json."""
    import json

    from startrack.app.evaluate.tracking import run_tracking_evaluation, tracking_markdown
    from startrack.io_util import atomic_write_json, atomic_write_text, to_jsonable

    print(f"startrack evaluate: tracking, {args.tracking} sequence(s) per scene", file=sys.stderr)
    summary = run_tracking_evaluation(runs=args.tracking, seed=args.seed)
    md = Path(paths["markdown"])
    atomic_write_text(md, md.read_text().rstrip() + "\n\n" + tracking_markdown(summary).strip() + "\n")
    js = Path(paths["json"])
    payload = json.loads(js.read_text())
    payload["tracking"] = summary
    atomic_write_json(js, to_jsonable(payload))


def run(args) -> int:
    from startrack.app.evaluate import discover_tests

    config = _config(args)
    if args.scheduler is not None:
        from startrack.app.distributed import SchedulerError, check_address

        try:
            args.scheduler = check_address(args.scheduler)
        except SchedulerError as exc:
            raise CliError(str(exc)) from None
    cases = discover_tests(args.scenes, args.tests)
    out = Path(args.output)
    _check_writable(out)
    _check_recording(args, cases, out)
    workers = _workers(args)
    where = f"Dask scheduler {args.scheduler}" if args.scheduler else f"{workers} worker(s)"
    print(
        f"startrack evaluate: {len(cases)} test(s) ({', '.join(str(c.number) for c in cases)}) x {args.runs} "
        f"runs, level {args.level}, algorithms {', '.join(config.algorithms)}, {where}",
        file=sys.stderr,
    )
    v = viz_from_args(args, "startrack evaluate")  # a viewer that cannot start is reported before any work
    try:
        return _run(args, cases, config, out, workers, v)
    finally:
        v.close()


def _check_recording(args, cases, out: Path) -> None:
    """Refuse a ``--rrd`` that is a scene file or a file of OUT/ (``CliError``), or in an unwritable folder."""
    from startrack.app.evaluate.runs import PARTIAL_NAME
    from startrack.cli.safety import check_outputs

    if getattr(args, "rrd", None) is None:
        return
    scenes = [Path(c.scene.source) for c in cases if Path(c.scene.source).is_file()]
    written = [out / n for n in ("results.md", "results.json", PARTIAL_NAME)]
    check_outputs({"scene file": scenes, "file this run writes": written}, {"--rrd": args.rrd})
    check_output_folder(args.rrd)


def _run(args, cases, config, out: Path, workers: int, v) -> int:
    try:
        return _run_and_report(args, cases, config, out, workers, v)
    except _Stop as stop:
        return stop.code
    except KeyboardInterrupt:
        # after the last run (the runs' own Ctrl-C is reported by _evaluate): the pool's end, the report
        print(
            f"startrack evaluate: interrupted (Ctrl-C) before the report was complete; the finished runs are in "
            f"{out / 'chunks'}: the same command with --resume writes it without running them again",
            file=sys.stderr,
        )
        return 130


def _run_and_report(args, cases, config, out: Path, workers: int, v) -> int:
    from startrack.app.evaluate import write_report
    from startrack.app.evaluate.runs import PARTIAL_NAME

    result = _evaluate(cases, config, args, out, workers)
    if result.resumed_chunks:
        print(
            f"startrack evaluate: resumed from {result.resumed_chunks} chunk file(s) in {out / 'chunks'}",
            file=sys.stderr,
        )
    paths = write_report(
        result,
        out,
        canonical_command(args),
        figures_subdir="figures" if args.docs else "",
        with_records=not args.docs,
        figures=not args.no_figures,
    )
    (out / PARTIAL_NAME).unlink(missing_ok=True)
    if args.tracking:
        _add_tracking(paths, args)
    _print_summary(result, config.levels)
    if v.enabled:
        from startrack.app.evaluate.recording import log_evaluation

        print("startrack evaluate: logging the summary and each test's first run to rerun", file=sys.stderr)
        log_evaluation(v, result, cases, config)
    print(
        f"wrote {paths['markdown']}, {paths['json']} and {len(paths['figures'])} figure(s) in {result.wall_s:.1f} s"
        + (f"; recording {v.rrd_path}" if v.rrd_path else ""),
        file=sys.stderr,
    )
    return 0


def _print_summary(result, levels) -> None:
    for level in levels:
        for row in result.rows(level=level, table="3"):
            print(
                f"{level:>7} test {row['test']} {row['algorithm']:>13}: n_id {row['n_id_pct']:6.1f} %  "
                f"n<3deg {row['n_lt3_pct']:6.1f} %  t_avg {row['t_avg_ms']:8.3f} ms  "
                f"precision {row['precision_pct']:6.2f} %  wrong {row['wrong_ids']}"
            )
    for row in result.false_summary:
        if row["test"] is None:
            print(
                f"  false matches {row['algorithm']:>13}: {row['identified']} of {row['fields']} random fields "
                f"identified ({row['identified_dense']} of {row['dense_fields']} dense)"
            )
    if result.code_changed:
        print(
            "startrack evaluate: warning: the code changed while the evaluation ran; rerun for consistent results",
            file=sys.stderr,
        )
    errors = [r for r in result.records if r.get("error")]
    if errors:
        print(
            f"startrack evaluate: warning: {len(errors)} identification(s) raised an exception (counted as failed), "
            f"e.g. {errors[0]['error']}",
            file=sys.stderr,
        )
