"""The improved chain: per-triangle tolerances, verified NDSIA hypotheses, in-frame camera fit."""

import math

import numpy as np
import pytest

from startrack.app.solver import Solver, SolverConfig
from startrack.attitude import attitude_error_deg, random_attitudes
from startrack.calibrate import fit_frame
from startrack.camera import Camera
from startrack.identify.dihedral import dihedral_angles
from startrack.identify.robust import identify_ndsia_robust
from startrack.identify.tolerance import propagated_epsilon
from startrack.render.vectors import observe_vectors

NOM = Camera.from_mm(50.47, 0.018, 1024, 1024)
ARCSEC = np.pi / 180 / 3600


def _actual(df, oa):
    return Camera.pinhole(NOM.focal_length_px * (1 + df), 1024, 1024, 511.5 + oa, 511.5 - oa)


@pytest.fixture(scope="module")
def solver():
    return Solver(NOM, SolverConfig(mag_limit=5.1, sigma_arcsec=10.0))


def test_tolerance_covers_the_perturbation():
    """Dihedral angles of random triangles, perturbed within the stated bounds, stay within ε (≥ 99.7 %)."""
    rng = np.random.default_rng(0)
    q = rng.uniform(0, 1023, (3000, 3, 2))
    b = NOM.unproject(q.reshape(-1, 2)).reshape(-1, 3, 3)
    eps = propagated_epsilon(10.0, 0.02, 10.24 / NOM.focal_length_px)(b, None)
    actual = _actual(0.02 * rng.choice([-1, 1]), 10.24)
    v = actual.unproject(NOM.project(b.reshape(-1, 3)))  # what the drifted camera reports for those pixels
    noise = rng.normal(0, 10 * ARCSEC / np.sqrt(2), (v.shape[0], 2))
    v = v + np.column_stack([noise, np.zeros(len(v))])
    v = (v / np.linalg.norm(v, axis=1, keepdims=True)).reshape(-1, 3, 3)
    a0 = np.sort(dihedral_angles(b[:, 0], b[:, 1], b[:, 2]), axis=1)
    a1 = np.sort(dihedral_angles(v[:, 0], v[:, 1], v[:, 2]), axis=1)
    assert np.mean(np.all(np.abs(a1 - a0) <= eps[:, None], axis=1)) >= 0.997
    # and it is far wider than the paper's 3σ for small triangles
    assert np.median(eps) > 5 * 30 * ARCSEC


def test_tolerance_bad_input():
    with pytest.raises(ValueError, match="sigma"):
        propagated_epsilon(0.0)
    with pytest.raises(ValueError, match=">= 0"):
        propagated_epsilon(10.0, -0.1)


@pytest.mark.parametrize("df, oa", [(0.02, 0.0), (-0.02, 0.0), (0.02, 10.24), (-0.02, -10.24), (0.0, 0.0)])
def test_robust_ndsia_never_wrong_and_identifies_drifted_frames(solver, df, oa):
    rng = np.random.default_rng(7)
    act = _actual(df, oa)
    ok = 0
    Rs = random_attitudes(rng, 25)
    for R in Rs:
        o = observe_vectors(solver.catalog, R, NOM, act, 10.0, rng, n_spikes=int(rng.integers(0, 6)))
        res = identify_ndsia_robust(
            o.vectors_cam,
            solver.nd_db,
            sigma_arcsec=10.0,
            focal_fraction=0.03,
            oa_offset_rad=15.0 / NOM.focal_length_px,
        )
        if res.ok:
            ok += 1
            assert np.all(res.hip[res.hip >= 0] == o.hip[res.hip >= 0])  # precision 100 %
            assert attitude_error_deg(res.R_cam_icrs, R) < 0.5
            assert res.info["focal_scale"] == pytest.approx(1 + df, abs=2e-3)
    assert ok >= 23


