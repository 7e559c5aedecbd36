"""The fast paths of the solve chain give the answers of the plain ones (issue 13).

A Pyramid search stopped and resumed (after a number of triples, or of unique triangles no reference star
confirmed) examines the same triples with the same counts and answer as one run; the chain's bounded first
Pyramid attempt loses no frame that Pyramid or NDSIA identifies;
the compiled per-triangle tolerance, screen and verification equal their numpy references.
"""

import numpy as np
import pytest

from startrack.attitude import random_attitudes
from startrack.camera import Camera
from startrack.catalog import load_catalog
from startrack.identify.dihedral import dihedral_angles
from startrack.identify.kernels import pattern_shifting_array
from startrack.identify.pairs import build_pyramid_database, max_pair_angle_deg
from startrack.identify.pyramid import PyramidSearch, identify_pyramid
from startrack.identify.tolerance import propagated_epsilon, propagated_epsilon_numpy
from startrack.render.vectors import observe_vectors

NOM = Camera.from_mm(50.47, 0.018, 1024, 1024)


@pytest.fixture(scope="module")
def cat():
    return load_catalog(5.10, 2000.0)


@pytest.fixture(scope="module")
def db(cat):
    return build_pyramid_database(cat, max_pair_angle_deg(NOM))


def _same(a, b):
    assert a.status == b.status and np.array_equal(a.hip, b.hip)
    for key in ("triples_tried", "unique_triangles", "ambiguous_triangles", "rejected_pyramids"):
        assert a.info[key] == b.info[key], key
    if a.ok:
        assert np.allclose(a.R_cam_icrs, b.R_cam_icrs, atol=0, rtol=0)


@pytest.mark.parametrize("df", [0.0, 0.02])
def test_stopped_and_resumed_search_is_one_search(cat, db, df):
    """Nominal frames (answers within a few triples) and drifted ones (every triple tried)."""
    actual = Camera.pinhole(NOM.focal_length_px * (1 + df), 1024, 1024)
    rng = np.random.default_rng(7)
    for R in random_attitudes(rng, 6):
        obs = observe_vectors(cat, R, NOM, actual, 10.0, rng, n_spikes=int(rng.integers(0, 6)))
        whole = identify_pyramid(obs.vectors_cam, db)
        search = PyramidSearch(obs.vectors_cam, db)
        for stop in (1, 2, 5, 40, 160, 700):
            part = search.run(stop)
            assert part.info["triples_tried"] <= stop
            if search.finished:
                break
        _same(search.run(), whole)
        assert search.run() is search.run()  # finished: the same result again


def test_search_stopped_at_unconfirmed_triangles_resumes_as_one_search(cat, db):
    """A drifted camera's unique triangles go unconfirmed: a search told to stop at the k-th stops right after
    it, resumable, and resumed it is the one search; a search that finds its answer first is unaffected."""
    actual = Camera.pinhole(NOM.focal_length_px * 1.02, 1024, 1024)
    rng = np.random.default_rng(11)
    stopped = 0
    for R in random_attitudes(rng, 8):
        obs = observe_vectors(cat, R, NOM, actual, 10.0, rng, n_spikes=int(rng.integers(0, 4)))
        whole = identify_pyramid(obs.vectors_cam, db)
        search = PyramidSearch(obs.vectors_cam, db)
        part = search.run(None, max_unconfirmed=2)
        if not search.finished:
            stopped += 1
            assert part.info["unconfirmed_triangles"] == 2
            assert part.info["triples_tried"] < part.info["n_triples_available"]
            assert "2 unique triangles unconfirmed (resumable)" in part.reason
            assert search.run(None, max_unconfirmed=2).info["triples_tried"] == part.info["triples_tried"]
        else:
            assert whole.info["unconfirmed_triangles"] <= 2 or whole.ok
        _same(search.run(), whole)
    assert stopped >= 3  # the frames exercise the stop
    with pytest.raises(ValueError, match="max_unconfirmed"):
        PyramidSearch(obs.vectors_cam, db).run(5, max_unconfirmed=0)


