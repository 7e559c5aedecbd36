"""Size estimates of the identification databases, made before they are built (for memory planning).

Counts come from the sky grid's cells (a declination sweep for an angle of 45° or more, a k-d tree for a
deep, wide one): the number of neighbours within
the angle of a sample of at most ``sample`` stars (all of them when the
catalogue is smaller, so that the estimate is then the exact pair count), so an
estimate costs a fraction of a second even for the whole of Hipparcos-2.

Bytes per item, measured on Hipparcos-2 (diagonal FOV 28.96°) with
``resource.getrusage`` (peak RSS above the loaded catalogue) and the arrays'
``nbytes``:

============  ====================  =====================================================
database      built (held)          peak while building
============  ====================  =====================================================
Pyramid       24 B a pair           165 B (Hp <= 7.0, 6.7e6 pairs) - 209 B (Hp <= 6.5, 2.2e6)
triangles     97.9 B a triangle     227 B (Hp <= 6.0, 4.6e7 triangles) - 237 B (Hp <= 5.5, 9.3e6)
============  ====================  =====================================================

A pair holds its two rows (int32), its angle and the k-vector's K entry (float64/int64; the
k-vector's values are the angles and its order the identity, not stored); a triangle holds its three angles, three
star rows and the n-dimensional k-vector's three entries (``TriangleDatabase.nbytes_total``; 133.9 B before the
entries' values became float32, with the peak while building measured then).
"""

from __future__ import annotations

import numpy as np

PAIR_BYTES = 24
"""Bytes a Pyramid pair holds once built (rows, angle, k-vector count)."""
PAIR_BUILD_BYTES = 210
"""Peak bytes a pair needs while the Pyramid database is built (k-d tree query, angles, sort)."""
TRIANGLE_BYTES = 99
"""Bytes a triangle holds once built, with its n-dimensional k-vector's entries and fence (measured 97.9;
memory-mapped from the cache, of which a process holds the pages its searches read)."""
TRIANGLE_BUILD_BYTES = 240
"""Peak bytes a triangle needs while the triangle database is built."""
DEFAULT_SAMPLE = 5000
"""Stars whose neighbours are counted (all stars of a smaller catalogue: the count is then exact)."""
SWEEP_MAX_CHECKS = 5e7
"""Counts of an angle of 45° or more (the sky grid's limit) whose declination sweep would test more (sampled
star, star) pairs than this (~0.1 s) come from the catalogue's k-d tree (the same counts, and then faster);
smaller ones by the sweep, without importing scipy.spatial (0.2-0.5 s in a process that needs it for nothing
else: a cold set-up of a camera's databases, whose neighbour search is :mod:`startrack.identify.chord_pairs`)."""


def neighbour_counts(catalog, max_angle_rad: float, sample: int = DEFAULT_SAMPLE) -> tuple[np.ndarray, float]:
    """(d, weight): neighbours within ``max_angle_rad`` of sampled stars, and stars each sample stands for.

    The sample is fixed (seeded), so that estimates are reproducible.
    """
    n = len(catalog)
    if n < 2:
        return np.zeros(0), 0.0
    rows = np.arange(n)
    if n > sample:
        rows = np.sort(np.random.default_rng(0).choice(n, size=int(sample), replace=False))
    chord = 2.0 * np.sin(float(max_angle_rad) / 2.0) * (1.0 + 1e-9)
    by_grid = 2.0 * np.arcsin(min(chord / 2.0, 1.0)) < np.pi / 4  # (_count_within's test)
    if not by_grid and rows.size * n * min(chord, 2.0) / 2.0 > SWEEP_MAX_CHECKS:  # ~ the pairs in the z bands
        d = catalog.tree.query_ball_point(catalog.vectors_icrs[rows], chord, return_length=True) - 1
    else:
        d = _count_within(np.asarray(catalog.vectors_icrs, float), rows, chord) - 1
    return np.asarray(d, float), n / rows.size