def test_auto_chain_recovers_what_pyramid_loses(solver):
    """Test 7 (2 % focal error, (10.24, -10.24) px OA): Pyramid fails, the chain identifies and refits."""
    rng = np.random.default_rng(11)
    act = _actual(0.02, 10.24)
    pyr = auto = 0
    for R in random_attitudes(rng, 12):
        o = observe_vectors(solver.catalog, R, NOM, act, 10.0, rng, n_spikes=int(rng.integers(0, 6)))
        pyr += solver.identify_vectors(o.vectors_cam, method="pyramid").ok
        res = solver.identify_vectors(o.vectors_cam, method="auto")
        if res.ok:
            auto += 1
            assert np.all(res.hip[res.hip >= 0] == o.hip[res.hip >= 0])
            assert res.method.startswith("ndsia-robust")
            fit = res.camera_fit
            assert fit.focal_length_px == pytest.approx(act.focal_length_px, rel=2e-3)
    assert pyr <= 2 and auto >= 11


def test_refit_second_pass_is_bounded(solver, monkeypatch):
    """The refit's second Pyramid pass answers within its triple bound on drifted frames; given none, it
    stops, and the answer is NDSIA's stars (still right) with the camera refitted."""
    import startrack.identify.chain as chain

    rng = np.random.default_rng(12)
    act = _actual(0.02, 10.24)
    frames = [observe_vectors(solver.catalog, R, NOM, act, 10.0, rng, n_spikes=2) for R in random_attitudes(rng, 4)]
    full = [solver.identify_vectors(o.vectors_cam, method="auto") for o in frames]
    bound = chain.REFIT_PYRAMID_TRIPLES
    monkeypatch.setattr(chain, "REFIT_PYRAMID_TRIPLES", 0)
    for o, whole in zip(frames, full):
        assert whole.method == "ndsia-robust+refit" and whole.camera_fit.second_pass == "pyramid"
        assert 0 < whole.info["second_pass_hypotheses"] <= bound
        cut = solver.identify_vectors(o.vectors_cam, method="auto")
        assert cut.method == "ndsia-robust+refit"
        assert cut.camera_fit.second_pass.startswith("pyramid failed: no answer within 0 of ")
        assert cut.info["second_pass_hypotheses"] == 0
        assert cut.info["hypotheses_total"] < whole.info["hypotheses_total"]
        got = cut.hip >= 0
        assert np.all(cut.hip[got] == o.hip[got])
        assert np.count_nonzero(got) <= np.count_nonzero(whole.hip >= 0)
        assert cut.camera_fit.focal_length_px == pytest.approx(act.focal_length_px, rel=2e-3)


def test_pixel_level_refit_leaves_the_rest_to_the_extension(solver, monkeypatch):
    """Centroids of drifted frames: the refit leaves its second Pyramid pass out, and the extension through
    the fitted camera identifies the stars that pass would have (the same answer, every star right), with
    fewer hypotheses in the false-match test's count."""
    import startrack.identify.chain as chain

    rng = np.random.default_rng(21)
    act = _actual(0.02, 10.24)
    frames = [observe_vectors(solver.catalog, R, NOM, act, 10.0, rng, n_spikes=2) for R in random_attitudes(rng, 6)]
    frames = [o for o in frames if np.count_nonzero(o.hip >= 0) >= 10]  # (fewer stars: a rejected answer)
    assert len(frames) >= 4

    def identify(o):
        return solver.identify_centroids(o.px[:, 0], o.px[:, 1], 10 ** (-0.4 * o.mag)).identification

    got = [identify(o) for o in frames]
    chain_of = chain.identify_chain
    monkeypatch.setattr(chain, "identify_chain", lambda *a, **k: chain_of(*a, **{**k, "refit_pyramid": True}))
    with_pass = [identify(o) for o in frames]
    for o, a, b in zip(frames, got, with_pass):
        assert a.ok and a.method == b.method == "ndsia-robust+refit"
        assert (a.camera_fit.second_pass, b.camera_fit.second_pass) == ("extension", "pyramid")
        assert a.info["second_pass_hypotheses"] == 0 < b.info["second_pass_hypotheses"]
        assert a.info["hypotheses_total"] < b.info["hypotheses_total"]
        np.testing.assert_array_equal(a.hip, b.hip)
        ok = a.hip >= 0
        assert np.count_nonzero(ok) >= 10 and np.all(a.hip[ok] == o.hip[ok])
        assert attitude_error_deg(a.R_cam_icrs, b.R_cam_icrs) * 3600 < 1e-3
        assert a.acceptance.accepted and b.acceptance.accepted


