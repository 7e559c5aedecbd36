"""Compiled (numba) kernels of :mod:`startrack.identify.sky_grid`: the cells of a spherical cap, the k nearest
stars of directions (the audit's neighbours), every pair of stars within a chord (the database builds') and
the stars within a chord of sampled stars (the builds' size estimates).

A grid's cells of one band are consecutive in its arrays, so the cells of a cap are at most two ranges of
positions a band (two where the cap crosses RA 0): :func:`_cap_runs`.
"""

from __future__ import annotations

import numpy as np

from startrack.compiled import njit
from startrack.identify.audit_kernels import _place_by_distance
from startrack.identify.chord_pairs import _keep_pair

#: rad added to a cap's declination range and RA half-width: a star on a cell's edge, put in the cell beside
#: by rounding, is still read
_SLACK = 1e-9


@njit(cache=True, nogil=True)
def _cap_runs(x, y, z, rho, h, band_first, band_cells, cell_start, runs):
    """Ranges ``runs[:n]`` (start, stop) of grid positions holding every star within ``rho`` (rad, < π/2) of
    the direction ``(x, y, z)`` (any length > 0); returns ``n``. ``runs``: room for two a band.

    The bands of the declination range ``δ ± ρ`` and, in each, the cells of the cap's RA half-width
    ``asin(sin ρ / cos δ)`` (every RA when the cap holds a pole)."""
    two_pi = 2.0 * np.pi
    half_pi = 0.5 * np.pi
    norm = np.sqrt(x * x + y * y + z * z)
    dec = np.arcsin(min(max(z / norm, -1.0), 1.0))
    ra = np.arctan2(y, x)
    if ra < 0.0:
        ra += two_pi
    lo, hi = dec - rho - _SLACK, dec + rho + _SLACK
    full = lo <= -half_pi or hi >= half_pi or np.cos(dec) <= np.sin(rho)
    da = np.pi if full else np.arcsin(min(np.sin(rho) / np.cos(dec), 1.0)) + _SLACK
    n_bands = band_first.shape[0]
    b0 = max(0, int(np.floor((lo + half_pi) / h)))
    b1 = min(n_bands - 1, int(np.floor((hi + half_pi) / h)))
    n = 0
    for b in range(b0, b1 + 1):
        nc = band_cells[b]
        g = band_first[b]
        if full or 2.0 * da >= two_pi:
            runs[n, 0], runs[n, 1] = cell_start[g], cell_start[g + nc]
            n += 1
            continue
        width = two_pi / nc
        c0 = int(np.floor((ra - da) / width))
        c1 = int(np.floor((ra + da) / width))
        if c1 - c0 + 1 >= nc:
            runs[n, 0], runs[n, 1] = cell_start[g], cell_start[g + nc]
            n += 1
            continue
        c0 %= nc
        c1 %= nc
        if c0 <= c1:
            runs[n, 0], runs[n, 1] = cell_start[g + c0], cell_start[g + c1 + 1]
            n += 1
        else:  # across RA 0: the band's last cells, then its first
            runs[n, 0], runs[n, 1] = cell_start[g + c0], cell_start[g + nc]
            runs[n + 1, 0], runs[n + 1, 1] = cell_start[g], cell_start[g + c1 + 1]
            n += 2
    return n


