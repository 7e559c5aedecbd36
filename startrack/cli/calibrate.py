"""``startrack calibrate``: recover focal length and optical axis (and distortion) from a folder of frames."""
from __future__ import annotations

import sys
from pathlib import Path

from startrack.cli import CliError, add_viz_options, viz_from_args
from startrack.cli.solver_options import add_solver_options, solver_config


def add_parser(sub) -> None:
    p = sub.add_parser("calibrate", help="recover f, cx, cy (and distortion) from star images",
                       description="Centroid and identify every image of DIR with the nominal camera (Pyramid, "
                                   "then NDSIA), fit the intrinsics shared by all frames and each frame's attitude, "
                                   "write the calibrated mrcal .cameramodel, then re-identify with it. "
                                   "No camera is written (exit 1) when the estimate is not determined or the frames "
                                   "are not consistent with one camera (per-frame fits that disagree beyond their σ, "
                                   "or joint residuals far above the frames' own).")
    p.add_argument("folder", metavar="DIR", help="folder of PNG/TIFF/FITS frames (a simulate output works as is)")
    p.add_argument("--camera", metavar="NOMINAL.cameramodel",
                   help="nominal camera (default: DIR/nominal.cameramodel)")
    p.add_argument("-o", "--output", metavar="CALIBRATED.cameramodel",
                   help="calibrated camera file (default: DIR/calibrated.cameramodel)")
    p.add_argument("--model", choices=["pinhole", "opencv4", "opencv5"], default="pinhole",
                   help="lens model to fit (default pinhole)")
    p.add_argument("--fxfy", action="store_true", help="fit fx and fy separately (default: one f)")
    p.add_argument("--report", metavar="report.json",
                   help="full report as JSON (default: report.json beside the calibrated camera); always written, "
                        "with the one-camera consistency test of the frames")
    add_solver_options(p)
    add_viz_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from startrack.app.calibrate_folder import calibrate_folder
    folder = Path(args.folder)
    if not folder.is_dir():
        raise CliError(f"{folder}: not a folder")
    cam_path = Path(args.camera) if args.camera else folder / "nominal.cameramodel"
    if not cam_path.is_file():
        raise CliError(f"no nominal camera: {cam_path} does not exist (give --camera NOMINAL.cameramodel)")
    out = Path(args.output) if args.output else folder / "calibrated.cameramodel"
    v = viz_from_args(args, "startrack calibrate")
    try:
        report = calibrate_folder(folder, cam_path, out, model=args.model, fit_fxfy_separately=args.fxfy,
                                  config=solver_config(args), report_path=args.report, viz=v, progress=True)
    finally:
        v.close()
    print(report["summary_text"])
    if not report["written"]:
        print(f"startrack calibrate: {out} not written: {'; '.join(report['not_written'])}", file=sys.stderr)
        return 1
    return 0
