"""The false-match test of one answer under one camera model (``Solver.acceptance_of`` tries one or two).

See docs/architecture.md, "The false-match test".
"""

from __future__ import annotations

import numpy as np


def acceptance_at(
    x_px, y_px, ident, cam, R, terms: int, n_trials: int, catalog, velocity_kms, threshold: float, field=None
):
    """The false-match test of ``ident``'s matches under one camera model (``cam``, ``R``, ``terms`` fitted).

    ``x_px``, ``y_px``: every centroid of the frame; ``catalog``: the stars matches were drawn from;
    ``velocity_kms``: the observer velocity the attitude was corrected for (or None); ``threshold``:
    the largest false-match probability accepted; ``field``: ``catalog`` cut to the frame's cone
    (:func:`startrack.identify.field.field_catalog`; the same test, faster). Used by ``Solver.acceptance_of``.
    """
    from startrack.identify.acceptance import false_match_test, free_matches
    from startrack.identify.field import stars_in_view_field

    R = np.asarray(R, float)
    sel = np.flatnonzero(ident.hip >= 0)
    q = np.column_stack([x_px, y_px])
    r = catalog.vectors_icrs[catalog.rows_of(ident.hip[sel])]
    if velocity_kms is not None:
        from startrack.aberration import aberrate

        r = aberrate(r, velocity_kms)
    pred = cam.project(r @ R.T)
    resid = np.linalg.norm(pred - q[sel], axis=1)
    rows, _, _ = stars_in_view_field(field if field is not None else catalog, R, cam)
    n_obs = int(np.count_nonzero(cam.in_image(q)))  # a non-finite centroid is in no image
    return false_match_test(
        resid,
        n_observed=max(n_obs, sel.size),
        n_catalog_in_field=rows.size,
        field_area_px2=float(cam.width_px * cam.height_px),
        n_free=free_matches(ident.method, terms),
        n_trials=max(int(n_trials), 1),
        threshold=threshold,
    )
