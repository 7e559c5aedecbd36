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
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from startrack.attitude import radec_roll_from_R
from startrack.camera import Camera
from startrack.geometry import ARCSEC_PER_RAD, angle_between_rad, east_north, radec_to_vectors, vectors_to_radec
from startrack.io_util import atomic_path


def require_astropy():
    try:
        from astropy.io import fits
        from astropy.wcs import WCS
    except ImportError as exc:  # pragma: no cover - optional dependency
        raise ImportError(
            "FITS WCS support needs astropy: pip install 'startrack[fits]' "
            "(or .venv/bin/pip install -c constraints-debian12.txt astropy)"
        ) from exc
    return fits, WCS


# ---- sky vectors <-> RA/Dec -------------------------------------------------
# FITS speaks degrees: thin wrappers of startrack.geometry's radian functions
def radec_deg_from_vectors(v) -> tuple[np.ndarray, np.ndarray]:
    """RA in [0, 360) and Dec (degrees) of directions (..., 3) in ICRS."""
    ra, dec = vectors_to_radec(v)
    ra_deg = np.degrees(ra)
    return np.where(ra_deg >= 360.0, 0.0, ra_deg), np.degrees(dec)


def vectors_from_radec_deg(ra_deg, dec_deg) -> np.ndarray:
    """ICRS unit vectors (..., 3) of RA/Dec in degrees."""
    return radec_to_vectors(np.radians(np.asarray(ra_deg, float)), np.radians(np.asarray(dec_deg, float)))


# ---- writing ----------------------------------------------------------------
SIP_START_DEGREE = {"LENSMODEL_OPENCV4": 3, "LENSMODEL_OPENCV5": 3, "LENSMODEL_OPENCV8": 4, "LENSMODEL_OPENCV12": 4}
"""The lowest SIP degree tried for a lens model (:func:`default_sip_degree` raises it until the fit is good)."""
MAX_SIP_DEGREE = 9
SIP_TOLERANCE_PX = 0.02
"""Largest pixel error of an automatically chosen SIP polynomial over the imager (0.02 px: ~1.4″ at 70″/px)."""


def _check_sip_degree(sip_degree) -> int:
    d = int(sip_degree)
    if d != sip_degree or not 2 <= d <= MAX_SIP_DEGREE:
        raise ValueError(f"SIP degree must be an integer in [2, {MAX_SIP_DEGREE}], got {sip_degree!r}")
    return d


def _pinhole_cd_deg(camera: Camera, R) -> np.ndarray:
    """CD (deg/px) of the pinhole part of ``camera`` with attitude ``R``, tangent point on the optical axis."""
    e, n = east_north(*vectors_to_radec(R[2]))
    return np.degrees(1.0) * np.array(
        [[e @ R[0] / camera.fx_px, e @ R[1] / camera.fy_px], [n @ R[0] / camera.fx_px, n @ R[1] / camera.fy_px]]
    )


def _sip_exponents(degree: int, lowest: int) -> list[tuple[int, int]]:
    return [(p, t - p) for t in range(lowest, degree + 1) for p in range(t + 1)]


def _fit_polynomial(u, v, du, dv, degree: int, lowest: int, scale: float):
    """Least-squares polynomials ``du ≈ Σ a_pq u^p v^q``, ``dv ≈ Σ b_pq u^p v^q`` (lowest ≤ p+q ≤ degree).

    Fitted in units of ``scale`` px (conditioning); returned as (degree+1, degree+1) arrays in px
    units (astropy's ``Sip`` layout, ``a[p, q]``) and the largest error of the fit (px).
    """
    exps = _sip_exponents(degree, lowest)
    un, vn = u / scale, v / scale
    M = np.column_stack([un**p * vn**q for p, q in exps])
    coef, *_ = np.linalg.lstsq(M, np.column_stack([du, dv]) / scale, rcond=None)
    err_px = float(np.max(np.hypot(*(M @ coef * scale - np.column_stack([du, dv])).T)))
    a = np.zeros((2, degree + 1, degree + 1))
    for (p, q), c in zip(exps, coef):
        a[:, p, q] = c * scale ** (1 - p - q)
    return a[0], a[1], err_px


