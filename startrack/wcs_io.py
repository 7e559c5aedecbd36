"""An identified frame's image with its WCS as a FITS file, and its matched stars as a CSV or FITS table.

:func:`write_image_fits` writes an image with a WCS header (integer samples kept when they fit);
:func:`match_table` lists the identified stars of a :class:`startrack.app.solver.FrameResult`
(astrometry.net's ``.corr`` in spirit), :func:`write_matches` / :func:`read_matches` write and read it.
Pixels are startrack's 0-based ones (docs/architecture.md); FITS pixels are these + 1.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from startrack.geometry import ARCSEC_PER_RAD, angle_between_rad
from startrack.io_util import atomic_path
from startrack.wcs_fits import ascii_text, require_astropy, wcs_header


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


__all__ = ["write_image_fits", "MATCH_COLUMNS", "match_table", "write_matches", "read_matches"]
