"""Ambiguity audit: withdraw identifications that a fainter catalogue star explains better."""

from __future__ import annotations

import numpy as np

from startrack.attitude import angular_residuals_arcsec, solve_wahba_svd
from startrack.camera import Camera
from startrack.catalog import Catalog
from startrack.geometry import ARCSEC_PER_RAD
from startrack.identify.result import Identification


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
    d, j = deep.tree.query(w, k=3)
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


__all__ = ["audit_identifications"]