def camera_sip(camera: Camera, sip_degree: int, grid_n: int = 33):
    """SIP polynomials (pixel → TAN plane and back) of a distorted camera, fitted linearly to mrcal.

    The TAN plane is the camera's own pinhole (``fx, fy, cx, cy`` without distortion): a pixel ``q``
    seen in direction ``d = camera.unproject(q)`` lies at ``p = (fx·dx/dz + cx, fy·dy/dz + cy)`` on it,
    so ``A, B`` fit ``p − q`` as polynomials of degree 2…``sip_degree`` in ``q − (cx, cy)`` and
    ``AP, BP`` (degree 1…``sip_degree``, astrometry.net's layout) fit ``q − p`` in ``p − (cx, cy)``,
    both on a ``grid_n × grid_n`` grid spanning the imager's outer pixel edges.

    Returns
    -------
    a, b, ap, bp : (d+1, d+1) float
        Coefficients in pixel units (``a[p, q]`` multiplies ``u^p v^q``), as :class:`astropy.wcs.Sip` takes them.
    max_error_px : float
        Largest error of the forward (A, B) fit over the grid.
    """
    d = _check_sip_degree(sip_degree)
    if camera.is_pinhole:
        raise ValueError("a pinhole camera has no distortion: its WCS is a plain TAN")
    gx = np.linspace(-0.5, camera.width_px - 0.5, int(grid_n))
    gy = np.linspace(-0.5, camera.height_px - 0.5, int(grid_n))
    q = np.stack(np.meshgrid(gx, gy), axis=-1).reshape(-1, 2)
    v = camera.unproject(q)
    c = np.array([camera.cx_px, camera.cy_px])
    p = v[:, :2] / v[:, 2:3] * np.array([camera.fx_px, camera.fy_px]) + c
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{camera.lensmodel} camera: some pixels unproject behind the camera; no TAN-SIP WCS")
    uq, up = q - c, p - c
    scale = camera.focal_length_px
    a, b, err_px = _fit_polynomial(uq[:, 0], uq[:, 1], *(p - q).T, d, 2, scale)
    ap, bp, _ = _fit_polynomial(up[:, 0], up[:, 1], *(q - p).T, d, 1, scale)
    return a, b, ap, bp, err_px


def default_sip_degree(camera: Camera, tol_px: float = SIP_TOLERANCE_PX) -> int | None:
    """The SIP degree of a camera's WCS: None for a pinhole (plain TAN), else the lowest degree from
    :data:`SIP_START_DEGREE` (3 for OPENCV4/5, 4 for OPENCV8/12) up to :data:`MAX_SIP_DEGREE` whose
    fit (:func:`camera_sip`) is within ``tol_px`` everywhere on the imager (the largest when none is)."""
    if camera.is_pinhole:
        return None
    for d in range(SIP_START_DEGREE.get(camera.lensmodel, 3), MAX_SIP_DEGREE + 1):
        if camera_sip(camera, d)[4] <= tol_px:
            return d
    return MAX_SIP_DEGREE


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


def ascii_text(text) -> str:
    """``text`` with every non-ASCII character escaped (``\\xe9``, ``\\u2019``): FITS headers hold ASCII only."""
    return str(text).encode("ascii", "backslashreplace").decode("ascii")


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


def wcs_header(wcs, comments=()):
    """The FITS header (``astropy.io.fits.Header``) of a WCS, with ``IMAGEW``/``IMAGEH`` like astrometry.net's."""
    hdr = wcs.to_header(relax=True)
    if wcs.pixel_shape is not None:
        hdr["IMAGEW"] = (int(wcs.pixel_shape[0]), "Image width, in pixels.")
        hdr["IMAGEH"] = (int(wcs.pixel_shape[1]), "Image height, in pixels.")
    for c in comments:
        hdr.add_comment(ascii_text(c))
    return hdr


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


