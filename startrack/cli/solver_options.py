"""Identification options shared by the commands that identify stars (``identify``, ``calibrate``).

The defaults are those of :class:`startrack.app.solver.SolverConfig`, the one source of them,
repeated here as literals (:data:`DEFAULTS`, :data:`METHODS`) so that building the parser
(``startrack --help``) imports no part of the solver; tests/test_cli_imports.py checks that
they equal the solver's, and that parsing no option gives ``SolverConfig()``.
"""

from __future__ import annotations

import argparse
from types import SimpleNamespace

METHODS = ("auto", "pyramid", "ndsia")
"""The ``--method`` choices: :data:`startrack.app.solver.METHODS`."""
DEFAULTS = dict(
    method="auto",
    sigma_arcsec=None,
    n_sigma=3.0,
    mag_limit=None,
    max_stars=30,
    improved=True,
    focal_uncertainty=None,
    oa_uncertainty_px=None,
    max_false_match_probability=1e-8,
    obstime_utc=None,
    velocity_kms=None,
    image_time=True,
    carry_camera=False,
)
"""The :class:`~startrack.app.solver.SolverConfig` defaults of the options below."""
_D = SimpleNamespace(**DEFAULTS)


def add_solver_options(p: argparse.ArgumentParser, carry_camera: bool = False) -> None:
    """Register the identification options on a subcommand's parser (``carry_camera``: with ``--carry-camera``,
    which only ``identify`` takes: ``calibrate`` compares the nominal camera's identifications with the
    calibrated one's, which a carried camera would blur)."""
    g = p.add_argument_group("identification")
    g.add_argument(
        "--method",
        choices=METHODS,
        default=_D.method,
        help=f"identification algorithm (default {_D.method}: Pyramid, then NDSIA when it fails)",
    )
    g.add_argument(
        "--sigma-arcsec",
        type=float,
        default=_D.sigma_arcsec,
        help="1σ direction error for the range searches (default 0.25 px at the plate scale, "
        "widened on a failed frame)",
    )
    g.add_argument(
        "--n-sigma",
        type=float,
        default=_D.n_sigma,
        help=f"range-search half width in σ, ε = N·σ (default {_D.n_sigma:g}, as in the paper)",
    )
    g.add_argument(
        "--mag-limit", type=float, default=_D.mag_limit, help="catalogue magnitude limit (default: ~22 stars per FOV)"
    )
    g.add_argument(
        "--max-stars",
        type=int,
        default=_D.max_stars,
        help=f"brightest centroids used by the search (default {_D.max_stars})",
    )
    g.add_argument(
        "--focal-uncertainty",
        type=float,
        default=_D.focal_uncertainty,
        metavar="FRACTION",
        help="1-sigma of the true focal length about the camera model's, a fraction (default: 0.03 for "
        "the searches; for the attitude sigma the model's own, when startrack calibrate wrote it, else 0.03)",
    )
    g.add_argument(
        "--oa-uncertainty-px",
        type=float,
        default=_D.oa_uncertainty_px,
        metavar="PX",
        help="1-sigma of the optical axis about the model's, px (default: 3 %% of half the larger side "
        "for the searches; for the attitude sigma the model's own, when startrack calibrate wrote it, else the same)",
    )
    g.add_argument(
        "--max-false-match-probability",
        type=float,
        default=_D.max_false_match_probability,
        metavar="P",
        help="accept an answer only when a random field would match as well with at most "
        f"this probability, the hypotheses tried included (default "
        f"{_D.max_false_match_probability:g})",
    )
    g.add_argument(
        "--paper",
        action="store_true",
        help="the paper's NDSIA (one ε = 3σ, unique triangles; no verification or camera refit)",
    )
    if carry_camera:
        _add_carry_camera(g)
    a = p.add_argument_group("stellar aberration")
    a.add_argument(
        "--obstime",
        metavar="UTC",
        default=_D.obstime_utc,
        help="observation time (ISO 8601, UTC) for stellar aberration (Earth's orbital motion, up to "
        "20.5″); default: the image's FITS DATE-OBS or EXIF time when it has one, else none",
    )
    a.add_argument(
        "--velocity-kms",
        metavar="VX,VY,VZ",
        type=_velocity,
        default=_D.velocity_kms,
        help="the observer's velocity relative to Earth (e.g. an orbit), GCRS axes, km/s",
    )
    a.add_argument(
        "--no-image-time",
        dest="image_time",
        action="store_false",
        default=_D.image_time,
        help="do not read the observation time from the images",
    )


def _add_carry_camera(g) -> None:
    """``--carry-camera`` (``identify`` only: see :func:`add_solver_options`)."""
    g.add_argument(
        "--carry-camera",
        action="store_true",
        default=_D.carry_camera,
        help="frames of one camera: try the camera the last answer fitted first (Pyramid through it), so "
        "that a drifted camera pays NDSIA and the refit on its first frame only; an answer then depends on "
        "the frames before it",
    )


def _velocity(text: str) -> tuple:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected VX,VY,VZ in km/s, got {text!r}") from None
    if len(v) != 3:
        raise argparse.ArgumentTypeError(f"expected three numbers VX,VY,VZ in km/s, got {text!r}")
    return v


def solver_config(args: argparse.Namespace, **overrides):
    """The :class:`~startrack.app.solver.SolverConfig` of parsed options (``ValueError`` with a clear message when
    out of range)."""
    from startrack.app.solver import SolverConfig

    kw = dict(
        method=args.method,
        sigma_arcsec=args.sigma_arcsec,
        n_sigma=args.n_sigma,
        mag_limit=args.mag_limit,
        max_stars=args.max_stars,
        improved=not args.paper,
        focal_uncertainty=args.focal_uncertainty,
        oa_uncertainty_px=args.oa_uncertainty_px,
        max_false_match_probability=args.max_false_match_probability,
        obstime_utc=args.obstime,
        velocity_kms=args.velocity_kms,
        image_time=args.image_time,
        carry_camera=getattr(args, "carry_camera", _D.carry_camera),
    )
    kw.update(overrides)
    return SolverConfig(**kw)
