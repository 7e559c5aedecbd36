"""``startrack fit-scene``: fit a scene (a camera twin) to a folder of real frames.

Argument parsing and printing only; the work is :func:`startrack.app.twin.fit.fit_scene`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from startrack.cli import CliError
from startrack.cli.safety import add_quiet_option, check_outputs, epilog, wrap
from startrack.cli.solver_options import add_solver_options, solver_config


def add_parser(sub) -> None:
    p = sub.add_parser(
        "fit-scene",
        help="fit a scene (camera twin) to a folder of real frames",
        description=wrap(
            "Identify every frame of DIR (calibrating the camera first when no --camera is given: from "
            "--nominal, DIR/nominal.cameramodel, --fov-deg, or a search over fields of view), "
            "then estimate and write a scene that reproduces the camera: imager and lens model, bias, "
            "gain and read noise (photon transfer over star-free tiles; an effective noise model on "
            "8-bit/JPEG frames), sky background and gradient, PSF σ with its radial variation and "
            "ellipticity, zero point and colour term, vignetting, hot-pixel map, magnitude limits, "
            "false-star rate and the output format. Every value carries its 1σ and whether it was "
            "measured or assumed, in the scene's comments and in a JSON report (SCENE.fit.json). The "
            "camera (SCENE.cameramodel) and the hot-pixel map (SCENE.hotpixels.csv) are written "
            "beside the scene."
        ),
        epilog=epilog("it wrote the scene", ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("folder", metavar="DIR", help="folder of real frames (PNG, TIFF, FITS, JPEG)")
    p.add_argument("-o", "--output", required=True, metavar="SCENE.toml", help="scene file to write")
    p.add_argument("--camera", metavar="CAM.cameramodel", help="the (calibrated) camera of the frames, used as is")
    p.add_argument(
        "--nominal",
        metavar="NOMINAL.cameramodel",
        help="nominal camera to calibrate on the frames first (default without --camera: DIR/nominal.cameramodel)",
    )
    p.add_argument(
        "--fov-deg",
        type=float,
        help="horizontal field of view of a nominal pinhole camera to calibrate (without --camera, --nominal "
        "or DIR/nominal.cameramodel; default: a search over fields of view, slower)",
    )
    p.add_argument(
        "--report",
        metavar="REPORT.md",
        help="also write a Markdown report: the fit, then real against twin frame by frame (the twin rendered "
        "at each real frame's attitude into SCENE.twin/, both measured by the same centroider and "
        "identification; REPORT_flux.png: flux against magnitude); the comparison goes into the JSON too",
    )
    p.add_argument("--json", metavar="REPORT.json", help="JSON report (default SCENE.fit.json beside the scene)")
    p.add_argument("--bias-adu", type=float, help="the sensor's bias when known (dark frames); default: assumed")
    p.add_argument(
        "--exposure-s", type=float, help="exposure time of the frames (default: each file's header or name, else 1 s)"
    )
    add_quiet_option(p, "no progress bar or summary")
    add_solver_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from startrack.app.calibrate_folder import list_images
    from startrack.app.twin.fit import default_report_path, fit_scene, side_files

    folder = Path(args.folder)
    if not folder.is_dir():
        raise CliError(f"{folder}: not a folder")
    if sum(x is not None for x in (args.camera, args.nominal, args.fov_deg)) > 1:
        raise CliError("give one of --camera (used as is), --nominal or --fov-deg (calibrated first)")
    if args.fov_deg is not None and not 0.1 <= args.fov_deg <= 170:
        raise CliError(f"--fov-deg must be in [0.1, 170] degrees, got {args.fov_deg}")
    for opt, val in (("--bias-adu", args.bias_adu), ("--exposure-s", args.exposure_s)):
        if val is not None and not (val >= 0 if opt == "--bias-adu" else val > 0):
            raise CliError(f"{opt} must be {'>= 0' if opt == '--bias-adu' else '> 0'}, got {val}")
    out = Path(args.output)
    files = side_files(out)
    json_path = Path(args.json) if args.json else default_report_path(out)
    images = list_images(folder)
    if files["twin"].resolve() == folder.resolve():
        raise CliError(f"the twin frames' folder {files['twin']} is the input folder: choose another -o")
    md = Path(args.report) if args.report else None
    check_outputs(
        {
            "input image": images,
            "camera": [Path(c) for c in (args.camera, args.nominal) if c],
            "nominal camera": [folder / "nominal.cameramodel"],
        },
        {
            "-o": out,
            "--json": json_path,
            "--report": md,
            "flux plot": md.with_name(md.stem + "_flux.png") if md else None,
            "camera copy": files["camera"],
            "hot-pixel map": files["hot_pixels"],
            "calibration report": files["calibration"],
            "nominal camera guess": files["nominal"],
        },
    )
    report = fit_scene(
        folder,
        out,
        camera_path=args.camera,
        nominal_path=args.nominal,
        fov_deg=args.fov_deg,
        bias_adu=args.bias_adu,
        exposure_s=args.exposure_s,
        config=solver_config(args),
        report_path=json_path,
        markdown_path=args.report,
        progress=not args.quiet,
    )
    if not args.quiet:
        print(summary_text(report))
    return 0


def summary_text(report: dict) -> str:
    """A few lines: frames, camera, and the main estimates with their status."""
    n_id = sum(f["identified"] for f in report["frames"])
    lines = [
        f"{report['folder']}: {len(report['frames'])} frames, {n_id} identified; camera: {report['camera']}",
        f"wrote {report['scene']} (report {report['report_path']}); sensor model: {report['sensor_mode']}",
    ]
    for key in (
        "sensor.gain_e_per_adu",
        "sensor.read_noise_e",
        "sensor.bias_adu",
        "background.sky_e_per_s",
        "optics.psf_sigma_px",
        "sensor.zero_point_photons_per_s",
        "photometry.colour_term",
        "catalog.mag_limit",
        "false_stars.max_count",
    ):
        e = report["estimates"].get(key)
        if e is None:
            continue
        sig = "" if e["sigma"] is None else f" ± {e['sigma']:.3g}"
        val = f"{e['value']:.4g}" if isinstance(e["value"], float) else str(e["value"])
        lines.append(f"  {key:<34} {val}{sig}  ({e['status']})")
    comp = report.get("comparison")
    if comp:
        lines.append(f"real against twin ({len(comp['pairs'])} pairs, medians; twin frames in {comp['folder']}):")
        for key, sm in comp["summary"].items():
            val = sm.get("median_ratio", sm.get("median_difference_mag"))
            shown = "–" if val is None else (f"{val:+.3f} mag" if key == "zero_point_mag" else f"ratio {val:.3f}")
            lines.append(f"  {key:<34} {shown}  (target ± {sm['target']:g}: {'met' if sm['met'] else 'not met'})")
    return "\n".join(lines)
