"""Every pair of unit vectors within a chord distance: the database builds' neighbour search (issue 13).

:func:`chord_pairs` gives what ``scipy.spatial.cKDTree(v).query_pairs(chord)`` gives, from the cells of a
sky grid around each star (:mod:`startrack.identify.sky_grid`), or for a small search by a sweep in ``z``
(both compiled), for catalogues of the size a camera's databases hold: importing scipy.spatial costs
0.2-0.55 s in a process that builds a database and needs it for nothing else (a cold set-up of the
esa_tetra3 camera spent more on that import than on its Pyramid pairs). A pair is kept when its squared
chord, summed as the k-d tree sums it (``(dx² + dy²) + dz²``), is at most ``chord²``: the k-d tree's own
test of a pair of points. (A k-d tree also takes whole cells whose bound is within the radius without
that test; the two can differ only for a pair whose squared chord is within rounding of ``chord²``, and
the builds re-check every pair by its angle.) Larger searches, whose sweep would cost more than the
import, go to the k-d tree. The grid's stars are shared by the threads of a build
(:func:`startrack.ahead.even_cuts`), each finding the pairs of its part.
"""

from __future__ import annotations

from functools import partial

import numpy as np

from startrack.ahead import even_cuts, in_parallel
from startrack.compiled import njit

SWEEP_MAX_CHECKS = 2e8
"""A sweep that would test more pairs than this (~0.8 s here, about what the k-d tree and its import take)
goes to the k-d tree."""
GRID_MIN_CHECKS = 2e6
"""A sweep that would test more pairs than this, for a chord of angle θ below π/4, reads the cells of a sky
grid (:mod:`startrack.identify.sky_grid`) around each star instead of its z band: ~9 θ² of sky instead of
~4π θ, 2-3 times faster for a camera's pairs (the same pairs); a smaller search (a close doubles' chord)
costs less than the grid's making."""


@njit(cache=True, nogil=True)
def _sweep(vz, order, chord2, out):
    """Pairs ``(min, max)`` of the rows ``order`` of the stars whose squared chord is at most ``chord2``:
    ``vz`` (N, 3) holds the stars in that order (ascending ``z``, read in sequence), ``order`` their rows.
    Written to ``out`` (P, 2) int64 while it has room; returns how many there are."""
    n = order.shape[0]
    k = 0
    for a in range(n):
        xi, yi, zi = vz[a, 0], vz[a, 1], vz[a, 2]
        for b in range(a + 1, n):
            dz = vz[b, 2] - zi
            if dz * dz > chord2:  # sorted by z: every later star is farther in z alone
                break
            i, j = order[a], order[b]
            k = _keep_pair(vz[b, 0] - xi, vz[b, 1] - yi, dz, chord2, min(i, j), max(i, j), out, k)
    return k


@njit(cache=True, nogil=True, inline="always")
def _keep_pair(dx, dy, dz, chord2, i, j, out, count):
    """Count the pair ``(i, j)`` (and write it to ``out`` while it has room) when its squared chord, summed
    ``(dx² + dy²) + dz²`` as the k-d tree sums it, is at most ``chord2``; returns the count."""
    s = dx * dx
    s += dy * dy
    s += dz * dz
    if s <= chord2:
        if count < out.shape[0]:
            out[count, 0] = i
            out[count, 1] = j
        count += 1
    return count


