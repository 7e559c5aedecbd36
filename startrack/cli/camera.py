"""``startrack camera``: write a nominal camera model from datasheet numbers.

Every number is checked against the ranges of the scene schema's ``[camera]`` and
``[perturbation]`` keys (:mod:`startrack.scene_schema`), so that a camera this command
writes is one a scene could describe.
"""

from __future__ import annotations

import argparse
import math
import re

from startrack.cli import CliError, add_viz_options, viz_from_args
from startrack.cli.safety import add_quiet_option, check_outputs, epilog, wrap

MAX_FOV_DEG = 179.0
"""Widest horizontal field of view a pinhole camera may have (``--fov-deg`` and the focal length), degrees."""


def _size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text)
    if not m:
        raise argparse.ArgumentTypeError(f"--size takes WIDTHxHEIGHT in pixels (e.g. 1024x768), got {text!r}")
    return int(m.group(1)), int(m.group(2))


def _floats(text: str) -> list[float]:
    try:
        vals = [float(t) for t in re.split(r"[,\s]+", text.strip()) if t]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if len(vals) not in (4, 5, 8):
        raise argparse.ArgumentTypeError(
            f"--distortion takes 4, 5 or 8 OPENCV coefficients (k1,k2,p1,p2[,k3[,k4,k5,k6]]), got {len(vals)}"
        )
    return vals


