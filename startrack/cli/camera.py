"""``startrack camera``: write a nominal camera model from datasheet numbers."""
from __future__ import annotations

import argparse
import math
import re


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
        raise argparse.ArgumentTypeError(f"--distortion takes 4, 5 or 8 OPENCV coefficients "
                                         f"(k1,k2,p1,p2[,k3[,k4,k5,k6]]), got {len(vals)}")
    return vals


def add_parser(sub) -> None:
    p = sub.add_parser("camera", help="write a nominal .cameramodel from datasheet numbers",
                       description="Write a nominal pinhole (or OPENCV) camera model. Give the focal length "
                                   "as --focal-mm with --pixel-um, or --focal-px, or --pixscale-arcsec, or --fov-deg "
                                   "(horizontal). The principal point defaults to the imager centre.")
    p.add_argument("--size", type=_size, required=True, metavar="WxH", help="imager size in pixels, e.g. 1024x768")
    g = p.add_argument_group("focal length (one of)")
    g.add_argument("--focal-mm", type=float, help="focal length in mm (needs --pixel-um)")
    g.add_argument("--pixel-um", type=float, help="pixel pitch in micrometres")
    g.add_argument("--focal-px", type=float, help="focal length in pixels")
    g.add_argument("--pixscale-arcsec", type=float, help="plate scale at the centre, arcsec per pixel")
    g.add_argument("--fov-deg", type=float, help="horizontal field of view across the imager, degrees")
    p.add_argument("--cx", type=float, help="principal point x in px (default (W-1)/2)")
    p.add_argument("--cy", type=float, help="principal point y in px (default (H-1)/2)")
    p.add_argument("--distortion", type=_floats, metavar="K1,K2,P1,P2[,K3]",
                   help="OPENCV distortion coefficients (selects LENSMODEL_OPENCV4/5/8); "
                        "write --distortion=-0.1,... when the first is negative")
    p.add_argument("-o", "--output", required=True, metavar="CAM.cameramodel")
    p.set_defaults(func=run)


def focal_length_px_from_args(args) -> float:
    w, _ = args.size
    given = [n for n in ("focal_mm", "focal_px", "pixscale_arcsec", "fov_deg") if getattr(args, n) is not None]
    if len(given) != 1:
        raise ValueError("give exactly one of --focal-mm (with --pixel-um), --focal-px, --pixscale-arcsec, --fov-deg"
                         + (f"; got {', '.join('--' + n.replace('_', '-') for n in given)}" if given else ""))
    if args.focal_mm is not None:
        if args.pixel_um is None:
            raise ValueError("--focal-mm needs --pixel-um (the pixel pitch)")
        if args.focal_mm <= 0 or args.pixel_um <= 0:
            raise ValueError(f"--focal-mm and --pixel-um must be > 0, got {args.focal_mm}, {args.pixel_um}")
        return args.focal_mm / (args.pixel_um * 1e-3)
    if args.focal_px is not None:
        if args.focal_px <= 0:
            raise ValueError(f"--focal-px must be > 0, got {args.focal_px}")
        return args.focal_px
    if args.pixscale_arcsec is not None:
        if args.pixscale_arcsec <= 0:
            raise ValueError(f"--pixscale-arcsec must be > 0, got {args.pixscale_arcsec}")
        from startrack.geometry import RAD_PER_ARCSEC
        return 1.0 / (args.pixscale_arcsec * RAD_PER_ARCSEC)
    if not (0 < args.fov_deg < 179):
        raise ValueError(f"--fov-deg must be in (0, 179) degrees, got {args.fov_deg}")
    return (w / 2.0) / math.tan(math.radians(args.fov_deg) / 2.0)


def run(args) -> int:
    from startrack.camera import Camera
    w, h = args.size
    f = focal_length_px_from_args(args)
    cam = Camera.pinhole(f, w, h, args.cx, args.cy, distortion=args.distortion)
    cam.write(args.output, note="startrack camera: nominal model from datasheet numbers")
    fov = cam.fov_deg()
    print(f"wrote {args.output}: {cam.lensmodel}, {w}x{h} px, f = {f:.3f} px "
          f"({cam.pixel_scale_arcsec():.3f} arcsec/px), cx = {cam.cx_px:.2f}, cy = {cam.cy_px:.2f}, "
          f"FOV {fov['horizontal']:.3f} x {fov['vertical']:.3f} deg (diagonal {fov['diagonal']:.3f})")
    return 0
