"""FITS world coordinate systems (TAN, TAN-SIP) for identified frames, and astrometry.net references.

Writing: :func:`wcs_from_camera` turns a camera model and an attitude into a
FITS TAN WCS (exact for a pinhole camera; a fitted TAN-SIP when the camera has
distortion), :func:`wcs_from_matches` fits one to matched stars the way
astrometry.net does, :func:`frame_wcs` picks between them for a
:class:`startrack.app.solver.FrameResult` and :func:`write_wcs` writes the header
as a data-less FITS file (astrometry.net's ``.wcs`` format).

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
        raise ImportError("FITS WCS support needs astropy: pip install 'startrack[fits]' "
                          "(or .venv/bin/pip install -c constraints-debian12.txt astropy)") from exc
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
def wcs_from_camera(camera: Camera, R_cam_icrs, sip_degree: int = 3, grid_n: int = 25):
    """A FITS WCS (``astropy.wcs.WCS``) of a camera with attitude ``R_cam_icrs``.

    For a pinhole camera the TAN projection is exact: the tangent point is the
    principal-point direction, ``CRPIX = (cx + 1, cy + 1)`` and
    ``CD = [e·x̂/fx, e·ŷ/fy; n·x̂/fx, n·ŷ/fy]`` in degrees per pixel (east/north
    ``e, n`` at the tangent point, ``x̂, ŷ`` the camera axes in ICRS). With
    distortion, a TAN-SIP of ``sip_degree`` (tangent point on the optical axis)
    fitted by astropy to a ``grid_n × grid_n`` pixel grid unprojected by mrcal.
    """
    _, WCS = require_astropy()
    R = np.asarray(R_cam_icrs, float)
    if R.shape != (3, 3):
        raise ValueError(f"R_cam_icrs must be 3x3, got shape {R.shape}")
    e, n = east_north(*vectors_to_radec(R[2]))
    ra0, dec0 = radec_deg_from_vectors(R[2])
    deg = np.degrees(1.0)
    cd = deg * np.array([[e @ R[0] / camera.fx_px, e @ R[1] / camera.fy_px],
                         [n @ R[0] / camera.fx_px, n @ R[1] / camera.fy_px]])
    w = WCS(naxis=2)
    w.wcs.ctype = ["RA---TAN", "DEC--TAN"]
    w.wcs.cunit = ["deg", "deg"]
    w.wcs.crval = [float(ra0), float(dec0)]
    w.wcs.crpix = [camera.cx_px + 1.0, camera.cy_px + 1.0]
    w.wcs.cd = cd
    w.wcs.radesys = "ICRS"
    w.pixel_shape = (camera.width_px, camera.height_px)
    if camera.is_pinhole:
        return w
    from astropy.coordinates import SkyCoord
    gx = np.linspace(-0.5, camera.width_px - 0.5, grid_n)
    gy = np.linspace(-0.5, camera.height_px - 0.5, grid_n)
    q = np.stack(np.meshgrid(gx, gy), axis=-1).reshape(-1, 2)
    ra, dec = radec_deg_from_vectors(camera.unproject(q) @ R)
    sky = SkyCoord(ra, dec, unit="deg", frame="icrs")
    return _fit(q, sky, proj_point=SkyCoord(float(ra0), float(dec0), unit="deg", frame="icrs"),
                sip_degree=sip_degree, shape=(camera.width_px, camera.height_px))


def _fit(q_px, sky, proj_point, sip_degree, shape):
    from astropy.wcs.utils import fit_wcs_from_points
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        w = fit_wcs_from_points((q_px[:, 0], q_px[:, 1]), sky, proj_point=proj_point, projection="TAN",
                                sip_degree=sip_degree)
    w.pixel_shape = shape
    return w


def wcs_from_matches(px, r_icrs, width_px: int, height_px: int, sip_degree: int | None = None,
                     principal_point_px=None, iterations: int = 3):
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
        raise ValueError(f"fitting a {'TAN' if not sip_degree else f'TAN-SIP degree {sip_degree}'} WCS needs at "
                         f"least {need} matched stars, got {px.shape[0]}")
    pp = ((width_px - 1) / 2.0, (height_px - 1) / 2.0) if principal_point_px is None else principal_point_px
    ra, dec = radec_deg_from_vectors(r)
    sky = SkyCoord(ra, dec, unit="deg", frame="icrs")
    shape = (int(width_px), int(height_px))
    w = _fit(px, sky, proj_point="center", sip_degree=None, shape=shape)
    for i in range(max(1, int(iterations))):
        ra0, dec0 = w.all_pix2world(float(pp[0]), float(pp[1]), 0)
        last = i == max(1, int(iterations)) - 1
        w = _fit(px, sky, proj_point=SkyCoord(float(ra0), float(dec0), unit="deg", frame="icrs"),
                 sip_degree=(sip_degree or None) if last else None, shape=shape)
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


def frame_wcs(res, fit: str = "auto", min_stars_fit: int = 8):
    """The WCS of an identified :class:`~startrack.app.solver.FrameResult`.

    ``fit="camera"``: from the camera model (or its in-frame fit) and the solved
    attitude (:func:`wcs_from_camera`); ``fit="matches"``: a TAN fitted to the
    identified stars (:func:`wcs_from_matches`), which absorbs a wrong nominal
    focal length; ``"auto"``: matches when at least ``min_stars_fit`` stars are
    identified, else camera.
    """
    if fit not in ("auto", "camera", "matches"):
        raise ValueError(f"fit must be 'auto', 'camera' or 'matches', got {fit!r}")
    if not res.ok:
        raise ValueError(f"{res.name or 'frame'}: not identified, no WCS")
    px, r, _ = res.matched()
    if fit == "matches" or (fit == "auto" and px.shape[0] >= min_stars_fit):
        cam = res.solved_camera
        return wcs_from_matches(px, r, cam.width_px, cam.height_px, principal_point_px=(cam.cx_px, cam.cy_px))
    return wcs_from_camera(res.solved_camera, res.identification.R_cam_icrs)


def wcs_header(wcs, comments=()):
    """The FITS header (``astropy.io.fits.Header``) of a WCS, with ``IMAGEW``/``IMAGEH`` like astrometry.net's."""
    hdr = wcs.to_header(relax=True)
    if wcs.pixel_shape is not None:
        hdr["IMAGEW"] = (int(wcs.pixel_shape[0]), "Image width, in pixels.")
        hdr["IMAGEH"] = (int(wcs.pixel_shape[1]), "Image height, in pixels.")
    for c in comments:
        hdr.add_comment(str(c))
    return hdr