def test_noise_only_vectors_fail(solver):
    rng = np.random.default_rng(5)
    for _ in range(5):
        q = rng.uniform(0, 1023, (20, 2))
        res = identify_ndsia_robust(NOM.unproject(q), solver.nd_db, sigma_arcsec=10.0)
        assert not res.ok and res.R_cam_icrs is None
    assert not identify_ndsia_robust(NOM.unproject(q[:2]), solver.nd_db).ok


def test_in_frame_fit_recovers_focal_length_and_principal_point():
    rng = np.random.default_rng(2)
    act = _actual(0.02, 10.24)
    from startrack.camera import stars_in_view
    from startrack.catalog import load_catalog

    cat = load_catalog(6.0)
    R = random_attitudes(rng, 1)[0]
    rows, v, px = stars_in_view(cat, R, act)
    px = px + rng.normal(0, 0.1, px.shape)
    cam, R2, rms = fit_frame(px, cat.vectors_icrs[rows], R, NOM, prior_pp_px=1e3)
    assert rms < 0.3
    assert cam.focal_length_px == pytest.approx(act.focal_length_px, rel=2e-4)
    assert abs(cam.cx_px - act.cx_px) < 3 and abs(cam.cy_px - act.cy_px) < 3


# ---- the batched hypothesis loop against per-triangle references ----------------------------------------------------
def _reference_hypotheses(db, v, triple_obs, a_sorted, eps, side_tol, ff, max_candidates=20000):
    """The per-kernel-triangle loop the batched pre-checks replace (np.linalg.det, angle_between_rad, np.ptp)."""
    from startrack.geometry import angle_between_rad

    out = []
    for q in range(len(a_sorted)):
        cand = db.ndkv.query(a_sorted[q] - eps[q], a_sorted[q] + eps[q])
        if cand.size == 0 or cand.size > max_candidates:
            continue
        cand = cand[np.linalg.norm(db.angles_rad[cand] - a_sorted[q], axis=1) < eps[q] * np.sqrt(3)]
        perms = [[0, 1, 2]]
        gaps = np.diff(a_sorted[q])
        if gaps[0] < 2 * eps[q]:
            perms.append([1, 0, 2])
        if gaps[1] < 2 * eps[q]:
            perms.append([0, 2, 1])
        rr = db.catalog.vectors_icrs[db.stars[cand]]
        det_cat = np.linalg.det(rr) > 0
        cat_sides = angle_between_rad(rr[:, [0, 0, 1]], rr[:, [1, 2, 2]])
        for p in perms:
            obs3 = triple_obs[q][p]
            obs_sides = angle_between_rad(v[obs3][[0, 0, 1]], v[obs3][[1, 2, 2]])
            ratio = obs_sides / np.maximum(cat_sides, 1e-12)
            tol_r = side_tol / np.maximum(cat_sides, 1e-9)
            keep = (
                (det_cat == (np.linalg.det(v[obs3]) > 0))
                & np.all(np.abs(ratio - 1) <= ff + tol_r, axis=1)
                & (np.ptp(ratio, axis=1) <= 2 * np.max(tol_r, axis=1) + 0.1 * ff)
            )
            out += [(q, tuple(obs3), int(r)) for r in cand[keep]]
    return out


def test_sides_and_handedness_by_components_match_numpy():
    from startrack.geometry import angle_between_rad
    from startrack.identify.robust import _right_handed, _sides

    rng = np.random.default_rng(21)
    b = rng.normal(size=(2000, 3, 3))
    b /= np.linalg.norm(b, axis=2, keepdims=True)
    b[:5, 1] = b[:5, 0]  # degenerate: two equal vertices, a zero side
    want = angle_between_rad(b[:, [0, 0, 1]], b[:, [1, 2, 2]])
    np.testing.assert_allclose(_sides(b), want, rtol=0, atol=1e-15)
    assert np.all(_sides(b)[:5, 0] == 0)
    det = np.linalg.det(b)
    clear = np.abs(det) > 1e-12
    np.testing.assert_array_equal(_right_handed(b)[clear], det[clear] > 0)


