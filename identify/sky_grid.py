"""A grid of the sky for nearest-neighbour look-ups in a deep catalogue: declination bands cut into cells of
right ascension about as wide as they are high, the stars in cell order.

The ambiguity audit asks, twice a frame, for the three catalogue stars nearest each identified star's
direction (:func:`startrack.identify.audit.nearest_stars`). Scanning the cone of the frame in a
31,000-star catalogue reads all of it each time (~0.75 MB, from memory on this project's machine: ~0.2 ms
a call, docs/architecture.md); :func:`nearest_in_grid` reads only the cells within a small radius of each
direction, and says for which directions that radius held the answer (the others are left to the scan).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SkyGrid:
    """Unit vectors in cell order.

    Band ``b`` holds declinations ``[-π/2 + b·h, -π/2 + (b+1)·h)`` (``h`` = ``band_height_rad``), cut into
    ``band_cells[b]`` cells of equal right-ascension width from RA 0; cell ``c`` of band ``b`` is global cell
    ``band_first[b] + c``, whose stars are ``vectors[cell_start[g]:cell_start[g + 1]]``, in ascending row
    order of the source.

    Attributes
    ----------
    source : (N, 3) array
        The array the grid was built from (:func:`startrack.identify.audit.nearest_stars` checks that it is
        given the same one).
    vectors : (N, 3) float64
        The same vectors, in cell order.
    rows : (N,) int64
        Each one's row in ``source``.
    cell_start : (C + 1,) int64
        Offsets of the cells in ``vectors``.
    band_first, band_cells : (B,) int64
        First global cell and number of cells of each band.
    band_height_rad : float
        Height of a band (rad).
    """

    source: np.ndarray
    vectors: np.ndarray
    rows: np.ndarray
    cell_start: np.ndarray
    band_first: np.ndarray
    band_cells: np.ndarray
    band_height_rad: float


def default_band_height_rad(n_stars: int, k: int = 3) -> float:
    """Twice the radius that holds ``k`` of ``n_stars`` stars spread evenly over the sphere (k stars per π r²
    of 4π sr), at most π/4: a cell then holds ~4k/π stars, and a look-up of that radius the k nearest
    almost always."""
    return float(min(2.0 * np.sqrt(4.0 * k / max(int(n_stars), 1)), np.pi / 4))


def build_sky_grid(vectors_icrs, band_height_rad: float | None = None) -> SkyGrid:
    """The :class:`SkyGrid` of unit vectors ``vectors_icrs`` (N, 3), bands ``band_height_rad`` high (default
    :func:`default_band_height_rad`)."""
    source = vectors_icrs
    v = np.ascontiguousarray(vectors_icrs, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vectors_icrs must be (N, 3), got shape {v.shape}")
    h = default_band_height_rad(v.shape[0]) if band_height_rad is None else float(band_height_rad)
    if not 0.0 < h <= np.pi:
        raise ValueError(f"band_height_rad must be in (0, π], got {band_height_rad!r}")
    n_bands = int(np.ceil(np.pi / h))
    h = np.pi / n_bands  # whole bands from pole to pole
    lower = -np.pi / 2 + h * np.arange(n_bands)
    widest = np.maximum(np.cos(lower), np.cos(lower + h))  # a cell's width (rad) is at most its band's height
    widest[(lower < 0) & (lower + h > 0)] = 1.0
    cells = np.maximum(1, np.floor(2 * np.pi * widest / h)).astype(np.int64)
    first = np.concatenate([[0], np.cumsum(cells)[:-1]])
    dec = np.arcsin(np.clip(v[:, 2], -1.0, 1.0))
    ra = np.mod(np.arctan2(v[:, 1], v[:, 0]), 2 * np.pi)
    band = np.clip(((dec + np.pi / 2) / h).astype(np.int64), 0, n_bands - 1)
    cell = np.minimum((ra / (2 * np.pi) * cells[band]).astype(np.int64), cells[band] - 1)
    key = first[band] + cell
    order = np.argsort(key, kind="stable")  # a cell's stars in ascending row order
    start = np.concatenate([[0], np.cumsum(np.bincount(key, minlength=int(cells.sum())))])
    return SkyGrid(source, np.ascontiguousarray(v[order]), order.astype(np.int64), start, first, cells, float(h))


def grid_kernel_args(grid: SkyGrid) -> tuple:
    """The grid as :func:`startrack.identify.sky_grid_kernels._nearest_in_grid` takes it: its arrays, band
    height and the cap read around a direction (rad, below π/2)."""
    return (
        grid.vectors,
        grid.rows,
        grid.cell_start,
        grid.band_first,
        grid.band_cells,
        float(grid.band_height_rad),
        min(grid.band_height_rad, np.pi / 2),
    )


def nearest_in_grid(grid: SkyGrid, w, k: int):
    """``(chord distances (N, k), rows (N, k), found (N,) bool)``: each direction's ``k`` nearest stars of
    ``grid.source`` where they lie within ``grid``'s band height of it (``found``), as
    :func:`startrack.identify.audit.nearest_stars` gives them (equal dot products: the lower row first);
    elsewhere undefined (``found`` False)."""
    from startrack.identify.sky_grid_kernels import _nearest_in_grid

    w = np.ascontiguousarray(np.asarray(w, float).reshape(-1, 3))
    n = w.shape[0]
    d, j, found = np.empty((n, k)), np.empty((n, k), np.int64), np.zeros(n, np.bool_)
    if n and k and grid.vectors.shape[0] >= k:
        _nearest_in_grid(w, *grid_kernel_args(grid), d, j, found)
    return d, j, found


__all__ = ["SkyGrid", "build_sky_grid", "default_band_height_rad", "nearest_in_grid"]