def write_wcs(path, wcs, comments=()) -> Path:
    """Write a WCS as a data-less FITS file (astrometry.net's ``.wcs`` layout), atomically. Returns the path."""
    fits, _ = require_astropy()
    path = Path(path)
    hdu = fits.PrimaryHDU(header=wcs_header(wcs, comments))
    with atomic_path(path, suffix=".wcs") as tmp:
        hdu.writeto(str(tmp), overwrite=True)
    return path


def write_frame_wcs(path, res, fit: str = "auto") -> Path:
    """:func:`frame_wcs` of an identified frame, written with :func:`write_wcs` (comments name the image and method)."""
    w = frame_wcs(res, fit=fit)
    ident = res.identification
    return write_wcs(path, w, comments=(f"startrack identify: {res.name}",
                                        f"method {ident.method}, {ident.n_identified} stars identified, "
                                        f"residual {ident.residual_rms_arcsec:.2f} arcsec"))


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
        raise ValueError(f"{path}: expected a celestial TAN WCS (CTYPE1 'RA---TAN[-SIP]'), got "
                         f"{hdr.get('CTYPE1')!r}")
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
    out = {"ra_deg": ra, "dec_deg": dec, "roll_deg": roll, "R_cam_icrs": R,
           "mirrored": bool((v[2] - b) @ y < 0),
           "pixscale_arcsec": float(angle_between_rad(v[1], b) * ARCSEC_PER_RAD)}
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


_CORR_COLUMNS = ("field_x", "field_y", "index_x", "index_y", "index_ra", "index_dec", "field_ra", "field_dec",
                 "match_weight")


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
    return CorrMatches(x_px=col["field_x"] - 1.0, y_px=col["field_y"] - 1.0, index_x_px=col["index_x"] - 1.0,
                       index_y_px=col["index_y"] - 1.0, index_ra_deg=col["index_ra"],
                       index_dec_deg=col["index_dec"], field_ra_deg=col["field_ra"],
                       field_dec_deg=col["field_dec"], match_weight=col["match_weight"])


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
    out.update(compared=int(s.size), separation_arcsec=sep,
               pairs=[(float(q[a, 0]), float(q[a, 1]), int(hip[a]), float(e)) for a, e in zip(s, sep)])
    return out


__all__ = ["wcs_from_camera", "wcs_from_matches", "frame_wcs", "image_center_vector", "wcs_header", "write_wcs",
           "write_frame_wcs", "wcs_output_path", "read_wcs", "wcs_pixel_to_vectors", "wcs_vectors_to_pixel",
           "wcs_pointing", "CorrMatches", "read_corr", "read_solved", "compare_with_corr", "radec_deg_from_vectors",
           "vectors_from_radec_deg"]
