"""``startrack demo``: the main job on the packaged demo scene, end to end.

Simulates frames of a drifted camera (the demo scene), calibrates it from those
frames, prints the recovered camera beside the actual one, and writes the
calibrated ``.cameramodel``, a JSON report and a rerun recording.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="simulate the demo scene, calibrate it, compare with the truth",
                       description=__doc__.split("\n\n")[1].replace("\n", " "))
    p.add_argument("-o", "--output", default="out/demo", metavar="OUT/", help="output folder (default out/demo)")
    p.add_argument("--scene", default="demo", help="scene to use instead of the packaged demo")
    p.add_argument("--frames", type=int, help="number of frames (default: the scene's)")
    p.add_argument("--seed", type=int, help="random seed (default: the scene's)")
    p.add_argument("--model", choices=["pinhole", "opencv4", "opencv5"], default="pinhole")
    p.add_argument("--no-rrd", action="store_true", help="do not write the rerun recording")
    p.set_defaults(func=run)


def run(args) -> int:
    from startrack.app import viz
    from startrack.app.calibrate_folder import calibrate_folder
    from startrack.cli import simulate
    out = Path(args.output)
    frames = out / "frames"
    print(f"== 1/2 simulate {args.scene} -> {frames}/", flush=True)
    rc = simulate.run(argparse.Namespace(scene=args.scene, output=str(frames), frames=args.frames, seed=args.seed,
                                         quiet=False, rerun=False, rrd=None))
    if rc:
        return rc
    rrd = None if args.no_rrd else out / "demo.rrd"
    print(f"\n== 2/2 calibrate {frames}/ with its nominal camera", flush=True)
    v = viz.init("startrack demo", rrd=rrd) if rrd else viz.disabled()
    try:
        report = calibrate_folder(frames, frames / "nominal.cameramodel", out / "calibrated.cameramodel",
                                  model=args.model, report_path=out / "report.json", viz=v, progress=True)
    finally:
        v.close()
    print(report["summary_text"])
    print(f"report     {out / 'report.json'}" + (f"\nrecording  {rrd}  (view: rerun {rrd})" if rrd else ""))
    if not report["written"]:
        print("startrack demo: the calibration was not determined; no camera written", file=sys.stderr)
        return 1
    return 0