def test_chain_first_attempt_stopped_by_unconfirmed_triangles_loses_no_frame(monkeypatch):
    """The chain's first Pyramid attempt stopped after one unconfirmed unique triangle (the default waits for
    more) identifies the frames the unstopped attempt identifies, the drifted ones too; the stop shows in
    the chain's record of what was tried."""
    import startrack.identify.chain as chain
    from startrack.app.solver import Solver, SolverConfig

    solver = Solver(NOM, SolverConfig(mag_limit=5.1, sigma_arcsec=10.0))
    drifted = Camera.pinhole(NOM.focal_length_px * 1.02, 1024, 1024, 511.5 + 10.24, 511.5 - 10.24)
    rng = np.random.default_rng(3)
    frames = [
        observe_vectors(solver.catalog, R, NOM, cam, 10.0, rng, n_spikes=2).vectors_cam
        for cam in (NOM, drifted)
        for R in random_attitudes(rng, 5)
    ]
    monkeypatch.setattr(chain, "PYRAMID_PROBE_UNCONFIRMED", None)
    plain = [solver.identify_vectors(v) for v in frames]
    monkeypatch.setattr(chain, "PYRAMID_PROBE_UNCONFIRMED", 1)
    early = [solver.identify_vectors(v) for v in frames]
    assert [r.ok for r in early] == [r.ok for r in plain] and sum(r.ok for r in plain) >= 8
    reasons = [why for r in early for _, _, why in r.info["chain"] if why]
    assert any("1 unique triangles unconfirmed" in why for why in reasons)


def test_search_with_too_few_stars_is_finished(db):
    search = PyramidSearch(np.array([[0, 0, 1.0], [0.01, 0, 1], [0, 0.01, 1]]), db)
    assert search.finished and not search.run(5).ok


@pytest.mark.parametrize("args", [(18.4, 0.03, 0.003, 3.0), (10.0, 0.0, 0.0, 3.0), (10.0, 0.02, 0.0, 2.0)])
def test_compiled_tolerance_equals_numpy(args):
    rng = np.random.default_rng(3)
    t = rng.uniform(-0.15, 0.15, (20, 2))
    v = np.column_stack([t, np.ones(20)])
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    b = v[pattern_shifting_array(16)]
    e = propagated_epsilon(*args)(b, None)
    ref = propagated_epsilon_numpy(*args)(b, None)
    # exact derivatives against central differences (their truncation and rounding ~1e-7 relative)
    assert e.shape == ref.shape and np.allclose(e, ref, rtol=1e-5, atol=0)


def test_tolerance_near_equal_angles():
    """Two angles within a σ-sized step of each other: the exact Jacobian of each sorted angle still agrees
    with central differences (a finite difference of σ's step swaps them and took the other angle's slope)."""
    sig_rad = 10.0 / 206264.806
    t = np.array([[0.0, 0.0], [0.05, 0.0], [0.025, 0.0433013]])  # near equilateral: angles ~60°, ~3° sides
    # two of them 1.2e-4 and 1.6e-4 rad apart: a σ step (4.8e-5) moves them ~1e-3, the reference's ~2e-5
    t = np.stack([t + [[0, 0], [0, 0], [0, 4e-6]], t + [[0, 0], [0, 0], [6e-6, 2e-6]]])
    b = np.concatenate([t, np.ones(t.shape[:-1] + (1,))], axis=-1)
    b /= np.linalg.norm(b, axis=-1, keepdims=True)
    a = np.sort(dihedral_angles(b[:, 0], b[:, 1], b[:, 2]), axis=1)
    assert np.all(np.min(np.diff(a, axis=1), axis=1) < 4 * sig_rad)
    for args in [(10.0, 0.0, 0.0, 3.0, 0.0), (10.0, 0.0, 0.003, 3.0, 0.0)]:
        e = propagated_epsilon(*args)(b, None)
        assert np.allclose(e, propagated_epsilon_numpy(*args)(b, None), rtol=1e-5, atol=0)


def _pairs(obs, rows):
    return sorted(zip(np.asarray(obs).tolist(), np.asarray(rows).tolist()))


