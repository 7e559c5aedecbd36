"""``startrack identify`` options for world coordinate systems: ``--wcs``, ``--wcs-sip``, ``--wcs-fit``,
``--wcs-fits`` and ``--matches`` (argument parsing and the per-frame writes; the work is
:mod:`startrack.wcs`'s).

Every output is per identified frame and named as ``--wcs`` and ``--plot`` are (``OutputNames`` of
:mod:`startrack.cli.identify`: the path itself for one frame, ``OUT_<image stem><suffix>`` for
several, ``DIR/<image stem><suffix>`` for a folder; never an input or an earlier output).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path

from startrack.cli import CliError
from startrack.cli.safety import check_output_folder, check_outputs, is_folder_output

WCS_FITS = ("auto", "camera", "matches")
MATCH_SUFFIXES = (".csv", ".fits", ".fit", ".fts")


def add_wcs_options(parser) -> None:
    """Register the WCS options on the ``identify`` parser."""
    g = parser.add_argument_group("world coordinate systems (need astropy: startrack[fits])")
    g.add_argument(
        "--wcs",
        metavar="OUT.wcs",
        help="write a FITS WCS header per identified frame (astrometry.net's .wcs): TAN for a pinhole "
        "camera, TAN-SIP when the camera has distortion; several frames OUT_<image stem>.wcs, a "
        "directory DIR/<image stem>.wcs (see below)",
    )
    g.add_argument(
        "--wcs-sip",
        type=int,
        metavar="N",
        default=None,
        help="SIP polynomial degree of a distorted camera's WCS (2-9; default: from the camera, the "
        "lowest degree from 3 (OPENCV4/5) or 4 (OPENCV8/12) that follows mrcal's projection to "
        "0.02 px over the imager)",
    )
    g.add_argument(
        "--wcs-fit",
        choices=WCS_FITS,
        default="auto",
        help="camera: the WCS of the solved camera and attitude; matches: a TAN (TAN-SIP with "
        "--wcs-sip) fitted to the identified stars; auto (default): camera for a distorted camera, "
        "else matches with 8 or more stars",
    )
    g.add_argument(
        "--wcs-fits",
        metavar="OUT.fits",
        help="write a FITS copy of each identified image (primary HDU, the grey pixels with their "
        "values: a 16-bit PNG stays 16-bit) with its WCS header; usually a folder OUT/",
    )
    g.add_argument(
        "--matches",
        metavar="OUT.csv|OUT.fits",
        help="write the identified stars of each frame as a table (x_px, y_px 0-based, hip, ra_deg, "
        "dec_deg, mag, residual_arcsec), CSV or FITS by the suffix, like astrometry.net's .corr",
    )


@dataclass
class WcsOutputs:
    """The per-frame output names of one run (``OutputNames`` or None per option)."""

    wcs: object | None
    fits: object | None
    matches: object | None


def wcs_output_names(args, taken: set, several: bool) -> WcsOutputs:
    """Check the WCS options (``CliError``, ``OSError`` for an unwritable folder) before any frame is
    processed, and the output names; ``taken``: resolved paths no output may take (the inputs)."""
    from startrack.cli.identify import OutputNames

    if args.wcs_sip is not None and not 2 <= args.wcs_sip <= 9:
        raise CliError(f"--wcs-sip must be a degree from 2 to 9, got {args.wcs_sip}")
    wanted = [o for o in (args.wcs, args.wcs_fits, args.matches) if o]
    if args.matches and not is_folder_output(args.matches) and not str(args.matches).lower().endswith(MATCH_SUFFIXES):
        raise CliError(f"--matches {args.matches}: the table must end in .csv or .fits (or be a folder/)")
    if (args.wcs_sip is not None or args.wcs_fit != "auto") and not (args.wcs or args.wcs_fits):
        raise CliError("--wcs-sip and --wcs-fit shape the WCS of --wcs or --wcs-fits: give one of them")
    if args.wcs or args.wcs_fits or (args.matches and str(args.matches).lower().endswith(MATCH_SUFFIXES[1:])):
        try:
            from startrack.wcs import require_astropy

            require_astropy()
        except ImportError as exc:
            raise CliError(str(exc)) from None
    check_outputs(sorted(str(t) for t in taken), [o for o in wanted if not several and not is_folder_output(o)])
    for out in wanted:
        check_output_folder(out)
    suffix = Path(str(args.matches)).suffix.lower() if args.matches else ".csv"
    return WcsOutputs(
        wcs=OutputNames(args.wcs, ".wcs", taken) if args.wcs else None,
        fits=OutputNames(args.wcs_fits, ".fits", taken) if args.wcs_fits else None,
        matches=OutputNames(args.matches, suffix if suffix in MATCH_SUFFIXES else ".csv", taken)
        if args.matches
        else None,
    )


def write_wcs_outputs(args, res, names: WcsOutputs, write, several: bool, wcs_writer=None) -> None:
    """The WCS outputs of one frame: ``write(what, path, writer)`` for each (the caller calls
    ``writer(path, res)``, reports errors and ``wrote PATH``). Nothing for a frame not identified.

    ``wcs_writer(path, res)``: the ``.wcs`` writer when ``--wcs-sip`` and ``--wcs-fit`` are their
    defaults (``identify``'s hook); else :func:`write_wcs_file` with them.
    """
    if not res.ok:
        return
    cache = {}
    shaped = partial(write_wcs_file, fit=args.wcs_fit, sip_degree=args.wcs_sip, cache=cache)
    if names.wcs is not None:
        default = wcs_writer is not None and args.wcs_sip is None and args.wcs_fit == "auto"
        write("WCS", names.wcs.path_for(res.name, several), wcs_writer if default else shaped)
    if names.fits is not None:
        write(
            "FITS copy",
            names.fits.path_for(res.name, several),
            partial(write_fits_copy, fit=args.wcs_fit, sip_degree=args.wcs_sip, cache=cache),
        )
    if names.matches is not None:
        write("matches", names.matches.path_for(res.name, several), write_match_table)


def _frame_wcs(res, fit: str, sip_degree, cache: dict):
    from startrack.wcs import frame_wcs

    if "wcs" not in cache:
        cache["wcs"] = frame_wcs(res, fit=fit, sip_degree=sip_degree)
    return cache["wcs"]


def write_wcs_file(out: Path, res, fit: str = "auto", sip_degree: int | None = None, cache=None) -> None:
    """The ``.wcs`` of a frame (:func:`startrack.wcs.frame_wcs` with ``fit`` and ``sip_degree``)."""
    from startrack.wcs import frame_wcs_comments, write_wcs

    w = _frame_wcs(res, fit, sip_degree, {} if cache is None else cache)
    write_wcs(out, w, comments=frame_wcs_comments(res, w))


def write_fits_copy(out: Path, res, fit: str = "auto", sip_degree: int | None = None, cache=None) -> None:
    """The frame's image as a FITS primary HDU with its WCS (``ValueError`` for a centroid-list input)."""
    from startrack.imageio import load_image
    from startrack.wcs import frame_wcs_comments, write_image_fits

    src = Path(str(res.name))
    if src.suffix.lower() == ".json" or not src.is_file():
        raise ValueError(f"{res.name}: no image file (a centroid list?), so no FITS copy")
    img = load_image(src)
    w = _frame_wcs(res, fit, sip_degree, {} if cache is None else cache)
    comments = [
        *frame_wcs_comments(res, w),
        f"pixels of {src.name} ({img.dtype}, {img.channels} channel(s); colour as the mean of the channels)",
    ]
    write_image_fits(out, img.pixels, w, comments=comments, dtype=img.dtype)


def write_match_table(out: Path, res) -> None:
    """The frame's identified stars (:func:`startrack.wcs.match_table`), CSV or FITS by ``out``'s suffix."""
    from startrack.wcs import match_table, write_matches

    write_matches(out, match_table(res), comments=[f"startrack identify: {res.name}"])
