"""``startrack centroid IMAGE... [--json] [--rrd F | --rerun]``: list the stars found in images.

Each image is read as grey (8/16-bit PNG or TIFF, mono or RGB; FITS with
astropy), its stars found by :func:`startrack.centroid.extract_centroids`,
and listed brightest first. An unreadable image is reported on stderr by name
and the others are still processed. Inputs are files, folders (their images, sorted by name) and glob
patterns alike. ``--json`` objects are of format ``startrack.centroid/1`` (docs/schema/centroid-1.json).

Exit status: 0 when the output was written (every image processed), 1 when an image could not be read or
an output could not be written, 2 for a usage error (a bad option, an output that names an input).
"""

from __future__ import annotations

import json
import sys
from typing import TYPE_CHECKING

from startrack.cli import (
    CliError,
    Progress,
    add_viz_options,
    expand_inputs,
    viz_from_args,
)
from startrack.cli.centroid_options import (
    REFINE_MODES,  # noqa: F401 (re-exported: the --refine choices)
    OptionError,
    add_centroid_tuning,
    centroid_tuning,
    check_centroid_tuning,
)
from startrack.cli.safety import check_output_folder, check_outputs

if TYPE_CHECKING:
    import numpy as np

CENTROID_FORMAT = "startrack.centroid/1"
"""The ``format`` of every centroid ``--json`` object."""
EPILOG = (
    "exit status: 0 the output was written; 1 an image could not be read or an output written (the other "
    "images are still processed); 2 usage error"
)


_FLAG_COLORS = {  # rerun colours of the detections, by their most important flag
    "ok": (60, 220, 60),
    "SATURATED": (240, 60, 60),
    "MERGED": (250, 160, 30),
    "ELONGATED": (250, 220, 40),
    "EDGE": (80, 160, 250),
    "rejected": (200, 60, 220),
}


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "centroid",
        help="find stars and their sub-pixel centroids in images",
        description="Find the stars in each image and list them brightest first: x, y (px; (0, 0) is the "
        "centre of the top-left pixel, x the column), flux (ADU), SNR and flags "
        "(1 saturated, 2 merged, 4 elongated, 8 edge, 16 Gaussian fit failed).",
        epilog=EPILOG,
    )
    p.add_argument(
        "images",
        nargs="+",
        metavar="IMAGE",
        help="PNG/TIFF (8 or 16 bit, mono or RGB), FITS, .npy; folders of images or glob patterns",
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="print a JSON list: per image {image, stars: [{x, y, flux, snr, flags}], background, noise, psf_sigma_px}",
    )
    p.add_argument("--max-stars", type=int, default=None, help="keep only the N brightest")
    add_centroid_tuning(p)
    p.add_argument("--limit", type=int, default=20, help="rows per image in the text listing (default 20)")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no per-image messages on stderr")
    add_viz_options(p)
    p.set_defaults(func=run)


def result_to_json(image_name: str, res, options: dict | None = None) -> dict:
    """The ``--json`` object of one image (format :data:`CENTROID_FORMAT`; NaN written as null)."""
    from startrack import __version__
    from startrack.io_util import to_jsonable

    return to_jsonable(
        {
            "format": CENTROID_FORMAT,
            "startrack_version": __version__,
            "config": options,
            "image": str(image_name),
            "stars": res.stars_as_dicts(),
            "background": float(res.background_adu),
            "noise": float(res.noise_adu),
            "psf_sigma_px": float(res.psf_sigma_px),
        }
    )


def check_options(args) -> None:
    """``CliError`` naming the option for a value out of range (checked before any image is read)."""
    try:
        check_centroid_tuning(args)
    except OptionError as exc:
        raise CliError(str(exc)) from None
    if args.max_stars is not None and args.max_stars < 1:
        raise CliError(f"--max-stars must be >= 1, got {args.max_stars}")