def _observed(solver, rng, kind: str):
    """Observed unit vectors: a drifted camera's frame with three spikes ("frame"), or 30 random points."""
    if kind == "frame":
        return observe_vectors(
            solver.catalog, random_attitudes(rng, 1)[0], NOM, _actual(0.02, 10.24), 10.0, rng, n_spikes=3
        ).vectors_cam
    return NOM.unproject(rng.uniform(0, 1023, (30, 2)))


@pytest.mark.parametrize("max_candidates", [20000, 40])
@pytest.mark.parametrize("kind", ["frame", "noise"])
def test_batched_precheck_equals_per_triangle_loop(solver, kind, max_candidates):
    """Hypotheses of a batch of kernel triangles, in order, equal the per-triangle loop's (real and noise fields)."""
    from startrack.identify.robust import _kernel_triangles, _PreCheck

    db = solver.nd_db
    v = _observed(solver, np.random.default_rng(22), kind)
    ff, oa = 0.03, 15.0 / NOM.focal_length_px
    kern = _kernel_triangles(v, db, propagated_epsilon(10.0, ff, oa), 16, 300_000, 400)
    side_tol = 3.0 * 10.0 * ARCSEC * np.sqrt(2)
    checks = _PreCheck(db, v, side_tol, ff, max_candidates)
    total = 0
    for sel in (kern.rank[:4], kern.rank[40:88], kern.rank[300:348]):
        h_q, h_obs, h_rows = checks.hypotheses(kern.triple_obs[sel], kern.a_sorted[sel], kern.eps[sel])
        got = [(int(q), tuple(int(x) for x in o), int(r)) for q, o, r in zip(h_q, h_obs, h_rows)]
        want = _reference_hypotheses(
            db, v, kern.triple_obs[sel], kern.a_sorted[sel], kern.eps[sel], side_tol, ff, max_candidates
        )
        assert got == want
        total += len(got)
    assert total > 0  # the comparison is not vacuous


def test_precheck_kernel_against_brute_force_on_random_candidates(solver):
    """The numba pre-check on random database rows, random vertex orders and observed sides near the catalogue's."""
    from startrack.identify.robust import _PERMS, _precheck, _right_handed, _sides

    rng = np.random.default_rng(23)
    db = solver.nd_db
    n_tri = 40
    sizes = rng.integers(0, 60, n_tri)
    starts = np.concatenate([[0], np.cumsum(sizes)])
    rows = rng.integers(0, len(db), starts[-1])
    use = np.column_stack([np.ones(n_tri, bool), rng.random((n_tri, 2)) < 0.4])
    # observed triangles: each a (scaled, noisy) copy of one of its candidates, so that many pass
    vec = db.catalog.vectors_icrs
    src = rows[np.minimum(starts[:-1], len(rows) - 1)]
    b = vec[db.stars[src]] * rng.choice([-1.0, 1.0], (n_tri, 1, 1))  # half of them mirrored
    b = b + rng.normal(0, 2e-4, b.shape)
    b /= np.linalg.norm(b, axis=2, keepdims=True)
    bp = b[:, _PERMS].reshape(-1, 3, 3)
    hand_obs = _right_handed(bp).reshape(-1, 3)
    sides_obs = _sides(bp).reshape(-1, 3, 3) * rng.uniform(0.98, 1.02, (n_tri, 1, 1))
    side_tol, ff = 3.0 * 10.0 * ARCSEC * np.sqrt(2), 0.03
    got_t, got_k, got_c = _precheck(starts, rows, db.stars, vec, use, hand_obs, sides_obs, side_tol, ff)
    want = []
    for t in range(n_tri):
        for k in range(3):
            for c in range(starts[t], starts[t + 1]):
                if not use[t, k]:
                    continue
                rr = vec[db.stars[rows[c]]]
                cs = _sides(rr[None])[0]
                ratio = sides_obs[t, k] / np.maximum(cs, 1e-12)
                tol = side_tol / np.maximum(cs, 1e-9)
                if (
                    (np.linalg.det(rr) > 0) == hand_obs[t, k]
                    and np.all(np.abs(ratio - 1) <= ff + tol)
                    and np.ptp(ratio) <= 2 * tol.max() + 0.1 * ff
                ):
                    want.append((t, k, c))
    assert list(zip(got_t.tolist(), got_k.tolist(), got_c.tolist())) == want
    assert 5 <= len(want) < len(rows)


