"""``startrack calibrate``: recover focal length and optical axis (and distortion) from a folder of frames.

Data safety: every output (the camera, the report, the recording) is checked against every input
(the images, their truth JSON, the nominal and actual cameras, the scene copy, centroid files) and
against the other outputs, resolved, before anything is read; the nominal camera may be replaced
only with ``--overwrite``.
"""

from __future__ import annotations

import argparse
import sys
from contextlib import contextmanager
from pathlib import Path

from startrack.cli import CliError, add_viz_options, viz_from_args
from startrack.cli.centroid_options import OptionError, add_centroid_tuning, centroid_tuning, check_centroid_tuning
from startrack.cli.safety import add_quiet_option, check_outputs, epilog, wrap
from startrack.cli.solver_options import add_solver_options, solver_config

MODELS = ("auto", "pinhole", "opencv4", "opencv5", "opencv8")
"""The ``--model`` choices: ``auto`` (chosen by cross-validation) or a lens model the joint fit can estimate."""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "calibrate",
        help="recover f, cx, cy (and distortion) from star images",
        description=wrap(
            "Centroid and identify every image of DIR with the nominal camera (Pyramid, "
            "then NDSIA), fit the intrinsics shared by all frames and each frame's attitude, "
            "write the calibrated mrcal .cameramodel, then re-identify with it. The lens model "
            "is chosen by cross-validation (--model auto); a principal point or distortion term "
            "the stars "
            "determine weakly is fitted with a prior and a warning. "
            "No camera is written (exit 1) when the estimate is not determined, the frames "
            "are not consistent with one camera (per-frame fits that disagree beyond their σ, "
            "or joint residuals far above the frames' own), or the calibrated camera identifies "
            "the frames worse than the nominal one (fewer frames with Pyramid or the default "
            "method, or a larger reprojection RMS on the stars both identify; --force writes it). "
            "Frames that cannot be read or identified are reported and skipped."
        ),
        epilog=epilog(
            "it wrote the calibrated camera (frames it could not identify are reported, not an error)",
            "it refused to write a camera (not determined, frames not of one camera, worse than the nominal "
            "camera) or the fit failed",
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("folder", metavar="DIR", help="folder of PNG/TIFF/FITS frames (a simulate output works as is)")
    p.add_argument("--camera", metavar="NOMINAL.cameramodel", help="nominal camera (default: DIR/nominal.cameramodel)")
    p.add_argument(
        "--centroids",
        action="append",
        default=[],
        metavar="FILE.json",
        help="centroid lists instead of the images of DIR: a JSON list of {x, y[, flux]} per file, or "
        "the output of `startrack centroid --json` (one frame per image); repeatable",
    )
    p.add_argument(
        "-o",
        "--output",
        metavar="CALIBRATED.cameramodel",
        help="calibrated camera file (default: DIR/calibrated.cameramodel)",
    )
    p.add_argument(
        "--model",
        choices=MODELS,
        default="auto",
        help="lens model to fit; auto (default): fit pinhole, opencv4, opencv5 (and opencv8 when stars "
        "reach the corners) and choose by held-out reprojection RMS (k-fold by frame); the comparison "
        "table is printed and reported",
    )
    p.add_argument("--fxfy", action="store_true", help="fit fx and fy separately (default: one f)")
    p.add_argument(
        "--fit",
        choices=("all", "f"),
        default="all",
        help="f: fit the focal length only (principal point and distortion kept at the nominal camera's; "
        "for narrow fields); all (default): every term of the model",
    )
    p.add_argument(
        "--fix-principal-point", action="store_true", help="keep the principal point at the nominal camera's"
    )
    p.add_argument(
        "--no-priors",
        action="store_true",
        help="refuse (write nothing) when the principal point or a distortion term is weakly determined, "
        "instead of fitting it with a prior (nominal ± --oa-uncertainty-px for the principal point, "
        "± 0.05 for radial and ± 0.01 for tangential terms)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="write the calibrated camera even when it identifies the calibration frames worse than the "
        "nominal camera (fewer frames, or a reprojection RMS more than 5 %% larger on the stars both "
        "identify); the report and the model's note carry the warning",
    )
    p.add_argument(
        "--report",
        metavar="report.json",
        help="full report as JSON (default: report.json beside the calibrated camera); always written, "
        "with the one-camera consistency test of the frames",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="let -o replace the nominal camera file (never an image, truth or centroid file)",
    )
    add_quiet_option(p, "no progress bars or summary")
    add_solver_options(p)
    add_centroid_tuning(p, "centroiding (as in startrack centroid)")
    g = p.add_argument_group("scale-out")
    g.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="identify the frames on a Dask cluster: tcp://HOST:PORT or 'local'; the fit runs here "
        "(needs the distributed extra; docs/scale.md)",
    )
    g.add_argument(
        "--workers", type=int, default=2, metavar="N", help="worker processes of --scheduler local (default 2)"
    )
    add_viz_options(p)
    p.set_defaults(func=run)


