"""FITS world coordinate systems (TAN, TAN-SIP) for identified frames, and astrometry.net references.

Writing: :func:`wcs_from_camera` turns a camera model and an attitude into a
FITS TAN WCS (exact for a pinhole camera; a TAN-SIP when the camera has
distortion, its polynomials and their inverse fitted linearly to mrcal's
projection by :func:`camera_sip`, degree :func:`default_sip_degree`),
:func:`wcs_from_matches` fits one to matched stars the way astrometry.net does,
:func:`frame_wcs` picks between them for a
:class:`startrack.app.solver.FrameResult` (the camera's TAN-SIP whenever the
camera has distortion), :func:`wcs_residuals_arcsec` checks one at the identified
stars, :func:`write_wcs` writes the header as a data-less FITS file
(astrometry.net's ``.wcs`` format), :func:`write_image_fits` an image with its
WCS, and :func:`match_table` / :func:`write_matches` the identified stars as a
CSV or FITS table (astrometry.net's ``.corr`` in spirit).

Reading: :func:`read_wcs` (``.wcs`` headers), :func:`read_corr` (``.corr``
tables of matched field stars ↔ index stars) and :func:`read_solved` (the
``wcsinfo`` text of the openstartracker references). All FITS work is
astropy's (an optional dependency: ``pip install startrack[fits]``).

This module builds and reads the WCS itself and re-exports the rest, which lives in
:mod:`startrack.wcs_sip` (SIP polynomials of a camera), :mod:`startrack.wcs_io` (image FITS copy,
matched-star table), :mod:`startrack.wcs_refs` (``.corr``/``.solved`` references) and
:mod:`startrack.wcs_fits` (astropy access, degrees, FITS header text).

Pixel conventions
-----------------
startrack pixels are 0-based with (0, 0) the centre of the top-left pixel
(docs/architecture.md); FITS pixels are 1-based with (1, 1) that same centre. Everything
here takes and returns startrack's 0-based pixels and converts at the FITS
boundary: ``CRPIX = (cx + 1, cy + 1)``, and the ``.corr`` columns ``field_x``,
``field_y``, ``index_x``, ``index_y`` (1-based: astrometry.net writes the ``.wcs``
with ``index_x = WCS(index_ra, index_dec)`` at origin 1, checked on the
openstartracker references to 1e-3 px) are returned minus one. astropy calls
are made with ``origin=0``.

Orientation
-----------
A WCS has no camera frame; :func:`wcs_pointing` defines one as startrack does
(+z the direction of the given pixel, +x along image +x, +y = z × x, which is
image +y for an unmirrored image) and reports RA/Dec/roll with
:func:`startrack.attitude.radec_roll_from_R` (tetra3's roll).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from startrack.attitude import radec_roll_from_R
from startrack.camera import Camera
from startrack.geometry import ARCSEC_PER_RAD, angle_between_rad
from startrack.io_util import atomic_path
from startrack.wcs_fits import ascii_text, radec_deg_from_vectors, require_astropy, vectors_from_radec_deg, wcs_header
from startrack.wcs_io import MATCH_COLUMNS, match_table, read_matches, write_image_fits, write_matches
from startrack.wcs_refs import CorrMatches, compare_with_corr, read_corr, read_solved
from startrack.wcs_sip import (
    MAX_SIP_DEGREE,
    SIP_START_DEGREE,
    SIP_TOLERANCE_PX,
    _check_sip_degree,
    _pinhole_cd_deg,
    camera_sip,
    default_sip_degree,
)


# ---- writing ----------------------------------------------------------------
def wcs_from_camera(camera: Camera, R_cam_icrs, sip_degree: int | None = None, grid_n: int = 33):
    """A FITS WCS (``astropy.wcs.WCS``) of a camera with attitude ``R_cam_icrs``.

    The tangent point is the principal-point direction, ``CRPIX = (cx + 1, cy + 1)`` and
    ``CD = [e·x̂/fx, e·ŷ/fy; n·x̂/fx, n·ŷ/fy]`` in degrees per pixel (east/north
    ``e, n`` at the tangent point, ``x̂, ŷ`` the camera axes in ICRS): exact for a pinhole
    camera. With distortion, a TAN-SIP: the SIP polynomials of :func:`camera_sip`
    (``sip_degree``; None: :func:`default_sip_degree`), with their inverse (AP, BP).
    ``sip_degree`` is ignored for a pinhole camera.
    """
    _, WCS = require_astropy()
    R = np.asarray(R_cam_icrs, float)
    if R.shape != (3, 3):
        raise ValueError(f"R_cam_icrs must be 3x3, got shape {R.shape}")
    ra0, dec0 = radec_deg_from_vectors(R[2])
    w = WCS(naxis=2)
    w.wcs.ctype = ["RA---TAN", "DEC--TAN"]
    w.wcs.cunit = ["deg", "deg"]
    w.wcs.crval = [float(ra0), float(dec0)]
    w.wcs.crpix = [camera.cx_px + 1.0, camera.cy_px + 1.0]
    w.wcs.cd = _pinhole_cd_deg(camera, R)
    w.wcs.radesys = "ICRS"
    w.pixel_shape = (camera.width_px, camera.height_px)
    if camera.is_pinhole:
        return w
    from astropy.wcs import Sip

    degree = default_sip_degree(camera) if sip_degree is None else sip_degree
    a, b, ap, bp, _ = camera_sip(camera, degree, grid_n=grid_n)
    w.wcs.ctype = ["RA---TAN-SIP", "DEC--TAN-SIP"]
    w.sip = Sip(a, b, ap, bp, w.wcs.crpix)
    w.wcs.set()
    return w


def _fit(q_px, sky, proj_point, sip_degree, shape):
    from astropy.wcs.utils import fit_wcs_from_points

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        w = fit_wcs_from_points(
            (q_px[:, 0], q_px[:, 1]), sky, proj_point=proj_point, projection="TAN", sip_degree=sip_degree
        )
    w.pixel_shape = shape
    return w


def wcs_from_matches(
    px,
    r_icrs,
    width_px: int,
    height_px: int,
    sip_degree: int | None = None,
    principal_point_px=None,
    iterations: int = 3,
):
    """A TAN (or TAN-SIP) WCS least-squares fitted to matched stars, as astrometry.net's tweak does.

    A pinhole camera is a TAN projection whose tangent point is the optical
    axis. astropy's ``fit_wcs_from_points`` fits CD and CRPIX with the tangent
    point (CRVAL) held fixed; this calls it ``iterations`` times, each time
    with the tangent point moved to the sky direction of the principal point
    under the previous fit, so that the fitted plane is the image plane.

    Parameters
    ----------
    px : (M, 2) float
        0-based pixel positions of the identified stars.
    r_icrs : (M, 3) float
        Their catalogue ICRS unit vectors.
    width_px, height_px : int
        Image size (written as ``IMAGEW``/``IMAGEH``).
    sip_degree : int or None
        SIP polynomial degree (None: plain TAN, 6 parameters, needs at least 4 stars;
        degree d needs at least 4 + (d+1)(d+2) stars).
    principal_point_px : (2,) or None
        Where the optical axis meets the image (0-based); default the image centre.
    """
    from astropy.coordinates import SkyCoord

    px = np.asarray(px, float).reshape(-1, 2)
    r = np.asarray(r_icrs, float).reshape(-1, 3)
    if px.shape[0] != r.shape[0]:
        raise ValueError(f"px and r_icrs must have the same length, got {px.shape[0]} and {r.shape[0]}")
    need = 4 if not sip_degree else 4 + (sip_degree + 1) * (sip_degree + 2)
    if px.shape[0] < need:
        raise ValueError(
            f"fitting a {'TAN' if not sip_degree else f'TAN-SIP degree {sip_degree}'} WCS needs at "
            f"least {need} matched stars, got {px.shape[0]}"
        )
    pp = ((width_px - 1) / 2.0, (height_px - 1) / 2.0) if principal_point_px is None else principal_point_px
    ra, dec = radec_deg_from_vectors(r)
    sky = SkyCoord(ra, dec, unit="deg", frame="icrs")
    shape = (int(width_px), int(height_px))
    w = _fit(px, sky, proj_point="center", sip_degree=None, shape=shape)
    for i in range(max(1, int(iterations))):
        ra0, dec0 = w.all_pix2world(float(pp[0]), float(pp[1]), 0)
        last = i == max(1, int(iterations)) - 1
        w = _fit(
            px,
            sky,
            proj_point=SkyCoord(float(ra0), float(dec0), unit="deg", frame="icrs"),
            sip_degree=(sip_degree or None) if last else None,
            shape=shape,
        )
    return w


def image_center_vector(R_cam_icrs, camera: Camera, px=None) -> np.ndarray:
    """ICRS unit vector seen at a pixel (default the image centre ((W-1)/2, (H-1)/2)).

    This is where peers (cedar-solve, tetra3rs, astrometry.net's ``RA_CENTER``)
    report the pointing. It differs from the optical axis ``R_cam_icrs[2]``
    when the principal point is not at the centre, e.g. after an in-frame
    camera fit moved it (by up to ~25 px, 16′, on the ESA frames).
    """
    q = np.asarray(camera.center_px if px is None else px, float)
    return np.asarray(R_cam_icrs, float).T @ camera.unproject(q)


def frame_wcs(res, fit: str = "auto", min_stars_fit: int = 8, sip_degree: int | None = None):
    """The WCS of an identified :class:`~startrack.app.solver.FrameResult`.

    ``fit="camera"``: from the solved camera (the nominal one or its in-frame fit, distortion
    kept) and the solved attitude (:func:`wcs_from_camera`: TAN for a pinhole, TAN-SIP of
    ``sip_degree`` (None: :func:`default_sip_degree`) when the camera has distortion);
    ``fit="matches"``: a TAN (TAN-SIP of ``sip_degree`` when given) fitted to the identified
    stars (:func:`wcs_from_matches`), which absorbs a wrong nominal focal length; ``"auto"``:
    the camera's TAN-SIP when the camera has distortion (a TAN fitted to the stars would drop
    it: ~1′ on a 27° lens with k1 = −0.12), else matches when at least ``min_stars_fit`` stars
    are identified, else camera.
    """
    if fit not in ("auto", "camera", "matches"):
        raise ValueError(f"fit must be 'auto', 'camera' or 'matches', got {fit!r}")
    if sip_degree is not None:
        _check_sip_degree(sip_degree)
    if not res.ok:
        raise ValueError(f"{res.name or 'frame'}: not identified, no WCS")
    px, r, _ = res.matched()
    cam = res.solved_camera
    if fit == "matches" or (fit == "auto" and cam.is_pinhole and px.shape[0] >= min_stars_fit):
        return wcs_from_matches(
            px, r, cam.width_px, cam.height_px, sip_degree=sip_degree, principal_point_px=(cam.cx_px, cam.cy_px)
        )
    return wcs_from_camera(cam, res.identification.R_cam_icrs, sip_degree=sip_degree)


def wcs_residuals_arcsec(wcs, px, r_icrs) -> np.ndarray:
    """Angles (arcsec, (M,)) between the sky directions a WCS gives at pixels ``px`` (M, 2), 0-based,
    through astropy (SIP included), and the directions ``r_icrs`` (M, 3) of the stars seen there."""
    v = wcs_pixel_to_vectors(wcs, px)
    return angle_between_rad(v, np.asarray(r_icrs, float).reshape(-1, 3)) * ARCSEC_PER_RAD


def wcs_kind(wcs) -> str:
    """``"TAN"`` or ``"TAN-SIP degree N"``."""
    if wcs.sip is None:
        return "TAN"
    return f"TAN-SIP degree {int(np.asarray(wcs.sip.a).shape[0]) - 1}"


def frame_wcs_comments(res, wcs) -> list[str]:
    """FITS COMMENT lines of a frame's WCS: the image (ASCII-escaped), the identification, the WCS kind
    and its check at the identified stars (astropy pixel → sky against their catalogue directions)."""
    ident = res.identification
    px, r, _ = res.matched()
    sep = wcs_residuals_arcsec(wcs, px, r)
    return [
        ascii_text(f"startrack identify: {res.name}"),
        f"method {ident.method}, {ident.n_identified} stars identified, "
        f"residual {ident.residual_rms_arcsec:.2f} arcsec",
        f"camera {res.solved_camera.lensmodel}; WCS {wcs_kind(wcs)}",
        f"WCS pixel->sky at the {sep.size} identified stars: median {np.median(sep):.2f}, max {sep.max():.2f} arcsec",
    ]


def write_wcs(path, wcs, comments=()) -> Path:
    """Write a WCS as a data-less FITS file (astrometry.net's ``.wcs`` layout), atomically. Returns the path."""
    fits, _ = require_astropy()
    path = Path(path)
    hdu = fits.PrimaryHDU(header=wcs_header(wcs, comments))
    with atomic_path(path, suffix=".wcs") as tmp:
        hdu.writeto(str(tmp), overwrite=True)
    return path


def write_frame_wcs(path, res, fit: str = "auto", sip_degree: int | None = None) -> Path:
    """:func:`frame_wcs` of an identified frame, written with :func:`write_wcs` (comments of
    :func:`frame_wcs_comments`; a non-ASCII image name is escaped)."""
    w = frame_wcs(res, fit=fit, sip_degree=sip_degree)
    return write_wcs(path, w, comments=frame_wcs_comments(res, w))


def wcs_output_path(out, image_name: str, several: bool) -> Path:
    """Where ``startrack identify --wcs OUT`` writes the WCS of ``image_name``.

    ``OUT`` an existing directory (or ending in ``/``): ``OUT/<image stem>.wcs``
    (astrometry.net's naming); else ``OUT`` itself for a single image, and
    ``<OUT without suffix>_<image stem><OUT suffix>`` for several images.
    """
    out_s = str(out)
    out = Path(out)
    stem = Path(image_name).stem or "frame"
    if out.is_dir() or out_s.endswith(("/", "\\")):
        return out / f"{stem}.wcs"
    if not several:
        return out
    return out.with_name(f"{out.stem}_{stem}{out.suffix or '.wcs'}")


# ---- reading ----------------------------------------------------------------
def read_wcs(path):
    """``astropy.wcs.WCS`` of a FITS WCS file (e.g. astrometry.net's ``.wcs``); ``pixel_shape`` from IMAGEW/IMAGEH."""
    fits, WCS = require_astropy()
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"WCS file not found: {path}")
    try:
        hdr = fits.getheader(str(path))
    except Exception as exc:
        raise ValueError(f"{path}: not a FITS file ({exc})") from exc
    if "CTYPE1" not in hdr or "RA---TAN" not in str(hdr["CTYPE1"]):
        raise ValueError(f"{path}: expected a celestial TAN WCS (CTYPE1 'RA---TAN[-SIP]'), got {hdr.get('CTYPE1')!r}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "more axes than the image": a header-only file has NAXIS = 0
        w = WCS(hdr)
    if "IMAGEW" in hdr and "IMAGEH" in hdr:
        w.pixel_shape = (int(hdr["IMAGEW"]), int(hdr["IMAGEH"]))
    return w


def wcs_pixel_to_vectors(wcs, px) -> np.ndarray:
    """ICRS unit vectors (M, 3) of 0-based pixel positions (M, 2) through a WCS (SIP included)."""
    px = np.asarray(px, float).reshape(-1, 2)
    ra, dec = wcs.all_pix2world(px[:, 0], px[:, 1], 0)
    return vectors_from_radec_deg(ra, dec)


def wcs_vectors_to_pixel(wcs, r_icrs) -> np.ndarray:
    """0-based pixel positions (M, 2) of ICRS unit vectors (M, 3) through a WCS (SIP included)."""
    ra, dec = radec_deg_from_vectors(np.asarray(r_icrs, float).reshape(-1, 3))
    x, y = wcs.all_world2pix(ra, dec, 0)
    return np.column_stack([x, y])


def wcs_pointing(wcs, x_px: float | None = None, y_px: float | None = None) -> dict:
    """Boresight, roll and FOV of a WCS at a pixel (default the image centre ((W-1)/2, (H-1)/2)).

    Returns ``ra_deg, dec_deg, roll_deg`` (tetra3's roll of the camera frame
    defined in the module docstring), ``R_cam_icrs``, ``mirrored`` (image +y is
    -(z × x)), ``fov_deg`` (horizontal angle between the outer edges of the row
    through the pixel, needs ``pixel_shape``) and ``pixscale_arcsec`` there.
    """
    if x_px is None or y_px is None:
        if wcs.pixel_shape is None:
            raise ValueError("the WCS has no image size (IMAGEW/IMAGEH): give the pixel")
        x_px, y_px = (wcs.pixel_shape[0] - 1) / 2.0, (wcs.pixel_shape[1] - 1) / 2.0
    v = wcs_pixel_to_vectors(wcs, [[x_px, y_px], [x_px + 1.0, y_px], [x_px, y_px + 1.0]])
    b = v[0]
    dx = v[1] - b
    x = dx - (dx @ b) * b
    x /= np.linalg.norm(x)
    y = np.cross(b, x)
    R = np.vstack([x, y, b])
    ra, dec, roll = radec_roll_from_R(R)
    out = {
        "ra_deg": ra,
        "dec_deg": dec,
        "roll_deg": roll,
        "R_cam_icrs": R,
        "mirrored": bool((v[2] - b) @ y < 0),
        "pixscale_arcsec": float(angle_between_rad(v[1], b) * ARCSEC_PER_RAD),
    }
    if wcs.pixel_shape is not None:
        w = wcs.pixel_shape[0]
        e = wcs_pixel_to_vectors(wcs, [[-0.5, y_px], [w - 0.5, y_px]])
        out["fov_deg"] = float(np.degrees(angle_between_rad(e[0], e[1])))
    return out


__all__ = [
    "wcs_from_camera",
    "wcs_from_matches",
    "frame_wcs",
    "image_center_vector",
    "wcs_header",
    "write_wcs",
    "write_frame_wcs",
    "wcs_output_path",
    "read_wcs",
    "wcs_pixel_to_vectors",
    "wcs_vectors_to_pixel",
    "wcs_pointing",
    "CorrMatches",
    "read_corr",
    "read_solved",
    "compare_with_corr",
    "radec_deg_from_vectors",
    "vectors_from_radec_deg",
    "camera_sip",
    "default_sip_degree",
    "wcs_residuals_arcsec",
    "ascii_text",
    "wcs_kind",
    "frame_wcs_comments",
    "write_image_fits",
    "MATCH_COLUMNS",
    "match_table",
    "write_matches",
    "read_matches",
    "SIP_START_DEGREE",
    "MAX_SIP_DEGREE",
    "SIP_TOLERANCE_PX",
]