def test_screen_in_one_call_equals_one_hypothesis_at_a_time(solver):
    from startrack.identify.robust import _tangent, _Verifier

    rng = np.random.default_rng(24)
    db = solver.nd_db
    o = observe_vectors(solver.catalog, random_attitudes(rng, 1)[0], NOM, _actual(0.02, 10.24), 10.0, rng)
    v = o.vectors_cam
    ver = _Verifier(db, solver.catalog, _tangent(v), db.fov_rad, 10 * ARCSEC, 5, 0.35, 0.03, 0.005, 3.0)
    # the true hypotheses (database triangles of the observed stars) and random ones
    row_of = {int(h): i for i, h in enumerate(db.catalog.hip)}
    true_rows = [row_of.get(int(h), -1) for h in o.hip[:3]]
    obs3 = np.vstack([[0, 1, 2], rng.integers(0, len(v), (30, 3))])
    rows3 = np.vstack([true_rows, db.stars[rng.integers(0, len(db), 30)]])
    assert min(true_rows) >= 0
    counts = ver.screen(obs3, rows3)
    one = np.array([ver.screen(obs3[i : i + 1], rows3[i : i + 1])[0] for i in range(len(obs3))])
    np.testing.assert_array_equal(counts, one)
    assert counts[0] >= 5 and np.all(counts[1:] < 5)  # the true kernel sees the frame, random ones do not
    assert ver.screen(np.zeros((0, 3), int), np.zeros((0, 3), int)).shape == (0,)


def test_verify_batch_order_and_first_success():
    """Kernel triangles in order, each one's hypotheses by descending count (ties in order); first success stops."""
    from startrack.identify.robust import _verify_batch

    class Recorder:
        def __init__(self, accept):
            self.calls, self.accept = [], accept

        def verify(self, obs3, stars3):
            self.calls.append(int(obs3[0]))
            return ("ok",) if int(obs3[0]) == self.accept else None

    h_q = np.array([0, 0, 0, 2, 2, 5, 5, 5])
    counts = np.array([6, 9, 6, 3, 4, 7, 7, 8])
    h_obs = np.arange(8)[:, None].repeat(3, axis=1)
    rec = Recorder(accept=6)
    h, out = _verify_batch(rec, h_q, h_obs, h_obs, counts, 5)
    assert rec.calls == [1, 0, 2, 7, 5, 6] and h == 6 and out == ("ok",)
    rec = Recorder(accept=-1)
    assert _verify_batch(rec, h_q, h_obs, h_obs, counts, 5) is None and rec.calls == [1, 0, 2, 7, 5, 6]
    assert _verify_batch(rec, h_q[:0], h_obs[:0], h_obs[:0], counts[:0], 5) is None


@pytest.mark.parametrize("edge", ["low", "high"])
def test_precheck_kernel_at_the_tolerance_edge(solver, edge):
    """Observed sides just inside / just outside a side's bound: accepted / rejected exactly as the direct test."""
    from startrack.identify.robust import _precheck, _right_handed, _sides

    rng = np.random.default_rng(25)
    db = solver.nd_db
    rows = rng.integers(0, len(db), 200)
    rr = db.catalog.vectors_icrs[db.stars[rows]]
    cs = _sides(rr)
    side_tol, ff = 3.0 * 10.0 * ARCSEC * np.sqrt(2), 0.03
    n = len(rows)
    inside = np.arange(n) % 2 == 0  # alternate: just inside, just outside the bound of side 0
    delta = np.where(inside, 1e-6, -1e-6) * side_tol
    so = cs * (1 + ff)
    so[:, 0] = cs[:, 0] * (1 + ff) + side_tol - delta if edge == "low" else cs[:, 0] * (1 - ff) - side_tol + delta
    if edge == "high":
        so[:, 1:] = cs[:, 1:] * (1 - ff)
    sides_obs = np.zeros((n, 3, 3))
    sides_obs[:, 0] = so
    use = np.zeros((n, 3), bool)
    use[:, 0] = True
    hand_obs = np.zeros((n, 3), bool)
    hand_obs[:, 0] = _right_handed(rr)
    t, k, c = _precheck(
        np.arange(n + 1), rows, db.stars, db.catalog.vectors_icrs, use, hand_obs, sides_obs, side_tol, ff
    )
    ratio = so / cs
    tol = side_tol / cs
    want = np.all(np.abs(ratio - 1) <= ff + tol, axis=1) & (np.ptp(ratio, axis=1) <= 2 * tol.max(axis=1) + 0.1 * ff)
    np.testing.assert_array_equal(t, np.flatnonzero(want))
    np.testing.assert_array_equal(want, inside)  # the construction does sit on the edge