@njit(cache=True, nogil=True)
def _nearest_in_grid(w, v, rows, cell_start, band_first, band_cells, h, rho, d_out, j_out, found):
    """The ``k`` nearest stars of each direction among the cells of a :class:`~startrack.identify.sky_grid.SkyGrid`
    within ``rho`` of it.

    Parameters
    ----------
    w : (N, 3) float
        Directions (ICRS; unit up to rounding).
    v, rows, cell_start, band_first, band_cells, h
        The grid (:class:`~startrack.identify.sky_grid.SkyGrid`'s arrays and band height, rad).
    rho : float
        Radius (rad) of the cap read around each direction, < π/2.
    d_out, j_out : (N, k) float, int64, out
        As :func:`startrack.identify.audit_kernels._nearest_in_cone` gives them (chord distances nearest
        first; rows of the grid's source, equal dot products the lower row first), where ``found``.
    found : (N,) bool, out
        True where the ``k`` nearest all lie within ``rho``: every star of the cap was read
        (:func:`_cap_runs`), so no star outside can be nearer. False elsewhere (outputs undefined).
    """
    n = w.shape[0]
    k = d_out.shape[1]
    cos_rho = np.cos(rho)
    runs = np.empty((2 * band_first.shape[0], 2), np.int64)
    top = np.empty(k)
    rid = np.empty(k, np.int64)
    pos = np.empty(k, np.int64)
    for a in range(n):
        wx, wy, wz = w[a, 0], w[a, 1], w[a, 2]
        norm = np.sqrt(wx * wx + wy * wy + wz * wz)
        found[a] = False
        if not norm > 0:
            continue
        for t in range(k):
            top[t] = -np.inf
            rid[t] = -1
        got = 0
        for u in range(_cap_runs(wx, wy, wz, rho, h, band_first, band_cells, cell_start, runs)):
            for r in range(runs[u, 0], runs[u, 1]):
                cdot = wx * v[r, 0] + wy * v[r, 1] + wz * v[r, 2]
                row = rows[r]
                got += 1
                # ranked by dot product, equal ones by the lower row (the scan's order)
                if not (cdot > top[k - 1] or (cdot == top[k - 1] and row < rid[k - 1])):
                    continue
                t = k - 1
                while t > 0 and (cdot > top[t - 1] or (cdot == top[t - 1] and row < rid[t - 1])):
                    top[t] = top[t - 1]
                    rid[t] = rid[t - 1]
                    pos[t] = pos[t - 1]
                    t -= 1
                top[t] = cdot
                rid[t] = row
                pos[t] = r
        # inside the cap (a margin for the dot product's rounding): no star outside it can rank before
        if not (got >= k and top[k - 1] >= norm * cos_rho + 1e-12):
            continue
        found[a] = True
        for t in range(k):  # chord distances as _nearest_in_cone computes them, then its stable insertion sort
            _place_by_distance(w, a, v, pos[t], rid[t], t, d_out, j_out)


@njit(cache=True, nogil=True)
def _grid_counts(w, v, cell_start, band_first, band_cells, h, rho, cos_lim, out):
    """``out[a]``: the grid's stars ``v`` (in cell order) whose dot product with the unit direction ``w[a]`` is
    at least ``cos_lim``; ``rho`` (rad, < π/2) at least the angle of ``cos_lim`` (the cap read around it)."""
    runs = np.empty((2 * band_first.shape[0], 2), np.int64)
    for a in range(w.shape[0]):
        x, y, z = w[a, 0], w[a, 1], w[a, 2]
        c = 0
        for u in range(_cap_runs(x, y, z, rho, h, band_first, band_cells, cell_start, runs)):
            for r in range(runs[u, 0], runs[u, 1]):
                if x * v[r, 0] + y * v[r, 1] + z * v[r, 2] >= cos_lim:
                    c += 1
        out[a] = c


@njit(cache=True, nogil=True)
def _grid_pairs(v, rows, cell_start, band_first, band_cells, h, rho, chord2, p0, p1, out):
    """Pairs ``(i, j)``, ``i < j``, of the grid's stars (rows of its source), ``i`` one of the stars at grid
    positions ``[p0, p1)``, whose squared chord, summed ``(dx² + dy²) + dz²`` as
    :func:`startrack.identify.chord_pairs._sweep` sums it, is at most ``chord2``; ``rho`` (rad, < π/2) at
    least the angle of that chord. Written to ``out`` (P, 2) int64 while it has room; returns how many
    there are."""
    runs = np.empty((2 * band_first.shape[0], 2), np.int64)
    count = 0
    for p in range(p0, p1):
        i = rows[p]
        x, y, z = v[p, 0], v[p, 1], v[p, 2]
        for u in range(_cap_runs(x, y, z, rho, h, band_first, band_cells, cell_start, runs)):
            for r in range(runs[u, 0], runs[u, 1]):
                j = rows[r]
                if j <= i:
                    continue
                count = _keep_pair(v[r, 0] - x, v[r, 1] - y, v[r, 2] - z, chord2, i, j, out, count)
    return count
