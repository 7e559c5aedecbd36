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