def test_tangent_round_trip():
    from startrack.identify.robust import _from_tangent, _tangent

    rng = np.random.default_rng(26)
    t = rng.normal(0, 0.2, (50, 3, 2))
    v = _from_tangent(t)
    np.testing.assert_allclose(np.linalg.norm(v, axis=-1), 1.0, atol=1e-15)
    np.testing.assert_allclose(_tangent(v), t, rtol=0, atol=1e-15)
    ref = np.concatenate([t, np.ones((50, 3, 1))], axis=-1)
    np.testing.assert_array_equal(v, ref / np.linalg.norm(ref, axis=-1, keepdims=True))


def test_robust_bad_input(solver):
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        identify_ndsia_robust(np.zeros(3), solver.nd_db)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        identify_ndsia_robust(np.zeros((4, 2)), solver.nd_db)
    behind = NOM.unproject(np.array([[10.0, 10.0], [500.0, 500.0], [900.0, 100.0]])) * [1, 1, -1]
    assert not identify_ndsia_robust(behind, solver.nd_db).ok


@pytest.mark.parametrize("kind", ["frame", "noise", "ties"])
def test_compiled_ranking_equals_the_numpy_steps(solver, kind):
    """The kernel triangles' compiled ranking (robust_kernels._kernel_triangle_terms) gives the numpy steps'
    vertex orders and ranks exactly, and their sorted angles and tolerances to the bit where numpy's
    ``arctan2`` is libm's (an eps callable without ``terms`` takes the numpy steps). On a CPU with AVX-512
    numpy's ``arctan2`` is a SIMD one that differs from libm's (the kernels') in the last bit: there the
    angles and tolerances agree within 2 ulp (docs/architecture.md, triangle_kernels)."""
    from startrack.identify.robust import _kernel_triangles

    db = solver.nd_db
    v = _observed(solver, np.random.default_rng(31), kind)
    if kind == "ties":  # mirror-symmetric stars: isosceles triangles, equal angles keep their vertex order
        xy = np.array([[0.0, 0.1], [-0.05, 0.0], [0.05, 0.0], [0.0, -0.08], [-0.09, 0.06], [0.09, 0.06]])
        v = np.column_stack([xy, np.ones(len(xy))])
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        ang = dihedral_angles(v[0], v[1], v[2])
        assert ang[1] == ang[2]  # a tie the sort meets
    eps = propagated_epsilon(10.0, 0.03, 15.0 / NOM.focal_length_px)
    fast = _kernel_triangles(v, db, eps, 16, 300_000, 400)
    slow = _kernel_triangles(v, db, lambda b, a: eps(b, a), 16, 300_000, 400)
    x = np.linspace(-1.0, 1.0, 4001)
    libm_arctan2 = all(float(a) == math.atan2(float(b), 0.3) for a, b in zip(np.arctan2(x, 0.3), x))
    for name in ("rank", "triple_obs", "a_sorted", "eps"):
        a, b = getattr(fast, name), getattr(slow, name)
        assert a.dtype == b.dtype and a.shape == b.shape
        if name in ("rank", "triple_obs") or libm_arctan2:
            np.testing.assert_array_equal(a, b)
        else:
            np.testing.assert_array_max_ulp(a, b, maxulp=2)
    for a, b, k in zip(fast.ranked, slow.ranked, range(3)):  # the rows the compiled batches take, in rank order
        assert a.dtype == b.dtype and a.flags.c_contiguous and b.flags.c_contiguous
        if k == 0 or libm_arctan2:
            np.testing.assert_array_equal(a, b)
        else:
            np.testing.assert_array_max_ulp(a, b, maxulp=2)
    assert fast.rank.size > 0
