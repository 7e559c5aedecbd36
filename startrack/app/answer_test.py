"""The false-match test of one answer under one camera model (``Solver.acceptance_of`` tries one or two).

See docs/architecture.md, "The false-match test".
"""

from __future__ import annotations

import numpy as np

from startrack.camera import pixel_columns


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
    from startrack.identify.field import covers, stars_in_view_field

    R = np.asarray(R, float)
    sel = np.flatnonzero(ident.hip >= 0)
    q = pixel_columns(x_px, y_px)
    r = catalog.vectors_icrs[catalog.rows_of(ident.hip[sel])]
    if velocity_kms is not None:
        from startrack.aberration import aberrate

        r = aberrate(r, velocity_kms)
    n_free = free_matches(ident.method, terms)
    if cam.is_pinhole and field is not None and covers(field, R, cam):
        done = _test_compiled(q, sel, r, R, cam, field, n_free, n_trials, threshold)
        if done is not None:
            return done
    pred = cam.project(r @ R.T)
    resid = np.linalg.norm(pred - q[sel], axis=1)
    rows, _, _ = stars_in_view_field(field if field is not None else catalog, R, cam)
    n_obs = int(np.count_nonzero(cam.in_image(q)))  # a non-finite centroid is in no image
    return false_match_test(
        resid,
        n_observed=max(n_obs, sel.size),
        n_catalog_in_field=rows.size,
        field_area_px2=float(cam.width_px * cam.height_px),
        n_free=n_free,
        n_trials=max(int(n_trials), 1),
        threshold=threshold,
    )


def _test_compiled(q, sel, r, R, cam, field, n_free: int, n_trials: int, threshold: float):
    """:func:`acceptance_at`'s test in one compiled pass for a pinhole camera and a field cone that covers the
    view (:func:`startrack.identify.acceptance_kernels._false_match_pinhole`, then
    :func:`startrack.identify.acceptance.acceptance_of_tail`), or None (a residual not finite: the calls one
    by one, which refuse it)."""
    from startrack.identify.acceptance import MIN_RADIUS_PX, acceptance_of_tail, check_test_inputs
    from startrack.identify.acceptance_kernels import TEST_DONE, _false_match_pinhole
    from startrack.identify.field import _view_cone_rad

    area = float(cam.width_px * cam.height_px)
    out = np.empty(6)
    status = _false_match_pinhole(
        np.ascontiguousarray(q, dtype=float),
        np.ascontiguousarray(sel, dtype=np.int64),
        np.ascontiguousarray(r, dtype=float),
        np.ascontiguousarray(R),
        np.array(cam.intrinsics[:4], float),
        field.vectors_icrs,
        float(np.cos(_view_cone_rad(cam))),
        np.array([-0.5, cam.width_px - 0.5, cam.height_px - 0.5]),
        max(int(n_free), 0),
        MIN_RADIUS_PX,
        area,
        out,
    )
    if status != TEST_DONE:
        return None
    m, n_in, n_cat, _, log_single, radius_best = out
    n_observed = max(int(n_in), sel.size)
    check_test_inputs(area, n_observed, int(n_cat), threshold)
    n_trials = max(int(n_trials), 1)
    return acceptance_of_tail(
        int(m), float(log_single), float(radius_best), max(int(n_free), 0), n_observed, int(n_cat), n_trials, threshold
    )
