"""The ambiguity audit's arithmetic for a pinhole camera in one compiled pass (issue 13).

:func:`_audit_pass_pinhole` does what :func:`startrack.identify.audit.audit_identifications` computes before
its decisions, with the kernels it calls one by one: the centroids unprojected
(:func:`startrack.camera_kernels.unproject_pinhole`), turned to ICRS (``v @ R``, the same BLAS product as
numpy's), each direction's three nearest deep stars from the sky grid
(:func:`startrack.identify.sky_grid_kernels._nearest_in_grid`), the deep stars competing for each
identification (:func:`startrack.identify.audit_kernels._competitors`), the assigned stars projected
(``r @ Rᵀ``, :func:`startrack.camera_kernels.project_pinhole`) and the largest leave-one-out residual
(:func:`startrack.identify.audit_kernels._loo_max_px`): the same floats, without the ~80 µs of Python and
array calls between them a call.

Conventions (docs/architecture.md): pixels (x right, y down), ``R`` maps ICRS to camera (``v = R r``).
"""

from __future__ import annotations

import numpy as np

from startrack.camera_kernels import project_pinhole, unproject_pinhole
from startrack.compiled import njit
from startrack.identify.audit_kernels import _competitors, _loo_max_px
from startrack.identify.sky_grid_kernels import _nearest_in_grid

#: outcome codes of :func:`_audit_pass_pinhole`
AUDIT_DONE, AUDIT_NOT_IN_GRID = 0, 1


@njit(cache=True, nogil=True)
def _audit_pass_pinhole(
    q,
    intr,
    R,
    assigned,
    hip,
    deep_hip,
    deep_mag,
    m_assigned,
    flux,
    sigma_rad,
    phot_margin_mag,
    grid_vectors,
    grid_rows,
    cell_start,
    band_first,
    band_cells,
    band_height_rad,
    cap_rad,
    k,
    v_obs,
    pred,
    other_closer,
):
    """The audit's measurements of identified centroids ``q`` (M, 2) through a pinhole ``intr`` = (fx, fy,
    cx, cy) with attitude ``R``.

    ``assigned`` (M, 3), ``hip`` (M,), ``m_assigned`` (M,): the assigned stars' vectors, HIP numbers and
    magnitudes; ``deep_hip``, ``deep_mag``: the deep catalogue's; ``flux`` (M,) or empty; ``sigma_rad``,
    ``phot_margin_mag``: as ``_competitors`` takes them; ``grid_*`` … ``cap_rad``: the deep catalogue's
    :class:`~startrack.identify.sky_grid.SkyGrid` arrays, band height and the cap read around a direction
    (as :func:`startrack.identify.sky_grid.nearest_in_grid` passes them); ``k``: the neighbours ranked.
    Writes the unit camera vectors into ``v_obs`` (M, 3), the assigned stars' pixels into ``pred`` (M, 2)
    and ``_competitors``'s answer into ``other_closer`` (M,). Returns ``(status, loo_max_px)``:
    :data:`AUDIT_NOT_IN_GRID` (nothing else written) when a direction's ``k`` nearest are not all within
    the cap (the caller's scan then answers), else :data:`AUDIT_DONE` and ``_loo_max_px(q, pred)``.
    """
    m = q.shape[0]
    unproject_pinhole(q, intr, v_obs)
    w = v_obs @ R
    d = np.empty((m, k))
    j = np.empty((m, k), np.int64)
    found = np.zeros(m, np.bool_)
    _nearest_in_grid(
        w, grid_vectors, grid_rows, cell_start, band_first, band_cells, band_height_rad, cap_rad, d, j, found
    )
    for i in range(m):
        if not found[i]:
            return AUDIT_NOT_IN_GRID, np.nan
    other_closer[:] = _competitors(
        w, assigned, hip, deep_hip, deep_mag, m_assigned, flux, sigma_rad, phot_margin_mag, d, j
    )
    project_pinhole(assigned @ R.T, intr, pred)
    return AUDIT_DONE, _loo_max_px(q, pred)


__all__ = ["AUDIT_DONE", "AUDIT_NOT_IN_GRID"]
