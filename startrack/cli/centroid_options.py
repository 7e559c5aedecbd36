"""Centroid tuning options shared by ``centroid``, ``identify`` and ``calibrate``.

Defaults are :func:`startrack.centroid.extract_centroids`'s, repeated as literals so that
building the parser imports no part of the centroider (tests/test_cli_imports.py checks them).
"""

from __future__ import annotations

import argparse
import math

REFINE_MODES = ("none", "gaussian")
"""The ``--refine`` choices: :data:`startrack.centroid.REFINE_MODES`."""
DEFAULTS = dict(
    k_sigma=5.0,
    refine="none",
    psf_sigma_px=None,
    min_area_px=2,
    max_area_px=3000,
    saturation_adu="auto",
    gain_e_per_adu=None,
)
"""The :func:`startrack.centroid.extract_centroids` defaults of the options below."""


class OptionError(ValueError):
    """An option value out of range (the CLI reports it as a usage error)."""


def add_centroid_tuning(p: argparse.ArgumentParser, title: str | None = None) -> None:
    """Register ``--k-sigma``, ``--refine``, ``--psf-sigma``, ``--min-area``, ``--max-area``, ``--saturation``,
    ``--gain`` (in an argument group ``title`` when given)."""
    g = p.add_argument_group(title) if title else p
    g.add_argument(
        "--k-sigma",
        type=float,
        default=DEFAULTS["k_sigma"],
        help=f"detection threshold in sigma (default {DEFAULTS['k_sigma']:g})",
    )
    g.add_argument(
        "--refine",
        choices=REFINE_MODES,
        default=DEFAULTS["refine"],
        help="'gaussian': refine centroids with a pixel-integrated Gaussian fit",
    )
    g.add_argument(
        "--psf-sigma",
        type=float,
        default=None,
        metavar="PX",
        help="PSF sigma in px (default: estimated from each image)",
    )
    g.add_argument(
        "--min-area",
        type=int,
        default=DEFAULTS["min_area_px"],
        metavar="PX",
        help=f"smallest detection area (default {DEFAULTS['min_area_px']})",
    )
    g.add_argument(
        "--max-area",
        type=int,
        default=DEFAULTS["max_area_px"],
        metavar="PX",
        help=f"largest detection area (default {DEFAULTS['max_area_px']})",
    )
    g.add_argument(
        "--saturation",
        type=float,
        default=None,
        metavar="ADU",
        help="saturation level (default: from the file's bit depth / clipped maximum)",
    )
    g.add_argument(
        "--gain",
        type=float,
        default=None,
        metavar="E_PER_ADU",
        help="electrons per ADU: adds the stars' shot noise to their SNR and centroid σ",
    )


def check_centroid_tuning(args) -> None:
    """``OptionError`` naming the option for a value out of range."""
    for name, value, required in (
        ("--k-sigma", args.k_sigma, True),
        ("--psf-sigma", args.psf_sigma, False),
        ("--saturation", args.saturation, False),
        ("--gain", args.gain, False),
    ):
        if value is None and not required:
            continue
        if not (math.isfinite(value) and value > 0):
            raise OptionError(f"{name} must be a finite number > 0, got {value}")
    if args.min_area < 1:
        raise OptionError(f"--min-area must be >= 1 px, got {args.min_area}")
    if args.max_area < args.min_area:
        raise OptionError(f"--max-area ({args.max_area} px) must be >= --min-area ({args.min_area} px)")


def centroid_tuning(args) -> dict:
    """The :func:`startrack.centroid.extract_centroids` keywords of the parsed options."""
    return dict(
        k_sigma=args.k_sigma,
        refine=args.refine,
        psf_sigma_px=args.psf_sigma,
        min_area_px=args.min_area,
        max_area_px=args.max_area,
        saturation_adu="auto" if args.saturation is None else args.saturation,
        gain_e_per_adu=args.gain,
    )