# ---- the image with its WCS, and the matched stars ---------------------------
def write_image_fits(path, pixels, wcs=None, comments=(), dtype: str | None = None) -> Path:
    """Write an image as the primary HDU of a FITS file with a WCS header, atomically. Returns the path.

    Parameters
    ----------
    path : path
        The ``.fits`` file.
    pixels : (H, W) array
        ``pixels[y, x]`` with startrack's pixel (x, y) (0-based) written as FITS pixel (x + 1, y + 1),
        the convention of every WCS here (the first FITS row is the image's top row, so viewers that
        draw FITS row 1 at the bottom show the image flipped; the WCS agrees with the data).
    wcs : astropy.wcs.WCS or None
        The WCS written in the header (:func:`wcs_header`); its image size must be ``(W, H)``.
    comments : sequence of str
        FITS COMMENT lines (non-ASCII characters escaped).
    dtype : str or None
        The image file's sample type (``"uint8"``, ``"uint16"``...): integral pixels within its range
        are written with it (astropy stores unsigned 16-bit as BITPIX 16 with BZERO 32768, read back
        as ``uint16``), so an integer image keeps its values and type; else float32.
    """
    fits, _ = require_astropy()
    a = np.asarray(pixels)
    if a.ndim != 2:
        raise ValueError(f"pixels must be a 2-D (H, W) image, got shape {a.shape}")
    if wcs is not None and wcs.pixel_shape is not None and tuple(wcs.pixel_shape) != (a.shape[1], a.shape[0]):
        raise ValueError(
            f"the WCS is of a {wcs.pixel_shape[0]}x{wcs.pixel_shape[1]} image, the pixels are {a.shape[1]}x{a.shape[0]}"
        )
    data = _fits_data(a, dtype)
    hdr = wcs_header(wcs, comments) if wcs is not None else fits.Header([("COMMENT", ascii_text(c)) for c in comments])
    hdu = fits.PrimaryHDU(data=data, header=hdr)
    with atomic_path(Path(path), suffix=".fits") as tmp:
        hdu.writeto(str(tmp), overwrite=True)
    return Path(path)


def _fits_data(a: np.ndarray, dtype: str | None) -> np.ndarray:
    """``a`` as ``dtype`` when it is an integer type holding every value exactly, else float32."""
    if dtype is not None and np.dtype(dtype).kind in "ui":
        info = np.iinfo(np.dtype(dtype))
        if (
            a.size
            and np.all(np.isfinite(a))
            and np.all(a == np.round(a))
            and a.min() >= info.min
            and a.max() <= info.max
        ):
            return np.ascontiguousarray(a, dtype=np.dtype(dtype))
    return np.ascontiguousarray(a, dtype=np.float32 if a.dtype.kind != "f" or a.dtype.itemsize <= 4 else a.dtype)


MATCH_COLUMNS = {
    "x_px": "pix",
    "y_px": "pix",
    "hip": "",
    "ra_deg": "deg",
    "dec_deg": "deg",
    "mag": "mag",
    "residual_arcsec": "arcsec",
}
"""Columns of the matched-star table (:func:`match_table`) and their FITS units (TUNITn)."""
_MATCH_FORMATS = {
    "x_px": ".4f",
    "y_px": ".4f",
    "hip": "d",
    "ra_deg": ".9f",
    "dec_deg": ".9f",
    "mag": ".3f",
    "residual_arcsec": ".3f",
}


def match_table(res) -> dict[str, np.ndarray]:
    """The identified stars of a frame, like astrometry.net's ``.corr``: a dict of the :data:`MATCH_COLUMNS`.

    ``x_px, y_px``: the centroid, 0-based startrack pixels ((0, 0) the centre of the top-left
    pixel; FITS/astrometry.net pixels are these + 1); ``hip``; ``ra_deg, dec_deg``: the catalogue
    star (Hipparcos-2, ICRS, proper motion propagated to the solver's epoch); ``mag``: its Hp;
    ``residual_arcsec``: the angle between the centroid's direction through the solved camera
    (distortion included) and attitude and the star's direction (apparent, when aberration was
    corrected), as in the identification's residual RMS.
    """
    if not res.ok:
        raise ValueError(f"{res.name or 'frame'}: not identified, no matched stars")
    px, r, hip = res.matched()
    rows = res.catalog.rows_of(hip)
    R = np.asarray(res.identification.R_cam_icrs, float)
    v = res.solved_camera.unproject(px) @ R
    return {
        "x_px": px[:, 0],
        "y_px": px[:, 1],
        "hip": hip.astype(np.int64),
        "ra_deg": np.degrees(res.catalog.ra_rad[rows]),
        "dec_deg": np.degrees(res.catalog.dec_rad[rows]),
        "mag": np.asarray(res.catalog.mag[rows], float),
        "residual_arcsec": angle_between_rad(v, r) * ARCSEC_PER_RAD,
    }


