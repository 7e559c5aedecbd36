"""``startrack identify``: identify the stars of images (or centroid lists) and print the attitude."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from startrack.cli import CliError, add_viz_options, viz_from_args
from startrack.cli.solver_options import add_solver_options, solver_config
from startrack.limits import MAX_CENTROID_FILE_BYTES, MAX_CENTROIDS_PER_FRAME, format_bytes


def add_parser(sub) -> None:
    p = sub.add_parser("identify", help="identify stars in images and print the attitude",
                       description="Centroid each image, identify its stars (Pyramid, then NDSIA when Pyramid "
                                   "fails: --method auto) and print the attitude. Star ids are HIP numbers.")
    p.add_argument("images", nargs="*", metavar="IMAGE", help="PNG/TIFF (8/16-bit, mono or RGB) images")
    p.add_argument("--camera", metavar="CAM.cameramodel",
                   help="nominal camera model (default: nominal.cameramodel beside the first input)")
    p.add_argument("--centroids", action="append", default=[], metavar="FILE.json",
                   help="a centroid list instead of an image: JSON list of {x, y[, flux]} (or the output of "
                        "`startrack centroid --json`); repeatable")
    add_solver_options(p)
    p.add_argument("--json", action="store_true", help="print one JSON object per input (a JSON list)")
    p.add_argument("--wcs", metavar="OUT.wcs",
                   help="write a FITS TAN WCS header per identified frame (needs astropy: startrack[fits]); with "
                        "several images OUT_<image stem>.wcs, with a directory DIR/<image stem>.wcs")
    add_viz_options(p)
    p.set_defaults(func=run)


def read_centroid_file(path: Path):
    """(name, x, y, flux) lists from a centroid JSON file (a list of {x, y[, flux]} or centroid --json output).

    Raises ``ValueError`` for a file over ``startrack.limits.MAX_CENTROID_FILE_BYTES``, a frame of
    more than ``MAX_CENTROIDS_PER_FRAME`` centroids, invalid or too deeply nested JSON, and any
    other layout (nested or mixed lists, centroids that are not {x, y[, flux]} objects).
    """
    try:
        size = Path(path).stat().st_size
    except FileNotFoundError:
        raise FileNotFoundError(f"centroid file not found: {path}") from None
    if size > MAX_CENTROID_FILE_BYTES:
        raise ValueError(f"{path}: centroid file of {format_bytes(size)} is over the limit of "
                         f"{format_bytes(MAX_CENTROID_FILE_BYTES)} (startrack.limits.MAX_CENTROID_FILE_BYTES)")
    layout = "expected a JSON list of {x, y[, flux]} objects, or the output of `startrack centroid --json`"
    try:
        data = json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    except RecursionError:
        raise ValueError(f"{path}: JSON nested too deeply: {layout}") from None
    if isinstance(data, dict) and "stars" in data:
        data = [data]
    if isinstance(data, list) and data and isinstance(data[0], dict) and "stars" in data[0]:
        if not all(isinstance(d, dict) and isinstance(d.get("stars"), list) for d in data):
            raise ValueError(f"{path}: every frame must be an object with a 'stars' list: {layout}")
        items = [(str(d.get("image", path)), d["stars"]) for d in data]
    elif isinstance(data, list):
        items = [(str(path), data)]
    else:
        raise ValueError(f"{path}: {layout}")
    return [_centroid_arrays(path, name, stars, layout) for name, stars in items]


def _centroid_arrays(path: Path, name: str, stars: list, layout: str):
    """(name, x, y, flux) of one frame's list of centroid objects (``ValueError`` naming ``path`` if bad)."""
    import numpy as np
    if len(stars) > MAX_CENTROIDS_PER_FRAME:
        raise ValueError(f"{path}: frame {name} lists {len(stars)} centroids, over the limit of "
                         f"{MAX_CENTROIDS_PER_FRAME} a frame (startrack.limits.MAX_CENTROIDS_PER_FRAME)")
    if not all(isinstance(s, dict) for s in stars):
        raise ValueError(f"{path}: every centroid must be an object {{x, y[, flux]}} (found a "
                         f"{type(next(s for s in stars if not isinstance(s, dict))).__name__}): {layout}")
    try:
        x = np.array([float(s["x"]) for s in stars])
        y = np.array([float(s["y"]) for s in stars])
        f = np.array([float(s.get("flux", 1.0)) for s in stars])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: every centroid needs numeric 'x' and 'y' (and optional 'flux'): {exc}") from None
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError(f"{path}: centroid coordinates must be finite")
    return name, x, y, f


def find_camera(args) -> Path:
    if args.camera:
        return Path(args.camera)
    first = (args.images or args.centroids or [None])[0]
    if first is not None:
        cand = Path(first).parent / "nominal.cameramodel"
        if cand.is_file():
            return cand
    raise CliError("no camera model: give --camera CAM.cameramodel (or run on a simulate folder, which has "
                   "nominal.cameramodel)")


def summary_line(d: dict) -> str:
    if d["status"] == "identified":
        a = d["attitude"]
        return (f"{d['image']}: identified {d['n_identified']}/{len(d['stars'])} stars by {d['method']}, "
                f"RA {a['ra_deg']:.4f} Dec {a['dec_deg']:+.4f} roll {a['roll_deg']:.3f} deg, "
                f"residual {d['residual_rms_arcsec']:.1f}\", {d['timings_ms']['total']:.1f} ms")
    return f"{d['image']}: failed ({d['reason']}), {len(d['stars'])} centroids"


def run(args) -> int:
    from startrack.app import viz
    from startrack.app.output import frame_result_to_dict
    from startrack.app.solver import Solver
    from startrack.camera import Camera
    if not args.images and not args.centroids:
        raise CliError("give at least one IMAGE or --centroids FILE.json")
    camera = Camera.read(find_camera(args))
    solver = Solver(camera, solver_config(args))
    if args.wcs:
        try:
            from startrack import wcs as wcsmod
            wcsmod.require_astropy()
        except ImportError as exc:
            raise CliError(str(exc)) from None
    rec = viz_from_args(args, "startrack identify")
    results, failures = [], 0
    jobs = [("image", p) for p in args.images] + [("centroids", p) for p in args.centroids]
    for kind, path in jobs:
        try:
            if kind == "image":
                frames = [solver.identify_image(path, keep_image=rec.enabled)]
            else:
                frames = [solver.identify_centroids(x, y, f, name=name) for name, x, y, f in read_centroid_file(path)]
        except (OSError, ValueError) as exc:
            failures += 1
            print(f"startrack identify: error: {exc}", file=sys.stderr)
            continue
        for res in frames:
            d = frame_result_to_dict(res)
            results.append(d)
            if not args.json:
                print(summary_line(d), flush=True)
            viz.log_identification(rec, len(results) - 1, res)
            if args.wcs and res.ok:
                out = wcsmod.wcs_output_path(args.wcs, res.name, several=len(jobs) > 1 or len(frames) > 1)
                wcsmod.write_frame_wcs(out, res)
                print(f"wrote {out}", file=sys.stderr)
            res.image = None
    if args.json:
        json.dump(results, sys.stdout, indent=1)
        sys.stdout.write("\n")
    rec.close()
    return 1 if failures else 0
