"""``startrack demo``: the main job on the packaged demo scene, end to end.

Simulates frames of a drifted camera (the demo scene), calibrates it from those
frames, prints the recovered camera beside the actual one, and writes the
calibrated ``.cameramodel``, a JSON report and a rerun recording.

The frames go to ``OUT/frames/`` with the data safety of ``startrack simulate`` (a
folder of another scene or other frames is refused unless ``--overwrite``); the
recording is ``OUT/demo.rrd`` unless ``--rrd FILE``, ``--rerun`` (a live viewer) or
``--no-rrd`` says otherwise.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from startrack.cli import CliError, add_viz_options
from startrack.cli.safety import add_quiet_option, check_outputs, epilog, wrap


def add_parser(sub) -> None:
    from startrack.cli.calibrate import MODELS

    p = sub.add_parser(
        "demo",
        help="simulate the demo scene, calibrate it, compare with the truth",
        description=wrap(__doc__.split("\n\n")[1]),
        epilog=epilog(
            "it wrote the frames, the calibrated camera and the report",
            "the calibration was not determined (no camera written)",
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("-o", "--output", default="out/demo", metavar="OUT/", help="output folder (default out/demo)")
    p.add_argument("--scene", default="demo", help="scene to use instead of the packaged demo")
    p.add_argument("--frames", type=int, help="number of frames (default: the scene's)")
    p.add_argument("--seed", type=int, help="random seed (default: the scene's)")
    p.add_argument("--model", choices=MODELS, default="pinhole", help="lens model to fit (default pinhole)")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the frames of OUT/frames/ when they are of another scene or frame count",
    )
    p.add_argument("--no-rrd", action="store_true", help="do not write the rerun recording (default OUT/demo.rrd)")
    add_quiet_option(p, "no progress bars or summary")
    add_viz_options(p)
    p.set_defaults(func=run)


def _recording(args, out: Path):
    """(rrd path or None, spawn a viewer?) that the options ask for; ``CliError`` for --no-rrd with --rrd/--rerun."""
    if args.no_rrd and (args.rrd or args.rerun):
        raise CliError("--no-rrd contradicts --rrd/--rerun: give one of them")
    if args.no_rrd:
        return None, False
    if args.rerun:
        return None, True
    return (Path(args.rrd) if args.rrd else out / "demo.rrd"), False


def _log_truth(v, frames: Path) -> None:
    """The simulated truth of every frame (true stars, spikes, attitude) beside what calibrate logs."""
    import json

    from startrack.app import viz

    if not v.enabled:
        return
    for i, path in enumerate(sorted(frames.glob("frame_*.json"))):
        viz.log_frame(v, i, None, json.loads(path.read_text()), prefix="truth")


def run(args) -> int:
    from startrack.app import viz
    from startrack.app.calibrate_folder import calibrate_folder
    from startrack.cli import simulate

    out = Path(args.output)
    frames = out / "frames"
    cal_path, report_path = out / "calibrated.cameramodel", out / "report.json"
    rrd, spawn = _recording(args, out)
    existing = sorted(frames.iterdir()) if frames.is_dir() else []
    check_outputs({"frame file": existing}, {"calibrated camera": cal_path, "report": report_path, "--rrd": rrd})
    say = (lambda *a, **k: None) if args.quiet else print
    say(f"== 1/2 simulate {args.scene} -> {frames}/", flush=True)
    rc = simulate.run(
        argparse.Namespace(
            scene=args.scene,
            output=str(frames),
            frames=args.frames,
            seed=args.seed,
            overwrite=args.overwrite,
            quiet=args.quiet,
            rerun=False,
            rrd=None,
        )
    )
    if rc:
        return rc
    say(f"\n== 2/2 calibrate {frames}/ with its nominal camera", flush=True)
    try:
        v = viz.init("startrack demo", rrd=rrd, spawn=spawn)
    except RuntimeError as exc:
        raise CliError(str(exc)) from exc
    try:
        _log_truth(v, frames)
        report = calibrate_folder(
            frames,
            frames / "nominal.cameramodel",
            cal_path,
            model=args.model,
            report_path=report_path,
            viz=v,
            progress=not args.quiet,
        )
    finally:
        v.close()
    say(report["summary_text"])
    say(f"report     {report_path}" + (f"\nrecording  {rrd}  (view: rerun {rrd})" if rrd else ""))
    if not report["written"]:
        print("startrack demo: the calibration was not determined; no camera written", file=sys.stderr)
        return 1
    return 0