def _table_kind(path: Path) -> str:
    name = path.name.lower()
    if name.endswith(".csv"):
        return "csv"
    if name.endswith((".fits", ".fit", ".fts")):
        return "fits"
    raise ValueError(f"{path}: a matched-star table must end in .csv or .fits, got {path.suffix or 'no suffix'!r}")


def write_matches(path, table: dict, comments=()) -> Path:
    """Write a :func:`match_table` as CSV (header row of the column names) or as a FITS binary table
    (extension 1, ``TUNITn`` from :data:`MATCH_COLUMNS`, ``comments`` as COMMENT lines), by the path's
    suffix; atomically. Returns the path."""
    path = Path(path)
    kind = _table_kind(path)
    missing = [c for c in MATCH_COLUMNS if c not in table]
    if missing:
        raise ValueError(f"the match table lacks the columns {missing}")
    cols = {c: np.asarray(table[c]).ravel() for c in MATCH_COLUMNS}
    if len({v.size for v in cols.values()}) != 1:
        raise ValueError(f"the match table's columns differ in length: { {c: v.size for c, v in cols.items()} }")
    with atomic_path(path, suffix=path.suffix) as tmp:
        if kind == "csv":
            lines = [",".join(MATCH_COLUMNS)]
            lines += [
                ",".join(format(val, _MATCH_FORMATS[c]) for c, val in zip(MATCH_COLUMNS, vals))
                for vals in zip(*(cols[c].tolist() for c in MATCH_COLUMNS))
            ]
            tmp.write_text("\n".join(lines) + "\n")
        else:
            fits, _ = require_astropy()
            fcols = [
                fits.Column(name=c, format="K" if c == "hip" else "D", unit=u or None, array=cols[c])
                for c, u in MATCH_COLUMNS.items()
            ]
            hdu = fits.BinTableHDU.from_columns(fcols)
            for c in ("x_px, y_px: 0-based pixels, (0, 0) the centre of the top-left pixel (FITS: +1)", *comments):
                hdu.header.add_comment(ascii_text(c))
            fits.HDUList([fits.PrimaryHDU(), hdu]).writeto(str(tmp), overwrite=True)
    return path


def read_matches(path) -> dict[str, np.ndarray]:
    """Read a table written by :func:`write_matches` (CSV or FITS) into a dict of its columns."""
    path = Path(path)
    kind = _table_kind(path)
    if not path.is_file():
        raise FileNotFoundError(f"match table not found: {path}")
    if kind == "csv":
        import csv

        with path.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
        names = list(rows[0]) if rows else list(MATCH_COLUMNS)
        return {
            c: np.array(
                [int(r[c]) if c == "hip" else float(r[c]) for r in rows], dtype=np.int64 if c == "hip" else float
            )
            for c in names
        }
    fits, _ = require_astropy()
    with fits.open(str(path)) as hdul:
        data = hdul[1].data
        return {c: np.array(data[c]) for c in hdul[1].columns.names}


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


@dataclass
class CorrMatches:
    """astrometry.net's matched stars of one frame (a ``.corr`` table), in 0-based startrack pixels.

    Attributes
    ----------
    x_px, y_px : (M,) float
        Field (detected) star positions: ``field_x - 1``, ``field_y - 1``.
    index_x_px, index_y_px : (M,) float
        The index (catalogue) star projected through the solution, minus one.
    index_ra_deg, index_dec_deg : (M,) float
        The catalogue star's position (astrometry.net's index: Tycho-2/2MASS-based, J2000).
    field_ra_deg, field_dec_deg : (M,) float
        The field star's position through the solution.
    match_weight : (M,) float
    """

    x_px: np.ndarray
    y_px: np.ndarray
    index_x_px: np.ndarray
    index_y_px: np.ndarray
    index_ra_deg: np.ndarray
    index_dec_deg: np.ndarray
    field_ra_deg: np.ndarray
    field_dec_deg: np.ndarray
    match_weight: np.ndarray

    @property
    def xy(self) -> np.ndarray:
        return np.column_stack([self.x_px, self.y_px])

    @property
    def index_vectors(self) -> np.ndarray:
        return vectors_from_radec_deg(self.index_ra_deg, self.index_dec_deg)

    def __len__(self) -> int:
        return int(self.x_px.size)


