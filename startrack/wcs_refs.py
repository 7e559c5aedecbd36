"""astrometry.net references: its ``.corr`` matched-star tables, ``wcsinfo`` text, and a comparison with ours.

:func:`read_corr` reads a ``.corr`` table into :class:`CorrMatches` (pixels converted to startrack's
0-based ones, docs/architecture.md: astrometry.net's ``field_x``, ``field_y``, ``index_x``, ``index_y``
are 1-based), :func:`read_solved` the ``KEY=value`` text of the openstartracker ``.solved`` files, and
:func:`compare_with_corr` pairs identified centroids with astrometry.net's matched stars.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from startrack.geometry import ARCSEC_PER_RAD, angle_between_rad
from startrack.wcs_fits import require_astropy, vectors_from_radec_deg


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


__all__ = ["CorrMatches", "read_corr", "read_solved", "compare_with_corr"]
