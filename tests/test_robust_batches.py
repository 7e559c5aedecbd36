"""The robust NDSIA's batching (kernel-triangle batches by k-vector window, screens run by run)
changes only the work done: the answers equal the all-at-once path's (brute force of the batch loop)."""

import numpy as np
import pytest

import startrack.identify.robust as robust
from startrack.app.solver import Solver, SolverConfig
from startrack.attitude import random_attitudes
from startrack.camera import Camera
from startrack.identify.robust import _batch_bounds, _first_verified, _verify_batch, identify_ndsia_robust
from startrack.render.vectors import observe_vectors

NOM = Camera.from_mm(50.47, 0.018, 1024, 1024)


@pytest.fixture(scope="module")
def solver():
    return Solver(NOM, SolverConfig(mag_limit=5.1, sigma_arcsec=10.0))


def _check_bounds(bounds, n, batch, window, budget):
    assert bounds[0][0] == 0 and bounds[-1][1] == n
    assert all(b[1] == c[0] for b, c in zip(bounds[:-1], bounds[1:]))  # contiguous, in order
    for s, e in bounds:
        assert 1 <= e - s <= max(4, batch)
        if window is not None and e - s > 1:
            assert window[s:e].sum() <= budget


def test_batch_bounds_cover_every_triangle_once_within_the_budget():
    rng = np.random.default_rng(3)
    for n in (1, 3, 5, 17, 400):
        window = rng.integers(0, 5000, n)
        for budget in (1, 2000, 10**9):
            _check_bounds(_batch_bounds(n, 48, window, budget), n, 48, window, budget)
        assert _batch_bounds(n, 48, window, 10**9) == _batch_bounds(n, 48)  # no budget: 4, 8, 16, ... 48
        assert all(e - s == 1 for s, e in _batch_bounds(n, 48, window + 2, 1))
    assert _batch_bounds(0, 48, np.zeros(0, int)) == []


class _Recorder:
    """A verifier whose screen counts are given and whose verification accepts one hypothesis."""

    def __init__(self, counts, accept):
        self.counts, self.accept, self.calls, self.screened = counts, accept, [], 0

    def screen(self, obs3, stars3):
        self.screened += len(obs3)
        return self.counts[obs3[:, 0]]

    def verify(self, obs3, stars3):
        self.calls.append(int(obs3[0]))
        return ("ok",) if int(obs3[0]) == self.accept else None


@pytest.mark.parametrize("chunk", [1, 3, 64])
def test_first_verified_equals_the_whole_batch_screened(chunk):
    """Run-by-run screening verifies the same hypotheses in the same order and finds the same first success."""
    rng = np.random.default_rng(9)
    for _ in range(200):
        h_q = np.sort(rng.integers(0, 12, rng.integers(0, 60)))
        h_obs = np.arange(h_q.size)[:, None].repeat(3, axis=1)
        counts = rng.integers(0, 10, h_q.size)
        accept = int(rng.integers(-1, max(h_q.size, 1)))
        ref, new = _Recorder(counts, accept), _Recorder(counts, accept)
        want = _verify_batch(ref, h_q, h_obs, h_obs, ref.screen(h_obs, h_obs), 5)
        got = _first_verified(new, h_q, h_obs, h_obs, 5, chunk)
        assert got == want and new.calls == ref.calls and new.screened <= ref.screened


def _all_at_once(monkeypatch):
    """The batch loop as before the batching by window: 4, 8, 16, ... triangles, each batch screened whole."""
    monkeypatch.setattr(robust, "_batch_bounds", lambda n, batch, window=None: _batch_bounds(n, batch))

    def whole(ver, h_q, h_obs, h_stars, min_matches):
        return _verify_batch(ver, h_q, h_obs, h_stars, ver.screen(h_obs, h_stars), min_matches)

    monkeypatch.setattr(robust, "_first_verified", whole)


@pytest.mark.parametrize("budget", [None, 3000])
def test_identify_equals_the_all_at_once_loop_on_drifted_frames(solver, monkeypatch, budget):
    """Seeded drifted frames (2 % focal, 10 px axis; some with spikes, some noise only): same results
    (with the default window budget and with a small one, which splits nearly every batch)."""
    rng = np.random.default_rng(21)
    act = Camera.pinhole(NOM.focal_length_px * 1.02, 1024, 1024, 521.74, 501.26)
    inputs = [
        observe_vectors(solver.catalog, R, NOM, act, 10.0, rng, n_spikes=int(rng.integers(0, 6))).vectors_cam
        for R in random_attitudes(rng, 10)
    ]
    inputs += [NOM.unproject(rng.uniform(0, 1023, (20, 2))) for _ in range(2)]
    kw = dict(sigma_arcsec=10.0, focal_fraction=0.03, oa_offset_rad=15.0 / NOM.focal_length_px, max_triangles=120)
    with monkeypatch.context() as m:
        if budget is not None:
            m.setattr(robust, "_batch_bounds", lambda n, batch, window=None: _batch_bounds(n, batch, window, budget))
        new = [identify_ndsia_robust(v, solver.nd_db, **kw, time_budget_ms=None) for v in inputs]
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