def test_compiled_screen_verify_and_matches_equal_numpy(monkeypatch):
    """On drifted frames every hypothesis the robust NDSIA screens gets the count of the array version,
    every compiled verification the outcome, matches, attitude and scale of the numpy one, and every
    match in that one those of the KD-tree version."""
    import startrack.identify.robust as robust
    from startrack.app.solver import Solver, SolverConfig
    from startrack.identify.robust import identify_ndsia_robust
    from startrack.identify.robust_verify import _Verifier

    solver = Solver(NOM, SolverConfig(mag_limit=5.1, sigma_arcsec=10.0))
    actual = Camera.pinhole(NOM.focal_length_px * 1.02, 1024, 1024, 511.5 + 10.24, 511.5 - 10.24)
    compiled = _Verifier.screen
    seen = []

    def both(self, obs3, rows3):
        counts = compiled(self, obs3, rows3)
        assert np.array_equal(counts, self.screen_numpy(obs3, rows3))
        seen.append(len(counts))
        return counts

    match, match_obs = _Verifier._match, _Verifier._match_obs

    def match_both(self, R, scale, tol):
        out = match(self, R, scale, tol)
        ref = self._match_numpy(R, scale, tol)
        assert out[2] == ref[2] and _pairs(*out[:2]) == _pairs(*ref[:2])
        seen_match.append(1)
        return out

    def match_obs_both(self, R, scale, tol):
        out = match_obs(self, R, scale, tol)
        assert _pairs(*out) == _pairs(*self._match_obs_numpy(R, scale, tol))
        return out

    verify = _Verifier.verify

    def verify_both(self, obs3, rows3):
        out = verify(self, obs3, rows3)
        ref = self.verify_numpy(obs3, rows3)
        assert (out is None) == (ref is None)
        if out is not None:
            assert np.array_equal(out[0], ref[0]) and np.array_equal(out[1], ref[1])
            # the same formulas; the small products and SVDs of two BLAS/LAPACK builds differ in the last bits
            assert np.allclose(out[2], ref[2], rtol=0, atol=1e-13) and abs(out[3] - ref[3]) < 1e-13
            seen_verified.append(1)
        return out

    seen_match, seen_verified = [], []
    # the methods one by one (the one-call batch, batch_kernels._batch_pass, is tested against them in
    # tests/test_robust_batches.py)
    monkeypatch.setattr(robust, "_compiled_batch", lambda checks, ver: None)
    monkeypatch.setattr(_Verifier, "verify", verify_both)
    monkeypatch.setattr(_Verifier, "screen", both)
    monkeypatch.setattr(_Verifier, "_match", match_both)
    monkeypatch.setattr(_Verifier, "_match_obs", match_obs_both)
    rng = np.random.default_rng(5)
    n_ok = 0
    for R in random_attitudes(rng, 8):
        o = observe_vectors(solver.catalog, R, NOM, actual, 10.0, rng, n_spikes=int(rng.integers(0, 6)))
        res = identify_ndsia_robust(
            o.vectors_cam,
            solver.nd_db,
            sigma_arcsec=10.0,
            focal_fraction=0.03,
            oa_offset_rad=15.0 / NOM.focal_length_px,
        )
        n_ok += res.ok
    assert sum(seen) >= 20 and len(seen_match) >= 2 * n_ok and n_ok >= 6 and len(seen_verified) >= n_ok


@pytest.mark.jit  # the verification's sum kernels called alone
def test_pairwise_sums_are_numpys_to_the_bit():
    """The verification's scale fit sums as numpy does: blocks of 8 partial sums, long runs split in two."""
    from startrack.identify.verify_kernels import _np_sum_products, _pairwise_sum

    rng = np.random.default_rng(11)
    for n in [*range(0, 140), 255, 256, 257, 1000, 4099]:
        a = rng.standard_normal(n) * 10.0 ** rng.integers(-8, 8, n)  # wide range: the order shows
        assert _pairwise_sum(a, 0, n) == np.sum(a)
        x = a[: n - n % 2].reshape(-1, 2)
        y = rng.standard_normal(x.shape)
        assert _np_sum_products(np.ascontiguousarray(x), y) == np.sum(x * y)


def test_answer_rms_is_that_of_the_numpy_residuals():
    """The robust answer's residual RMS (compiled) is numpy's: tangent points made unit vectors, their angles
    to the rotated catalogue stars; a wrong scale or attitude shows in it."""
    from startrack.attitude import angular_residuals_arcsec
    from startrack.identify.robust_verify import _from_tangent
    from startrack.identify.verify_kernels import _answer_rms_arcsec

    rng = np.random.default_rng(5)
    R = random_attitudes(rng, 1)[0]
    t_obs = rng.uniform(-0.15, 0.15, (25, 2))
    obs = np.ascontiguousarray(rng.permutation(25)[:12], dtype=np.int64)
    scale = 1.013
    v = _from_tangent(t_obs[obs] / scale)
    noise = rng.normal(0, 2e-5, v.shape)
    truth = (v + noise) / np.linalg.norm(v + noise, axis=1, keepdims=True)
    cat = rng.normal(size=(40, 3))
    cat /= np.linalg.norm(cat, axis=1, keepdims=True)
    rows = np.ascontiguousarray(rng.permutation(40)[:12], dtype=np.int64)
    cat[rows] = truth @ R  # the stars the observations match, in ICRS
    want = np.sqrt(np.mean(angular_residuals_arcsec(R, v, cat[rows]) ** 2))
    got = _answer_rms_arcsec(t_obs, obs, scale, cat, rows, R)
    assert 2.0 < want < 10.0  # 2e-5 rad of noise per axis
    assert got == pytest.approx(want, rel=1e-12)
    assert _answer_rms_arcsec(t_obs, obs, 1.0, cat, rows, R) > 3 * want  # the scale matters
    assert _answer_rms_arcsec(t_obs, obs[:0], scale, cat, rows[:0], R) == 0.0
