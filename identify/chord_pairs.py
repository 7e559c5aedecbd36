"""Every pair of unit vectors within a chord distance: the database builds' neighbour search (issue 13).

:func:`chord_pairs` gives what ``scipy.spatial.cKDTree(v).query_pairs(chord)`` gives, by a sweep in
``z`` (compiled) for catalogues of the size a camera's databases hold: importing scipy.spatial costs
0.2-0.55 s in a process that builds a database and needs it for nothing else (a cold set-up of the
esa_tetra3 camera spent more on that import than on its Pyramid pairs). A pair is kept when its squared
chord, summed as the k-d tree sums it (``(dx² + dy²) + dz²``), is at most ``chord²``: the k-d tree's own
test of a pair of points. (A k-d tree also takes whole cells whose bound is within the radius without
that test; the two can differ only for a pair whose squared chord is within rounding of ``chord²``, and
the builds re-check every pair by its angle.) Larger searches, whose sweep would cost more than the
import, go to the k-d tree.
"""

from __future__ import annotations

import numpy as np

from startrack.compiled import njit

SWEEP_MAX_CHECKS = 2e8
"""A sweep that would test more pairs than this (~0.8 s here, about what the k-d tree and its import take)
goes to the k-d tree."""


@njit(cache=True, nogil=True)
def _sweep(vz, order, chord2, out):
    """Pairs ``(min, max)`` of the rows ``order`` of the stars whose squared chord is at most ``chord2``:
    ``vz`` (N, 3) holds the stars in that order (ascending ``z``, read in sequence), ``order`` their rows.
    Written to ``out`` (P, 2) int64 while it has room; returns how many there are."""
    n = order.shape[0]
    cap = out.shape[0]
    k = 0
    for a in range(n):
        xi, yi, zi = vz[a, 0], vz[a, 1], vz[a, 2]
        for b in range(a + 1, n):
            dz = vz[b, 2] - zi
            if dz * dz > chord2:  # sorted by z: every later star is farther in z alone
                break
            dx = vz[b, 0] - xi
            dy = vz[b, 1] - yi
            s = dx * dx
            s += dy * dy
            s += dz * dz
            if s <= chord2:
                if k < cap:
                    i, j = order[a], order[b]
                    out[k, 0] = min(i, j)
                    out[k, 1] = max(i, j)
                k += 1
    return k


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
    order = np.argsort(v[:, 2], kind="stable")
    vz = np.ascontiguousarray(v[order])
    chord2 = chord * chord
    # a spherical cap of chord c is c²/4 of the sky: ~n² c² / 8 pairs on a uniform one (room for more)
    out = np.empty((int(1.5 * n * n * min(chord2, 4.0) / 8.0) + 1024, 2), np.int64)
    count = _sweep(vz, order, chord2, out)
    if count > out.shape[0]:  # a clustered sky: once more, with room for all
        out = np.empty((count, 2), np.int64)
        _sweep(vz, order, chord2, out)
    return out[:count]


__all__ = ["SWEEP_MAX_CHECKS", "chord_pairs"]
