"""Size estimates of the identification databases, made before they are built (for memory planning).

Counts come from a k-d tree of the catalogue: the number of neighbours within
the angle of a sample of at most ``sample`` stars (all of them when the
catalogue is smaller, so that the estimate is then the exact pair count), so an
estimate costs a fraction of a second even for the whole of Hipparcos-2.

Bytes per item, measured on Hipparcos-2 (diagonal FOV 28.96°) with
``resource.getrusage`` (peak RSS above the loaded catalogue) and the arrays'
``nbytes``:

============  ====================  =====================================================
database      built (held)          peak while building
============  ====================  =====================================================
Pyramid       40 B a pair           165 B (Hp <= 7.0, 6.7e6 pairs) - 209 B (Hp <= 6.5, 2.2e6)
triangles     61.5 B a triangle     227 B (Hp <= 6.0, 4.6e7 triangles) - 237 B (Hp <= 5.5, 9.3e6)
============  ====================  =====================================================

A pair holds its two rows (int32), its angle and the k-vector's sorted value,
order and K entry (float64/int64); a triangle holds its three angles, three
star rows and the n-dimensional k-vector (``TriangleDatabase.nbytes_total``).
"""

from __future__ import annotations

import numpy as np

PAIR_BYTES = 40
"""Bytes a Pyramid pair holds once built (rows, angle, k-vector)."""
PAIR_BUILD_BYTES = 210
"""Peak bytes a pair needs while the Pyramid database is built (k-d tree query, angles, sort)."""
TRIANGLE_BYTES = 62
"""Bytes a triangle holds once built, with its n-dimensional k-vector (measured 61.5)."""
TRIANGLE_BUILD_BYTES = 240
"""Peak bytes a triangle needs while the triangle database is built."""
DEFAULT_SAMPLE = 5000
"""Stars whose neighbours are counted (all stars of a smaller catalogue: the count is then exact)."""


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
    d = catalog.tree.query_ball_point(catalog.vectors_icrs[rows], chord, return_length=True) - 1
    return np.asarray(d, float), n / rows.size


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
