"""The robust NDSIA's kernel-triangle batches (4, 4, 8, 8, ...) and the screen's declination bands
change only the work done: the answers equal those of the former batches (4, 8, 16, ...) and of
batches of one triangle, and the bands hold every star the screen's test can keep."""

import numpy as np
import pytest

import startrack.identify.robust as robust
from startrack.app.solver import Solver, SolverConfig
from startrack.attitude import random_attitudes
from startrack.camera import Camera
from startrack.identify.robust import _batch_bounds, identify_ndsia_robust
from startrack.render.vectors import observe_vectors

NOM = Camera.from_mm(50.47, 0.018, 1024, 1024)


@pytest.fixture(scope="module")
def solver():
    return Solver(NOM, SolverConfig(mag_limit=5.1, sigma_arcsec=10.0))


def test_batch_bounds_cover_every_triangle_once_in_order():
    for n in (1, 3, 5, 17, 400):
        bounds = _batch_bounds(n, 48)
        assert bounds[0][0] == 0 and bounds[-1][1] == n
        assert all(b[1] == c[0] and b[0] < b[1] for b, c in zip(bounds[:-1], bounds[1:]))
    sizes = [e - s for s, e in _batch_bounds(400, 48)]
    assert sizes[:9] == [4, 4, 8, 8, 16, 16, 32, 32, 48] and set(sizes[9:-1]) == {48} and sum(sizes) == 400
    assert _batch_bounds(0, 48) == [] and _batch_bounds(10, 2) == [(0, 2), (2, 4), (4, 6), (6, 8), (8, 10)]


def _old_bounds(n, batch):
    """The batches before: 4, 8, 16, ... up to ``batch`` triangles."""
    starts, size = [0], 4
    while starts[-1] < n:
        starts.append(min(starts[-1] + size, n))
        size = min(2 * size, batch)
    return list(zip(starts[:-1], starts[1:]))


def _all_at_once(monkeypatch):
    """The batch loop as before: 4, 8, 16, ... triangles."""
    monkeypatch.setattr(robust, "_batch_bounds", _old_bounds)


@pytest.mark.parametrize("batch", [48, 1])
def test_identify_equals_the_all_at_once_loop_on_drifted_frames(solver, monkeypatch, batch):
    """Seeded drifted frames (2 % focal, 10 px axis; some with spikes, some noise only): same results
    (with the default batches and with batches of one triangle)."""
    rng = np.random.default_rng(21)
    act = Camera.pinhole(NOM.focal_length_px * 1.02, 1024, 1024, 521.74, 501.26)
    inputs = [
        observe_vectors(solver.catalog, R, NOM, act, 10.0, rng, n_spikes=int(rng.integers(0, 6))).vectors_cam
        for R in random_attitudes(rng, 10)
    ]
    inputs += [NOM.unproject(rng.uniform(0, 1023, (20, 2))) for _ in range(2)]
    kw = dict(sigma_arcsec=10.0, focal_fraction=0.03, oa_offset_rad=15.0 / NOM.focal_length_px, max_triangles=120)
    new = [identify_ndsia_robust(v, solver.nd_db, **kw, batch=batch, time_budget_ms=None) for v in inputs]
    with monkeypatch.context() as m:
        _all_at_once(m)
        old = [identify_ndsia_robust(v, solver.nd_db, **kw, time_budget_ms=None) for v in inputs]
    assert sum(r.ok for r in new) >= 8 and not new[-1].ok
    for a, b in zip(new, old):
        assert a.status == b.status and np.array_equal(a.hip, b.hip)
        assert (a.R_cam_icrs is None) == (b.R_cam_icrs is None)
        if a.ok:
            np.testing.assert_array_equal(a.R_cam_icrs, b.R_cam_icrs)
        assert a.info == b.info


def test_z_band_holds_every_star_near_the_boresight(solver):
    """The screen reads only a declination band: every catalogue star with c · b >= cos_lim is in it
    (random boresights, poles included, field radii from 0.1° to 120°), and the band is much
    smaller than the catalogue for a 10° field."""
    from startrack.identify.robust_kernels import _z_band
    from startrack.identify.robust_verify import _z_index

    cat = np.ascontiguousarray(solver.catalog.vectors_icrs, dtype=np.float64)
    order, z = _z_index(cat)
    assert np.all(np.diff(z) >= 0) and np.array_equal(cat[order, 2], z) and _z_index(cat)[0] is order
    rng = np.random.default_rng(4)
    b = rng.normal(size=(300, 3))
    b[:3] = [[0, 0, 1], [0, 0, -1], [1, 0, 0]]
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    sizes = []
    for bi in b:
        for radius_deg in (0.1, 10.0, 120.0):
            near = cat @ bi >= np.cos(np.radians(radius_deg))
            near[cat[:, 0] * bi[0] + cat[:, 1] * bi[1] + cat[:, 2] * bi[2] >= np.cos(np.radians(radius_deg))] = True
            lo, hi = _z_band(z, bi[2], np.cos(np.radians(radius_deg)))
            inside = np.zeros(len(cat), bool)
            inside[order[lo:hi]] = True
            assert np.all(inside[near])
            if radius_deg == 10.0:
                sizes.append(hi - lo)
    assert np.median(sizes) < 0.3 * len(cat)


def _drifted_inputs(solver, seed: int, n_frames: int):
    """Seeded drifted frames (2 % focal, 10 px axis; some with spikes) and two fields of random points."""
    rng = np.random.default_rng(seed)
    act = Camera.pinhole(NOM.focal_length_px * 1.02, 1024, 1024, 521.74, 501.26)
    inputs = [
        observe_vectors(solver.catalog, R, NOM, act, 10.0, rng, n_spikes=int(rng.integers(0, 6))).vectors_cam
        for R in random_attitudes(rng, n_frames)
    ]
    return inputs + [NOM.unproject(rng.uniform(0, 1023, (20, 2))) for _ in range(2)]