_CORR_COLUMNS = (
    "field_x",
    "field_y",
    "index_x",
    "index_y",
    "index_ra",
    "index_dec",
    "field_ra",
    "field_dec",
    "match_weight",
)


def read_corr(path) -> CorrMatches:
    """Read an astrometry.net ``.corr`` FITS table (see :class:`CorrMatches`; pixels converted to 0-based)."""
    fits, _ = require_astropy()
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f".corr file not found: {path}")
    try:
        with fits.open(str(path)) as hdul:
            if len(hdul) < 2 or not hasattr(hdul[1], "columns"):
                raise ValueError("no binary table in extension 1")
            data = hdul[1].data
            names = {n.lower(): n for n in hdul[1].columns.names}
            missing = [c for c in _CORR_COLUMNS if c not in names]
            if missing:
                raise ValueError(f"missing columns {missing}")
            col = {c: np.array(data[names[c]], dtype=float) for c in _CORR_COLUMNS}
    except ValueError as exc:
        raise ValueError(f"{path}: not an astrometry.net .corr table ({exc})") from None
    except OSError as exc:
        raise ValueError(f"{path}: not a FITS file ({exc})") from None
    return CorrMatches(
        x_px=col["field_x"] - 1.0,
        y_px=col["field_y"] - 1.0,
        index_x_px=col["index_x"] - 1.0,
        index_y_px=col["index_y"] - 1.0,
        index_ra_deg=col["index_ra"],
        index_dec_deg=col["index_dec"],
        field_ra_deg=col["field_ra"],
        field_dec_deg=col["field_dec"],
        match_weight=col["match_weight"],
    )


def read_solved(path) -> dict:
    """The ``KEY=value`` lines of a ``wcsinfo`` text (the openstartracker ``.solved`` files): numbers as float."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f".solved file not found: {path}")
    out = {}
    for i, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if "=" not in line:
            raise ValueError(f"{path}:{i}: expected KEY=value, got {line!r}")
        k, v = (s.strip() for s in line.split("=", 1))
        try:
            out[k] = float(v)
        except ValueError:
            out[k] = v
    return out


def compare_with_corr(x_px, y_px, hip, corr: CorrMatches, hip_vectors_of, radius_px: float = 1.5) -> dict:
    """Pair identified centroids with astrometry.net's matched stars and measure how far apart the stars are.

    Every identified centroid (``hip >= 0``) within ``radius_px`` of a ``.corr``
    field star (0-based pixels, as :func:`read_corr` returns them) is paired
    with its nearest one. ``hip_vectors_of(hip) -> (M, 3)`` gives the ICRS
    directions of HIP numbers (choose the catalogue epoch of the index, about
    J2000). Returns ``compared`` (number of pairs), ``separation_arcsec`` (M,)
    between our HIP star and the index star, and ``pairs``: (x, y, hip,
    separation_arcsec) per pair. The same star gives a few arcsec (catalogue
    differences, proper motion); a wrong identification gives arcminutes.
    """
    from scipy.spatial import cKDTree

    q = np.column_stack([np.asarray(x_px, float), np.asarray(y_px, float)])
    hip = np.asarray(hip, np.int64)
    sel = np.flatnonzero(hip >= 0)
    out = {"compared": 0, "separation_arcsec": np.zeros(0), "pairs": []}
    if sel.size == 0 or len(corr) == 0:
        return out
    d, j = cKDTree(corr.xy).query(q[sel], k=1)
    near = d <= radius_px
    s, j = sel[near], j[near]
    r = np.asarray(hip_vectors_of(hip[s]), float).reshape(-1, 3)
    c = corr.index_vectors[j]
    sep = angle_between_rad(r, c) * ARCSEC_PER_RAD
    out.update(
        compared=int(s.size),
        separation_arcsec=sep,
        pairs=[(float(q[a, 0]), float(q[a, 1]), int(hip[a]), float(e)) for a, e in zip(s, sep)],
    )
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