def add_parser(sub) -> None:
    p = sub.add_parser(
        "camera",
        help="write a nominal .cameramodel from datasheet numbers",
        description=wrap(
            "Write a nominal pinhole (or OPENCV) camera model. Give the focal length "
            "as --focal-mm with --pixel-um, or --focal-px, or --pixscale-arcsec, or --fov-deg "
            "(horizontal). The principal point defaults to the imager centre. Values are "
            "checked against the scene schema's ranges (docs/scene-format.md)."
        ),
        epilog=epilog("it wrote the camera file"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--size", type=_size, required=True, metavar="WxH", help="imager size in pixels, e.g. 1024x768")
    g = p.add_argument_group("focal length (one of)")
    g.add_argument("--focal-mm", type=float, help="focal length in mm (needs --pixel-um)")
    g.add_argument("--pixel-um", type=float, help="pixel pitch in micrometres")
    g.add_argument("--focal-px", type=float, help="focal length in pixels")
    g.add_argument("--pixscale-arcsec", type=float, help="plate scale at the centre, arcsec per pixel")
    g.add_argument("--fov-deg", type=float, help="horizontal field of view across the imager, degrees")
    p.add_argument("--cx", type=float, help="principal point x in px (default (W-1)/2), on the imager")
    p.add_argument("--cy", type=float, help="principal point y in px (default (H-1)/2), on the imager")
    p.add_argument(
        "--distortion",
        type=_floats,
        metavar="K1,K2,P1,P2[,K3]",
        help="OPENCV distortion coefficients (selects LENSMODEL_OPENCV4/5/8), each in [-10, 10]; "
        "write --distortion=-0.1,... when the first is negative",
    )
    p.add_argument("-o", "--output", required=True, metavar="CAM.cameramodel")
    add_quiet_option(p, "no summary")
    add_viz_options(p)
    p.set_defaults(func=run)


def _range(section_cls, key: str) -> tuple:
    """(lo, hi, lo_open) of a scene schema key."""
    from dataclasses import fields

    meta = {f.name: f.metadata for f in fields(section_cls)}[key]
    return meta["lo"], meta["hi"], meta["lo_open"]


def _check(option: str, value: float, lo, hi, lo_open: bool = False, unit: str = "") -> None:
    """``CliError`` naming ``option`` unless ``lo (<|<=) value <= hi`` and finite."""
    ok = math.isfinite(value) and (value > lo if lo_open else value >= lo) and value <= hi
    if not ok:
        raise CliError(
            f"{option} = {value!r} is not allowed: expected a number in {'(' if lo_open else '['}{lo:g}, "
            f"{hi:g}]{' ' + unit if unit else ''}"
        )


def focal_length_px_from_args(args) -> float:
    """The focal length in px that the one focal option given asks for (``CliError`` for none, several, or out of
    range)."""
    from startrack.scene_schema import CameraSpec

    w, _ = args.size
    given = [n for n in ("focal_mm", "focal_px", "pixscale_arcsec", "fov_deg") if getattr(args, n) is not None]
    if len(given) != 1:
        raise CliError(
            "give exactly one of --focal-mm (with --pixel-um), --focal-px, --pixscale-arcsec, --fov-deg"
            + (f"; got {', '.join('--' + n.replace('_', '-') for n in given)}" if given else "")
        )
    if args.focal_mm is not None:
        if args.pixel_um is None:
            raise CliError("--focal-mm needs --pixel-um (the pixel pitch)")
        _check("--focal-mm", args.focal_mm, *_range(CameraSpec, "focal_length_mm"), unit="mm")
        lo, hi, lo_open = _range(CameraSpec, "pixel_pitch_mm")
        _check("--pixel-um", args.pixel_um, lo * 1e3, hi * 1e3, lo_open, unit="µm")
        f = args.focal_mm / (args.pixel_um * 1e-3)
    elif args.focal_px is not None:
        f = args.focal_px
    elif args.pixscale_arcsec is not None:
        if not (math.isfinite(args.pixscale_arcsec) and args.pixscale_arcsec > 0):
            raise CliError(f"--pixscale-arcsec must be a number > 0, got {args.pixscale_arcsec}")
        from startrack.geometry import RAD_PER_ARCSEC

        f = 1.0 / (args.pixscale_arcsec * RAD_PER_ARCSEC)
    else:
        if not (0 < args.fov_deg <= MAX_FOV_DEG):
            raise CliError(f"--fov-deg must be in (0, {MAX_FOV_DEG:g}] degrees, got {args.fov_deg}")
        f = (w / 2.0) / math.tan(math.radians(args.fov_deg) / 2.0)
    opt = "--focal-px" if given[0] == "focal_px" else f"--{given[0].replace('_', '-')} (as a focal length in px)"
    lo, hi, lo_open = _range(CameraSpec, "focal_length_px")
    _check(opt, f, lo, hi, lo_open, unit="px")
    f_min = (w / 2.0) / math.tan(math.radians(MAX_FOV_DEG) / 2.0)
    if f < f_min:
        raise CliError(
            f"{opt} = {f!r} is not allowed: a {w} px wide imager needs f >= {f_min:.4g} px "
            f"(a horizontal field of view under {MAX_FOV_DEG:g} degrees)"
        )
    return f


def check_args(args) -> float:
    """Validate the size, principal point and distortion against the scene schema; returns the focal length, px."""
    from startrack.scene_schema import CameraSpec, PerturbationSpec

    w, h = args.size
    for opt, v, key in (("--size width", w, "width_px"), ("--size height", h, "height_px")):
        lo, hi, _ = _range(CameraSpec, key)
        _check(opt, v, lo, hi, unit="px")
    f = focal_length_px_from_args(args)
    for opt, v, size in (("--cx", args.cx, w), ("--cy", args.cy, h)):
        if v is not None:
            _check(opt, v, -0.5, size - 0.5, unit="px (on the imager)")
    if args.distortion is not None:
        lo, hi, _ = _range(PerturbationSpec, "distortion")
        for i, d in enumerate(args.distortion):
            _check(f"--distortion coefficient {i + 1}", d, lo, hi)
    return f


def run(args) -> int:
    from startrack.camera import Camera

    w, h = args.size
    f = check_args(args)
    check_outputs({}, {"-o": args.output, "--rrd": getattr(args, "rrd", None)})
    cam = Camera.pinhole(f, w, h, args.cx, args.cy, distortion=args.distortion)
    fov = cam.fov_deg()
    text = (
        f"{cam.lensmodel}, {w}x{h} px, f = {f:.3f} px ({cam.pixel_scale_arcsec():.3f} arcsec/px), "
        f"cx = {cam.cx_px:.2f}, cy = {cam.cy_px:.2f}, FOV {fov['horizontal']:.3f} x {fov['vertical']:.3f} deg "
        f"(diagonal {fov['diagonal']:.3f})"
    )
    v = viz_from_args(args, "startrack camera")
    try:
        cam.write(args.output, note="startrack camera: nominal model from datasheet numbers")
        _log_camera(v, cam, text)
    finally:
        v.close()
    if not args.quiet:
        print(f"wrote {args.output}: {text}" + (f"; recording {v.rrd_path}" if v.rrd_path else ""))
    return 0


def _log_camera(v, cam, text: str) -> None:
    """Log the camera: its summary, the imager outline (the FOV footprint) and the principal point, in px."""
    if not v.enabled:
        return
    w, h = cam.width_px, cam.height_px
    corners = [[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]]
    v.log_text("camera/summary", text)
    v.log_points(
        "camera/imager_corners",
        corners,
        labels=["(0, 0) corner", "top right", "bottom right", "bottom left"],
        colors=[200, 200, 200],
        radii=3.0,
    )
    v.log_points(
        "camera/principal_point", [[cam.cx_px, cam.cy_px]], labels=["principal point"], colors=[240, 200, 40], radii=5.0
    )
    fov = cam.fov_deg()
    v.log_text("camera/fov_deg", "\n".join(f"{k}: {val:.4f} deg" for k, val in fov.items()))