def _count_within(v, rows, chord: float, block: int = 256) -> np.ndarray:
    """Stars of ``v`` (N, 3) within chord distance ``chord`` of each ``v[rows]`` (themselves included).

    What a k-d tree's ``query_ball_point(..., return_length=True)`` gives (scipy.spatial costs ~0.25 s to
    import in every process that sizes a database, a cached one included): for an angle under 45° the
    stars of the sky grid's cells within the angle of each sampled star (compiled:
    :func:`~startrack.identify.sky_grid_kernels._grid_counts`; a camera's catalogue of 30,000 stars in
    a few ms, where the sweep took 50 ms), else a sweep in declination, the sampled stars in blocks of
    similar declination, each block against the band of stars whose declination can be within the
    angle. Both count ``a·b >= 1 - chord²/2``.
    """
    angle = 2.0 * np.arcsin(min(chord / 2.0, 1.0))
    cos_lim = 1.0 - 0.5 * chord * chord  # |a - b| <= chord  <=>  a·b >= 1 - chord²/2 for unit vectors
    if angle < np.pi / 4:
        return _count_in_grid(v, np.asarray(rows), angle, cos_lim)
    order = np.argsort(v[:, 2], kind="stable")
    z_sorted = v[order, 2]
    v_sorted = v[order]
    samp = np.asarray(rows)[np.argsort(v[rows, 2], kind="stable")]
    counts = np.zeros(v.shape[0], np.int64)
    for i in range(0, samp.size, block):
        part = samp[i : i + block]
        dec = np.arcsin(np.clip(v[part, 2], -1.0, 1.0))
        z_lo = np.sin(max(dec.min() - angle, -np.pi / 2))
        z_hi = np.sin(min(dec.max() + angle, np.pi / 2))
        lo, hi = np.searchsorted(z_sorted, [z_lo - 1e-12, z_hi + 1e-12])
        counts[part] = np.count_nonzero(v_sorted[lo:hi] @ v[part].T >= cos_lim, axis=0)
    return counts[np.asarray(rows)]


def _count_in_grid(v, rows, angle: float, cos_lim: float) -> np.ndarray:
    """:func:`_count_within` by the sky grid (``angle`` < π/4, rad; ``cos_lim`` its cosine's test)."""
    from startrack.identify.sky_grid import build_sky_grid
    from startrack.identify.sky_grid_kernels import _grid_counts

    v = np.ascontiguousarray(v, dtype=np.float64)
    # bands as high as the angle, cells no smaller than one star's share of the sky (as chord_pairs cuts them)
    grid = build_sky_grid(v, band_height_rad=max(angle, np.sqrt(4.0 * np.pi / max(v.shape[0], 1))))
    rho = angle * (1.0 + 1e-9) + 1e-12  # every star within the angle, rounding aside
    out = np.empty(rows.size, np.int64)
    _grid_counts(
        np.ascontiguousarray(v[rows]),
        grid.vectors,
        grid.cell_start,
        grid.band_first,
        grid.band_cells,
        grid.band_height_rad,
        rho,
        float(cos_lim),
        out,
    )
    return out


def estimate_pairs(catalog, max_angle_rad: float, sample: int = DEFAULT_SAMPLE) -> float:
    """Number of star pairs closer than ``max_angle_rad`` (exact when the catalogue has <= ``sample`` stars)."""
    d, w = neighbour_counts(catalog, max_angle_rad, sample)
    return float(w * d.sum() / 2.0)


def estimate_triangles(catalog, max_angle_rad: float, sample: int = DEFAULT_SAMPLE) -> float:
    """Number of star triangles with all sides <= ``max_angle_rad``.

    The formula of :func:`startrack.identify.triangles.estimate_triangles` (a star with
    ``d`` neighbours starts ``d(d-1)/2`` side pairs, ~59 % of which close within the FOV;
    each triangle counted at its three vertices) over a sample of the stars.
    """
    d, w = neighbour_counts(catalog, max_angle_rad, sample)
    return float(0.59 * w * np.sum(d * (d - 1) / 2.0) / 3.0)


__all__ = [
    "PAIR_BYTES",
    "PAIR_BUILD_BYTES",
    "TRIANGLE_BYTES",
    "TRIANGLE_BUILD_BYTES",
    "DEFAULT_SAMPLE",
    "neighbour_counts",
    "estimate_pairs",
    "estimate_triangles",
]