def log_centroids(v, image: np.ndarray, res, prefix: str = "centroid") -> None:
    """Log an image, its background map and its detections (coloured by flag) to a :class:`startrack.viz.Viz`."""
    if not v.enabled:
        return
    import numpy as np

    from startrack.centroid import CentroidFlag, RejectReason

    v.log_image(f"{prefix}/image", image)
    if res.background is not None:  # a smooth map: 1/step of the resolution (≤ 256 px a side) is plenty
        step = max(1, max(res.shape) // 256)
        v.log_image(f"{prefix}/background", res.background.upsample()[::step, ::step])
        v.log_text(
            f"{prefix}/background/info",
            f"background map, every {step}th pixel; cell grid "
            f"{res.background.level_adu.shape[1]}x{res.background.level_adu.shape[0]}",
        )
    if len(res):
        colors = np.empty((len(res), 3), np.uint8)
        colors[:] = _FLAG_COLORS["ok"]
        for name in ("EDGE", "ELONGATED", "MERGED", "SATURATED"):  # later ones win
            colors[res.has_flag(CentroidFlag[name])] = _FLAG_COLORS[name]
        labels = [
            f"#{i} snr {res.snr[i]:.0f}" + (" " + "|".join(res.flag_names(i)) if res.flags[i] else "")
            for i in range(len(res))
        ]
        v.log_points(
            f"{prefix}/image/stars",
            res.xy,
            labels=labels,
            colors=colors,
            radii=np.clip(1.5 * res.psf_sigma_px + 0.5 * np.log10(np.maximum(res.snr, 1.0)), 1.5, 8.0),
        )
    if res.rejected_x.size:
        v.log_points(
            f"{prefix}/image/rejected",
            np.column_stack([res.rejected_x, res.rejected_y]),
            labels=[RejectReason(int(r)).name for r in res.rejected_reason],
            colors=_FLAG_COLORS["rejected"],
            radii=1.5,
        )
    v.log_text(
        f"{prefix}/summary",
        f"{len(res)} stars, background {res.background_adu:.2f} ADU, noise {res.noise_adu:.3f} ADU, "
        f"PSF sigma {res.psf_sigma_px:.2f} px, {res.rejected_x.size} rejected, "
        f"{res.timings_ms.get('total', float('nan')):.1f} ms",
    )
    v.log_scalar(f"{prefix}/n_stars", len(res))


def _print_table(name: str, res, limit: int, emit=print) -> None:
    emit(
        f"{name}: {len(res)} stars, background {res.background_adu:.2f} ADU, noise {res.noise_adu:.3f} ADU, "
        f"PSF sigma {res.psf_sigma_px:.2f} px ({res.timings_ms.get('total', float('nan')):.1f} ms)"
    )
    if len(res):
        emit(f"  {'#':>4} {'x_px':>9} {'y_px':>9} {'flux_adu':>11} {'snr':>8}  flags")
    n = len(res) if limit is None or limit < 0 else min(limit, len(res))
    for i in range(n):
        fl = "|".join(res.flag_names(i)) or "-"
        emit(f"  {i:4d} {res.x[i]:9.3f} {res.y[i]:9.3f} {res.flux[i]:11.1f} {res.snr[i]:8.1f}  {fl}")
    if n < len(res):
        emit(f"  ... {len(res) - n} more (--limit -1 lists all)")


def _options(args) -> dict:
    return dict(max_stars=args.max_stars, **centroid_tuning(args))


def run(args) -> int:
    """Centroid every image; 0 when all were processed and the output written, 1 when one could not be read."""
    check_options(args)
    images = expand_inputs(args.images)
    check_outputs(images, [args.rrd])
    if args.rrd:
        check_output_folder(args.rrd)
    from startrack.centroid import extract_centroids
    from startrack.imageio import load_image

    options = _options(args)
    out, failed = [], 0
    with viz_from_args(args, "startrack centroid") as v, Progress(len(images), args.quiet, "centroid") as progress:
        for i, name in enumerate(images):
            try:
                img = load_image(name)
                res = extract_centroids(img.pixels, **options)
            except (FileNotFoundError, ValueError, OSError) as exc:
                failed += 1
                msg = str(exc) if str(name) in str(exc) else f"{name}: {exc}"
                progress.print(f"startrack centroid: error: {msg}", file=sys.stderr)
                progress.update()
                continue
            if v.enabled:
                v.set_frame(i)
                log_centroids(v, img.pixels, res)
            if args.json:
                out.append(result_to_json(name, res, options))
            else:
                _print_table(name, res, args.limit, progress.print)
            progress.update()
    if args.json:
        sys.stdout.write(json.dumps(out, indent=1, allow_nan=False) + "\n")
        sys.stdout.flush()
    if failed:
        print(f"startrack centroid: {failed} of {len(images)} images could not be processed", file=sys.stderr)
        return 1
    return 0
