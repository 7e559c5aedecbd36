"""Ambiguity audit: withdraw identifications that a fainter catalogue star explains better."""

from __future__ import annotations

import numpy as np

from startrack.attitude import angular_residuals_arcsec, solve_wahba_svd
from startrack.camera import Camera
from startrack.catalog import Catalog
from startrack.geometry import ARCSEC_PER_RAD
from startrack.identify.result import Identification


def nearest_stars(w, vectors_icrs, k: int = 3, margin_rad: float | None = None):
    """``(chord distances (N, k), rows (N, k))`` of the ``k`` catalogue vectors nearest each of ``w`` (N, 3).

    What ``cKDTree(vectors_icrs).query(w, k)`` returns, without a tree (scipy.spatial costs ~0.25 s to
    import and the deep catalogue's tree more to build, in every process): the stars of a cone around
    ``w`` are scanned, the cone ``margin_rad`` wider than ``w`` spreads (default: three times the
    radius that holds ``k`` stars on average); a direction whose k-th neighbour lies beyond that
    margin is scanned against every star, so the answer is exact either way.
    """
    w = np.asarray(w, float).reshape(-1, 3)
    v = np.asarray(vectors_icrs, float)
    n, k = w.shape[0], min(k, v.shape[0])
    if n == 0 or k == 0:
        return np.zeros((n, k)), np.zeros((n, k), np.int64)
    if margin_rad is None:
        margin_rad = min(3.0 * np.sqrt(4.0 * k / v.shape[0]), np.pi)  # k stars per π r² of 4π sr
    axis = w.sum(axis=0)
    axis = axis / np.linalg.norm(axis) if np.linalg.norm(axis) > 0 else w[0]
    spread = float(np.arccos(np.clip((w @ axis).min(), -1.0, 1.0)))
    rows = np.flatnonzero(v @ axis >= np.cos(min(spread + margin_rad, np.pi)))
    d, j = _scan(w, v, rows, k)
    far = d[:, -1] > 2 * np.sin(margin_rad / 2) if rows.size >= k else np.ones(n, bool)
    if np.any(far):  # a star outside the cone could be nearer than the k-th found
        d[far], j[far] = _scan(w[far], v, np.arange(v.shape[0]), k)
    return d, j


def _scan(w, v, rows, k):
    """The ``k`` nearest of ``v[rows]`` to each ``w``, nearest first (chord distances, rows of ``v``)."""
    if rows.size < k:
        return np.full((w.shape[0], k), np.inf), np.zeros((w.shape[0], k), np.int64)
    dots = w @ v[rows].T
    part = np.empty((w.shape[0], k), np.int64)
    at = np.arange(w.shape[0])
    for t in range(k):  # k (3) argmax passes: cheaper than a partition of every row
        part[:, t] = np.argmax(dots, axis=1)
        dots[at, part[:, t]] = -np.inf
    cand = rows[part]
    d = np.linalg.norm(w[:, None, :] - v[cand], axis=2)
    order = np.argsort(d, axis=1, kind="stable")
    return np.take_along_axis(d, order, axis=1), np.take_along_axis(cand, order, axis=1)


def audit_identifications(
    x_px,
    y_px,
    ident: Identification,
    camera: Camera,
    deep: Catalog,
    catalog: Catalog,
    flux=None,
    photometric_margin_mag: float = 1.0,
) -> int:
    """Withdraw identifications that a fainter catalogue star explains better (in place).

    ``camera`` is the camera the attitude refers to (``ident.camera_for(nominal)``);
    ``catalog`` holds the assigned stars, ``deep`` the fainter competitors.

    With the final attitude (and fitted camera), a centroid keeps its HIP number
    only if no other star of the deeper catalogue ``deep`` is predicted closer to
    it than the assigned star plus twice the residual scatter (or σ): a neighbour
    that close (a faint companion a few pixels from a bright star, or a close
    double such as ν Dra at 62″) may be what was detected, and an identification
    must never be wrong. When
    ``flux`` is given, the photometry can save the assignment: the centroid's
    magnitude (its flux on the zero point of the identified stars) must then be
    closer to the neighbour's than to the assigned star's plus
    ``photometric_margin_mag`` for the identification to be withdrawn. The attitude
    is refitted to the stars that remain. Returns how many were withdrawn.
    """
    sel = np.flatnonzero(ident.hip >= 0)
    if sel.size == 0:
        return 0
    cam = camera
    q = np.column_stack([np.asarray(x_px, float)[sel], np.asarray(y_px, float)[sel]])
    v_obs = cam.unproject(q)
    R = np.asarray(ident.R_cam_icrs)
    w = v_obs @ R  # observed directions in ICRS
    hip = ident.hip[sel]
    rows = catalog.rows_of(hip)  # one look-up for the vectors and the magnitudes
    # the residual of each assigned star (rad, chord), and a neighbour within the measurement scatter competes
    d_assigned = np.linalg.norm(w - catalog.vectors_icrs[rows], axis=1)
    d, j = nearest_stars(w, deep.vectors_icrs, k=3)
    sigma_rad = float(ident.info.get("sigma_arcsec", 0.0)) / ARCSEC_PER_RAD
    margin = 2.0 * max(float(np.sqrt(np.mean(d_assigned**2))), sigma_rad)
    m_assigned = catalog.mag[rows]
    closer = (deep.hip[j] != hip[:, None]) & (d < (d_assigned + margin)[:, None])
    if flux is not None:
        f = np.asarray(flux, float)[sel]
        good = f > 0
        if np.count_nonzero(good) >= 3 and np.ptp(f[good]) > 0:
            m_inst = np.where(good, -2.5 * np.log10(np.where(good, f, 1.0)), np.nan)
            m_obs = m_inst + np.nanmedian(m_assigned[good] - m_inst[good])
            photometry_keeps = np.isfinite(m_obs)[:, None] & (
                (np.abs(m_obs - m_assigned) + photometric_margin_mag)[:, None] < np.abs(m_obs[:, None] - deep.mag[j])
            )
            closer &= ~photometry_keeps
    other_closer = np.any(closer, axis=1)
    if not np.any(other_closer):
        return 0
    ident.hip[sel[other_closer]] = -1
    kept = ~other_closer
    ident.info["audit_withdrawn"] = int(other_closer.sum())
    if np.count_nonzero(kept) >= 3:
        r = catalog.vectors_icrs[rows[kept]]
        vk = v_obs[kept]  # the same pixels unprojected with the same camera
        ident.R_cam_icrs = solve_wahba_svd(vk, r)
        res = angular_residuals_arcsec(ident.R_cam_icrs, vk, r)
        ident.residual_rms_arcsec = float(np.sqrt(np.mean(res**2)))
    return int(other_closer.sum())


__all__ = ["audit_identifications", "nearest_stars"]