def chord_pairs(vectors, chord: float) -> np.ndarray:
    """Pairs ``(i, j)``, ``i < j``, of the rows of unit vectors ``vectors`` (N, 3) at most ``chord`` apart
    (Euclidean): (P, 2) int64, in no particular order."""
    v = np.ascontiguousarray(vectors, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vectors must be (N, 3), got {v.shape}")
    chord = float(chord)
    if not chord >= 0.0:
        raise ValueError(f"chord must be >= 0, got {chord!r}")
    n = v.shape[0]
    # the sweep tests each star against the stars of its z band: ~n² chord / 2 pairs on a uniform sky
    if n * n * min(chord, 2.0) / 2.0 > SWEEP_MAX_CHECKS:
        from scipy.spatial import cKDTree

        return cKDTree(v).query_pairs(chord, output_type="ndarray").astype(np.int64).reshape(-1, 2)
    chord2 = chord * chord
    theta = 2.0 * np.arcsin(min(chord / 2.0, 1.0))  # the chord's angle
    if n * n * min(chord, 2.0) / 2.0 > GRID_MIN_CHECKS and theta < np.pi / 4:
        from startrack.identify.sky_grid import build_sky_grid
        from startrack.identify.sky_grid_kernels import _grid_pairs

        # cells no smaller than one star's share of the sky: a tiny chord (the close doubles') reads a few
        grid = build_sky_grid(v, band_height_rad=max(theta, np.sqrt(4.0 * np.pi / n)))
        rho = theta * (1.0 + 1e-9) + 1e-12  # every pair within the chord, rounding aside
        arrays = (grid.vectors, grid.rows, grid.cell_start, grid.band_first, grid.band_cells, grid.band_height_rad)
        return _filled_in_parts(lambda p0, p1, out: _grid_pairs(*arrays, rho, chord2, p0, p1, out), n, chord2)
    order = np.argsort(v[:, 2], kind="stable")
    vz = np.ascontiguousarray(v[order])
    return _filled(lambda out: _sweep(vz, order, chord2, out), n, chord2)


@njit(cache=True, nogil=True)
def pair_angle_terms(v, rows, num, den):  # pragma: no cover - compiled
    """The arguments of :func:`startrack.geometry.angle_between_rad` for the pairs ``rows`` (P, 2) of unit
    vectors ``v`` (N, 3): ``num`` = ``|a × b|`` and ``den`` = ``a · b`` (P,), the products, sums and square
    root in numpy's order (``np.cross``, then ``np.linalg.norm`` and ``np.sum`` over the last axis), so that
    ``np.arctan2(num, den)`` is that function's value, bit for bit, without its (P, 3) temporaries."""
    for p in range(rows.shape[0]):
        i = rows[p, 0]
        j = rows[p, 1]
        a0, a1, a2 = v[i, 0], v[i, 1], v[i, 2]
        b0, b1, b2 = v[j, 0], v[j, 1], v[j, 2]
        c0 = a1 * b2 - a2 * b1
        c1 = a2 * b0 - a0 * b2
        c2 = a0 * b1 - a1 * b0
        s = 0.0
        s += c0 * c0
        s += c1 * c1
        s += c2 * c2
        num[p] = np.sqrt(s)
        d = 0.0
        d += a0 * b0
        d += a1 * b1
        d += a2 * b2
        den[p] = d


def _filled(search, n: int, chord2: float) -> np.ndarray:
    """The pairs ``search(out)`` writes (it returns how many there are), ``out`` sized for a uniform sky and
    sized again for all when the sky is clustered."""
    # a spherical cap of chord c is c²/4 of the sky: ~n² c² / 8 pairs on a uniform one (room for more)
    out = np.empty((int(1.5 * n * n * min(chord2, 4.0) / 8.0) + 1024, 2), np.int64)
    count = search(out)
    if count > out.shape[0]:  # a clustered sky: once more, with room for all
        out = np.empty((count, 2), np.int64)
        search(out)
    return out[:count]


#: stars a thread's part of a grid search holds at least (a thread's start costs ~0.1 ms)
PARALLEL_MIN_STARS = 4096


def _filled_in_parts(search, n: int, chord2: float) -> np.ndarray:
    """:func:`_filled` of a search over ``n`` positions cut in parts, one a thread
    (:func:`startrack.ahead.even_cuts`): ``search(p0, p1, out)`` writes the pairs of positions ``[p0, p1)``
    and returns how many there are. The parts write to their own stretches of one buffer, sized as
    :func:`_filled` sizes it (again for a part whose pairs did not fit), then put one after the other."""
    cuts = even_cuts(n, PARALLEL_MIN_STARS)
    parts = len(cuts) - 1
    room = int(1.5 * n * n * min(chord2, 4.0) / 8.0 / parts) + 1024
    out = np.empty((parts * room, 2), np.int64)

    def part(k: int) -> tuple[int, np.ndarray | None]:
        count = search(cuts[k], cuts[k + 1], out[k * room : (k + 1) * room])
        if count <= room:
            return count, None
        extra = np.empty((count, 2), np.int64)  # a clustered sky: this part once more, into a buffer of its own
        search(cuts[k], cuts[k + 1], extra)
        return count, extra

    done = in_parallel([partial(part, k) for k in range(parts)])
    total = sum(c for c, _ in done)
    if all(extra is None for _, extra in done):
        w = done[0][0]
        for k in range(1, parts):  # each part's pairs moved down after those before it (never past its own start)
            c = done[k][0]
            out[w : w + c] = out[k * room : k * room + c]
            w += c
        return out[:total]
    return np.concatenate([out[k * room : k * room + c] if e is None else e for k, (c, e) in enumerate(done)])


__all__ = ["GRID_MIN_CHECKS", "SWEEP_MAX_CHECKS", "chord_pairs", "pair_angle_terms"]