def test_compiled_batch_equals_the_numpy_steps_batch_by_batch(solver):
    """The one-call batch (batch_kernels._batch_pass, through _batch_passes) against the numpy steps it replaces
    (_PreCheck.hypotheses, _Verifier.screen, _verify_batch), on every batch of seeded drifted frames
    and noise fields: the same number of hypotheses, the same first verified one (index, kernel triangle,
    observations) and the same verification to the bit; and some batches verify, some do not."""
    from startrack.geometry import RAD_PER_ARCSEC
    from startrack.identify.robust import _compiled_batch, _kernel_triangles, _PreCheck, _verify_batch
    from startrack.identify.robust_verify import _tangent, _Verifier
    from startrack.identify.tolerance import propagated_epsilon

    db = solver.nd_db
    ff, oa, sig = 0.03, 15.0 / NOM.focal_length_px, 10.0 * RAD_PER_ARCSEC
    outcomes = set()
    for v in _drifted_inputs(solver, 23, 6):
        v = v / np.linalg.norm(v, axis=1, keepdims=True)
        t_obs = _tangent(v)
        ver = _Verifier(db, db.catalog, t_obs, db.fov_rad, sig, 5, 0.35, ff, oa, 3.0)
        checks = _PreCheck(db, v, 3.0 * sig * np.sqrt(2), ff, 20000)
        run = _compiled_batch(checks, ver)
        kern = _kernel_triangles(v, db, propagated_epsilon(10.0, ff, oa), 16, 300_000, 120)
        for s, e in _batch_bounds(len(kern.rank), 48):
            sel = kern.rank[s:e]
            # one batch a call: the compiled call's only batch is the first (always searched)
            one = np.array([s], np.int64), np.array([e], np.int64)
            last, n_before, n_hyp, h, q, n_upto_q, obs3, obs, rows, R, scale = run.batches(*kern.ranked, *one, 0)
            assert (last, n_before) == (0, 0)
            h_q, h_obs, h_rows = checks.hypotheses(kern.triple_obs[sel], kern.a_sorted[sel], kern.eps[sel])
            counts = ver.screen(h_obs, db.stars[h_rows])
            found = _verify_batch(ver, h_q, h_obs, db.stars[h_rows], counts, 5)
            assert n_hyp == h_q.size
            assert (h >= 0) == (found is not None)
            outcomes.add(h >= 0)
            if found is None:
                continue
            want_h, (w_obs, w_rows, w_R, w_scale) = found
            assert (h, q, n_upto_q) == (want_h, h_q[want_h], np.count_nonzero(h_q <= h_q[want_h]))
            np.testing.assert_array_equal(obs3, h_obs[want_h])
            np.testing.assert_array_equal(obs, w_obs)
            np.testing.assert_array_equal(rows, w_rows)
            np.testing.assert_array_equal(R, w_R)
            assert scale == w_scale
    assert outcomes == {True, False}


def test_identify_with_the_compiled_batch_equals_the_numpy_steps(solver, monkeypatch):
    """Whole identifications with the one-call batch and with the numpy steps (``_compiled_batch`` off): the
    same status, ids, attitude (to the bit) and counts of triangles and hypotheses."""
    inputs = _drifted_inputs(solver, 24, 6)
    kw = dict(sigma_arcsec=10.0, focal_fraction=0.03, oa_offset_rad=15.0 / NOM.focal_length_px, max_triangles=120)
    fast = [identify_ndsia_robust(v, solver.nd_db, **kw, time_budget_ms=None) for v in inputs]
    monkeypatch.setattr(robust, "_compiled_batch", lambda checks, ver: None)
    slow = [identify_ndsia_robust(v, solver.nd_db, **kw, time_budget_ms=None) for v in inputs]
    assert sum(r.ok for r in fast) >= 4 and not fast[-1].ok
    for a, b in zip(fast, slow):
        assert a.status == b.status and np.array_equal(a.hip, b.hip)
        if a.ok:
            np.testing.assert_array_equal(a.R_cam_icrs, b.R_cam_icrs)
        assert a.info == b.info


def test_batches_searched_one_a_call_or_many_give_the_same_identifications(solver, monkeypatch):
    """A compiled call searches batches up to ``CALL_TRIANGLES`` triangles (the first one always): with one
    triangle a call (every call one batch) and with every batch in one call, the same status, ids,
    attitude (to the bit) and counts of triangles and hypotheses as the default."""
    inputs = _drifted_inputs(solver, 25, 5)
    kw = dict(sigma_arcsec=10.0, focal_fraction=0.03, oa_offset_rad=15.0 / NOM.focal_length_px, max_triangles=120)
    runs = {}
    for limit in (robust.CALL_TRIANGLES, 1, 10_000):
        with monkeypatch.context() as m:
            m.setattr(robust, "CALL_TRIANGLES", limit)
            runs[limit] = [identify_ndsia_robust(v, solver.nd_db, **kw, time_budget_ms=None) for v in inputs]
    default = runs[robust.CALL_TRIANGLES]
    assert sum(r.ok for r in default) >= 3 and not default[-1].ok
    assert default[-1].info["triangles_tried"] > robust.CALL_TRIANGLES  # a failing field takes several calls
    for limit in (1, 10_000):
        for a, b in zip(runs[limit], default):
            assert a.status == b.status and np.array_equal(a.hip, b.hip)
            if a.ok:
                np.testing.assert_array_equal(a.R_cam_icrs, b.R_cam_icrs)
            assert a.info == b.info