def _inputs(folder: Path, cam_path: Path, centroid_files: list) -> dict:
    """Every file the run reads, by description (for :func:`startrack.cli.safety.check_outputs`)."""
    from startrack.app.calibrate_folder import list_images
    from startrack.frames import ACTUAL_CAMERA, SCENE_COPY

    images = [] if centroid_files else list_images(folder)
    return {
        "input image": images,
        "truth file": [p.with_suffix(".json") for p in images],
        "nominal camera": [cam_path],
        "actual camera": [folder / ACTUAL_CAMERA],
        "scene copy": [folder / SCENE_COPY],
        "centroid file": [Path(c) for c in centroid_files],
    }


def _read_centroids(files: list) -> list:
    """(name, x, y, flux) of every frame of the centroid files (``ValueError`` naming a bad file)."""
    from startrack.cli.identify import read_centroid_file

    frames = []
    for path in files:
        frames += read_centroid_file(Path(path))
    return frames


@contextmanager
def _cluster(args):
    """The Dask client of ``--scheduler`` (None without it); scheduler errors are usage errors."""
    if not args.scheduler:
        yield None
        return
    from startrack.app.distributed import DaskUnavailable, SchedulerError, check_address, dask_client

    if args.workers < 1:
        raise CliError(f"--workers must be >= 1, got {args.workers}")
    try:
        address = check_address(args.scheduler)
        manager = dask_client(address, args.workers)
        client = manager.__enter__()
    except (SchedulerError, DaskUnavailable) as exc:
        raise CliError(str(exc)) from None
    try:
        yield client
    finally:
        manager.__exit__(None, None, None)


def run(args) -> int:
    from startrack.app.calibrate_folder import calibrate_folder, default_report_path

    folder = Path(args.folder)
    if not folder.is_dir():
        raise CliError(f"{folder}: not a folder")
    cam_path = Path(args.camera) if args.camera else folder / "nominal.cameramodel"
    if not cam_path.is_file():
        raise CliError(f"no nominal camera: {cam_path} does not exist (give --camera NOMINAL.cameramodel)")
    out = Path(args.output) if args.output else folder / "calibrated.cameramodel"
    report_path = Path(args.report) if args.report else default_report_path(out)
    if args.oa_uncertainty_px is not None and not args.oa_uncertainty_px > 0:
        raise CliError(f"--oa-uncertainty-px must be > 0, got {args.oa_uncertainty_px}")
    from startrack.app.residual_plot import residual_png_path

    check_outputs(
        _inputs(folder, cam_path, args.centroids),
        {
            "-o": out,
            "--report": report_path,
            "residual map": residual_png_path(report_path),
            "--rrd": getattr(args, "rrd", None),
        },
        allow_overwrite={"-o": ("nominal camera",)} if args.overwrite else None,
    )
    frames = _read_centroids(args.centroids) if args.centroids else None
    config = solver_config(args)
    try:
        check_centroid_tuning(args)
    except OptionError as exc:
        raise CliError(str(exc)) from None
    if args.scheduler and args.centroids:
        raise CliError("--scheduler identifies images; it cannot be used with --centroids")
    v = viz_from_args(args, "startrack calibrate")
    try:
        with _cluster(args) as client:
            hook = None
            if client is not None:
                from startrack.app.distributed import identify_map_distributed

                hook = identify_map_distributed(client, cam_path, config)
            report = calibrate_folder(
                folder,
                cam_path,
                out,
                model=args.model,
                fit_fxfy_separately=args.fxfy,
                config=config,
                report_path=report_path,
                viz=v,
                progress=not args.quiet,
                centroid_frames=frames,
                fit=args.fit,
                fix_principal_point=args.fix_principal_point,
                oa_uncertainty_px=args.oa_uncertainty_px,
                priors=not args.no_priors,
                identify_map=hook,
                centroid_options=centroid_tuning(args),
                force=args.force,
            )
    finally:
        v.close()
    if not args.quiet:
        print(report["summary_text"])
    if not report["written"]:
        print(
            f"startrack calibrate: {out} not written: {'; '.join(report['not_written'])} (report: {report_path})",
            file=sys.stderr,
        )
        return 1
    return 0
