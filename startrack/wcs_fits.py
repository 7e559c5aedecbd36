"""The FITS boundary shared by the WCS modules: astropy (optional), RA/Dec in degrees, ASCII header text.

:func:`require_astropy` imports astropy's ``fits`` and ``WCS`` with a clear error when it is missing
(``pip install startrack[fits]``); :func:`radec_deg_from_vectors` / :func:`vectors_from_radec_deg`
convert ICRS unit vectors to and from the degrees FITS speaks; :func:`ascii_text` escapes what a FITS
header cannot hold and :func:`wcs_header` is a WCS's header with astrometry.net's ``IMAGEW``/``IMAGEH``.
Pixel conventions are those of docs/architecture.md, as in :mod:`startrack.wcs`.
"""

from __future__ import annotations

import numpy as np

from startrack.geometry import radec_to_vectors, vectors_to_radec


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


def ascii_text(text) -> str:
    """``text`` with every non-ASCII character escaped (``\\xe9``, ``\\u2019``): FITS headers hold ASCII only."""
    return str(text).encode("ascii", "backslashreplace").decode("ascii")


def wcs_header(wcs, comments=()):
    """The FITS header (``astropy.io.fits.Header``) of a WCS, with ``IMAGEW``/``IMAGEH`` like astrometry.net's."""
    hdr = wcs.to_header(relax=True)
    if wcs.pixel_shape is not None:
        hdr["IMAGEW"] = (int(wcs.pixel_shape[0]), "Image width, in pixels.")
        hdr["IMAGEH"] = (int(wcs.pixel_shape[1]), "Image height, in pixels.")
    for c in comments:
        hdr.add_comment(ascii_text(c))
    return hdr


__all__ = ["require_astropy", "radec_deg_from_vectors", "vectors_from_radec_deg", "ascii_text", "wcs_header"]
