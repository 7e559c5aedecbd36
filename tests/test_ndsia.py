"""NDSIA on the paper's vector-level frames (Eq. 2-3): never a wrong HIP, clean failures."""

from itertools import permutations

import numpy as np
import pytest

from startrack.attitude import attitude_error_deg, random_attitudes
from startrack.camera import Camera
from startrack.catalog import load_catalog
from startrack.geometry import RAD_PER_ARCSEC as ARCSEC
from startrack.identify.dihedral import dihedral_angles
from startrack.identify.ndsia import _FrameTriangles, identify_ndsia, match_triangle, match_triangles
from startrack.identify.triangles import build_triangle_database
from startrack.render.vectors import observe_vectors

DET_MIN = 30 * 10 * ARCSEC  # identify_ndsia's default handedness margin (30 σ) for σ = 10"
NOMINAL = Camera.from_mm(50.47, 0.018, 1024, 1024)
# the paper's tests 1, 3 and 7 (+2 % focal length; OA moved by 2 % of 512 px right and up)
ACTUAL = {
    1: NOMINAL,
    3: Camera.pinhole(NOMINAL.focal_length_px * 1.02, 1024, 1024),
    7: Camera.pinhole(NOMINAL.focal_length_px * 1.02, 1024, 1024, NOMINAL.cx_px + 10.24, NOMINAL.cy_px - 10.24),
}


@pytest.fixture(scope="module")
def db():
    cat = load_catalog(5.10)  # the paper scenes' 1,668 stars
    return build_triangle_database(cat, np.radians(NOMINAL.fov_deg()["diagonal"]))


def _frames(db, test, n, seed):
    rng = np.random.default_rng(seed)
    return [
        observe_vectors(db.catalog, R, NOMINAL, ACTUAL[test], 10.0, rng, int(rng.integers(0, 6)))
        for R in random_attitudes(rng, n)
    ]


def _check_run(db, frames, **kw):
    """Run NDSIA on frames; assert no wrong HIP ever; return the fraction identified."""
    n_ok = 0
    for f in frames:
        res = identify_ndsia(f.vectors_cam, db, **kw)
        assert res.method == "ndsia" and res.hip.shape == (len(f),)
        if not res.ok:
            assert np.all(res.hip == -1) and res.reason
            continue
        n_ok += 1
        got = res.hip >= 0
        assert got.sum() >= 5
        np.testing.assert_array_equal(res.hip[got], f.hip[got])  # the hard requirement: precision 100 %
        assert attitude_error_deg(res.R_cam_icrs, f.R_cam_icrs) < 0.5
        assert all(f.hip[c] >= 0 for c in res.info["core"])
    return n_ok / len(frames)


@pytest.mark.parametrize("test,min_frac_paper,min_frac_wide", [(1, 0.2, 0.7), (3, 0.0, 0.4), (7, 0.0, 0.3)])
def test_paper_frames_never_wrong(db, test, min_frac_paper, min_frac_wide):
    frames = _frames(db, test, 40, seed=100 + test)
    assert _check_run(db, frames, sigma_arcsec=10.0) >= min_frac_paper  # the paper's rule, ε = 3σ
    # a wider tolerance (ε = 12σ) finds more unique triangles, and must stay exact
    assert _check_run(db, frames, sigma_arcsec=10.0, epsilon_rad=120 * ARCSEC) >= min_frac_wide


def test_epsilon_callable_matches_scalar(db):
    frames = _frames(db, 1, 6, seed=7)
    for f in frames:
        a = identify_ndsia(f.vectors_cam, db, epsilon_rad=120 * ARCSEC)
        b = identify_ndsia(f.vectors_cam, db, epsilon_rad=lambda vec, ang: np.full(vec.shape[0], 120 * ARCSEC))
        c = identify_ndsia(f.vectors_cam, db, epsilon_rad=lambda vec, ang: np.full(ang.shape, 120 * ARCSEC))
        assert a.status == b.status == c.status
        np.testing.assert_array_equal(a.hip, b.hip)
        np.testing.assert_array_equal(a.hip, c.hip)


def test_match_triangle_against_brute_force(db):
    rng = np.random.default_rng(3)
    eps = 60 * ARCSEC
    for row in rng.integers(0, len(db), 4):
        q = db.angles_rad[row] + rng.normal(0, eps / 3, 3)
        got = match_triangle(db, q[[2, 0, 1]], eps)  # any order of the three angles
        qs = np.sort(q)
        box = np.all(np.abs(db.angles_rad - qs) <= eps, axis=1)
        l2 = np.linalg.norm(db.angles_rad - qs, axis=1) < eps
        np.testing.assert_array_equal(got, np.flatnonzero(box & l2))
        counts, rows, within = match_triangles(db, qs[None], eps)
        assert counts[0] == box.sum()
        if counts[0] == 1:
            assert rows[0, 0] == np.flatnonzero(box)[0] and within[0, 0] == l2[rows[0, 0]]
    with pytest.raises(ValueError, match="epsilon"):
        match_triangle(db, [0.1, 0.2, 0.3], 0.0)
    # per-angle (anisotropic) tolerances: box per angle and Σ (Δ/ε)² < 1
    e3 = np.array([[20.0, 60.0, 150.0]]) * ARCSEC
    for row in rng.integers(0, len(db), 3):
        qs = np.sort(db.angles_rad[row] + rng.normal(0, 20 * ARCSEC, 3))[None]
        counts, rows, within = match_triangles(db, qs, e3)
        box = np.all(np.abs(db.angles_rad - qs) <= e3, axis=1)
        assert counts[0] == box.sum()
        if counts[0] == 1:
            assert within[0, 0] == (np.sum(((db.angles_rad[rows[0, 0]] - qs[0]) / e3[0]) ** 2) < 1)
    with pytest.raises(ValueError, match="epsilon_rad"):
        match_triangles(db, np.zeros((2, 3)), np.ones((3, 3)))


def _rotated(db, rows, rng):
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    R = q * np.sign(np.linalg.det(q))
    return db.catalog.vectors_icrs[rows] @ R.T


def test_vertex_order_near_ties_and_mirror_images(db):
    rng = np.random.default_rng(4)
    eps = 60 * ARCSEC
    # database triangles with two dihedral angles within ε of each other: their sorted order is
    # ambiguous, so the vertex correspondence must come from the handedness
    d = np.diff(db.angles_rad, axis=1)
    tied = np.flatnonzero((d.min(axis=1) < eps / 2) & (np.abs(db.angles_rad[:, 1] - np.pi / 2) < 1.0))[:300]
    assert tied.size == 300
    n_unique = 0
    for row in tied:
        stars = db.stars[row]
        v = _rotated(db, stars, rng)
        for perm in permutations(range(3)):
            frame = _FrameTriangles(db, v[list(perm)], eps, DET_MIN)
            got = frame.lookup(np.array([[0, 1, 2]]))[0]
            if got[0] >= 0:
                n_unique += 1
                np.testing.assert_array_equal(got, stars[list(perm)])  # never a wrong vertex
    assert n_unique >= 300  # most tied triangles are still recognised (unless not unique in the database)
    # the mirror image of a triangle has the same angles; it must not match unless the triangle
    # is (nearly) isosceles, which is its own mirror image up to swapping the tied vertices
    clear = np.flatnonzero(d.min(axis=1) > 3 * eps)
    n_matched = 0
    for row in rng.choice(clear, 200, replace=False):
        v = _rotated(db, db.stars[row], rng)
        n_matched += _FrameTriangles(db, v, eps, DET_MIN).lookup(np.array([[0, 1, 2]]))[0, 0] >= 0
        mirrored = _FrameTriangles(db, v * np.array([-1.0, 1.0, 1.0]), eps, DET_MIN)
        assert np.all(mirrored.lookup(np.array([[0, 1, 2]])) == -1)
    assert n_matched >= 150
    for row in tied[:100]:
        v = _rotated(db, db.stars[row], rng)
        got = _FrameTriangles(db, v * np.array([-1.0, 1.0, 1.0]), eps, DET_MIN).lookup(np.array([[0, 1, 2]]))[0]
        if got[0] >= 0:
            tie = int(np.argmin(d[row]))  # angles tie..tie+1 are within ε: swapped in the mirror
            swapped = list(range(3))
            swapped[tie], swapped[tie + 1] = swapped[tie + 1], swapped[tie]
            np.testing.assert_array_equal(got, db.stars[row][swapped])
    # with noise that reorders the tied angles, a match is either right or absent
    for row in tied[:100]:
        stars = db.stars[row]
        v = _rotated(db, stars, rng)
        v = v + rng.normal(0, 10 * ARCSEC, v.shape)
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        got = _FrameTriangles(db, v, eps, DET_MIN).lookup(np.array([[0, 1, 2], [2, 0, 1]]))
        for g, order in zip(got, ([0, 1, 2], [2, 0, 1])):
            assert g[0] < 0 or np.array_equal(g, stars[order])


def test_mirrored_frame_is_not_identified_wrongly(db):
    frames = _frames(db, 1, 15, seed=11)
    n_ok = 0
    for f in frames:
        if not identify_ndsia(f.vectors_cam, db, epsilon_rad=120 * ARCSEC).ok:
            continue
        n_ok += 1
        mirrored = f.vectors_cam * np.array([-1.0, 1.0, 1.0])
        res = identify_ndsia(mirrored, db, epsilon_rad=120 * ARCSEC)
        assert not res.ok and np.all(res.hip == -1)
    assert n_ok >= 5


def test_noise_only_and_spike_only_inputs_fail_cleanly(db):
    rng = np.random.default_rng(5)
    for _ in range(5):
        # random directions inside the field of view
        px = rng.uniform(-0.5, 1023.5, (rng.integers(8, 25), 2))
        res = identify_ndsia(NOMINAL.unproject(px), db, epsilon_rad=120 * ARCSEC)
        assert not res.ok and np.all(res.hip == -1) and res.reason
    # spike-only: the vector model's false stars without any real star (an empty catalogue)
    empty = db.catalog.subset(np.zeros(len(db.catalog), bool))
    for _ in range(3):
        f = observe_vectors(empty, random_attitudes(rng, 1)[0], NOMINAL, NOMINAL, 10.0, rng, n_spikes=12)
        assert np.all(f.hip == -1)
        res = identify_ndsia(f.vectors_cam, db)
        assert not res.ok and np.all(res.hip == -1)


def test_final_check_and_too_few_stars(db):
    frames = _frames(db, 1, 10, seed=12)
    f = next(f for f in frames if identify_ndsia(f.vectors_cam, db, epsilon_rad=120 * ARCSEC).ok)
    res = identify_ndsia(f.vectors_cam, db, epsilon_rad=120 * ARCSEC, fov_rad=np.radians(1.0))
    assert not res.ok and "final check" in res.reason
    res = identify_ndsia(f.vectors_cam[:4], db)
    assert not res.ok and "at least 5" in res.reason and res.hip.shape == (4,)


def test_bad_input(db):
    v = np.tile([0.0, 0.0, 1.0], (6, 1))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        identify_ndsia(np.zeros((5, 2)), db)
    with pytest.raises(ValueError, match="finite"):
        identify_ndsia(np.full((6, 3), np.nan), db)
    with pytest.raises(ValueError, match="zero vector"):
        identify_ndsia(np.zeros((6, 3)), db)
    with pytest.raises(ValueError, match="sigma_arcsec"):
        identify_ndsia(v, db, sigma_arcsec=0.0)
    with pytest.raises(ValueError, match="epsilon_rad"):
        identify_ndsia(v, db, epsilon_rad=-1.0)
    with pytest.raises(ValueError, match="epsilon_rad"):
        identify_ndsia(
            NOMINAL.unproject(np.random.default_rng(0).uniform(0, 1000, (8, 2))),
            db,
            epsilon_rad=lambda b, a: np.zeros(1),
        )


def test_unique_triangle_stars_agrees_with_frame_lookup(db):
    from startrack.identify.ndsia import unique_triangle_stars

    n_real = n_right = 0
    for f in _frames(db, 1, 4, seed=21):
        n = len(f)
        tri = np.array([(a, b, c) for a in range(n) for b in range(a + 1, n) for c in range(b + 1, n)])[:, [2, 0, 1]]
        want = _FrameTriangles(db, f.vectors_cam, 120 * ARCSEC, DET_MIN).lookup(tri)
        got = unique_triangle_stars(db, f.vectors_cam[tri], 120 * ARCSEC)
        np.testing.assert_array_equal(got, want)
        truth = f.catalog_rows[tri]
        real = np.all(truth >= 0, axis=1) & (got[:, 0] >= 0)
        n_real += real.sum()
        n_right += np.all(got[real] == truth[real], axis=1).sum()
    # a unique triangle of three real stars is almost always the right one; a wrong unique
    # match is possible, which is why NDSIA confirms it with reference stars
    assert n_real >= 20 and n_right >= 0.9 * n_real
    with pytest.raises(ValueError, match=r"\(M, 3, 3\)"):
        unique_triangle_stars(db, np.zeros((4, 3)), 1e-4)


def _unique_by_brute_force(db, b, eps3, det_min):
    """The unique-triangle test of one camera triangle ``b`` (3, 3) with per-vertex tolerances ``eps3``,
    by a scan of every database triangle: vertex rows (3,), or -1 three times."""
    none = np.full(3, -1)
    det = float(np.linalg.det(b))
    chord = max(np.sum((b[u] - b[w]) ** 2) for u, w in ((0, 1), (0, 2), (1, 2)))
    if abs(det) <= det_min * np.sqrt(chord):
        return none
    ang = dihedral_angles(b[0], b[1], b[2])
    order = np.argsort(ang, kind="stable")  # tied angles keep their vertex order
    srt, es = ang[order], eps3[order]
    inside = np.flatnonzero(np.all((db.angles_rad >= srt - es) & (db.angles_rad <= srt + es), axis=1))
    if inside.size != 1 or not np.sum(((srt - db.angles_rad[inside[0]]) / es) ** 2) < 1.0:
        return none
    row = inside[0]
    found = [
        db.stars[row, list(p)]
        for p in permutations(range(3))
        if np.sum(((ang - db.angles_rad[row, list(p)]) / eps3) ** 2) < 1.0
        and (det > 0) == (np.linalg.det(db.catalog.vectors_icrs[db.stars[row, list(p)]]) > 0)
    ]
    return found[0] if len(found) == 1 else none


def test_unique_triangle_test_against_brute_force(db):
    """The compiled unique-triangle test (box, Eq. 1, vertex correspondence and handedness) with tolerances
    per vertex against a scan of the database: triangles of catalogue stars with noise, and exactly
    isosceles ones (two tied angles, whose order decides which tolerance goes with which sorted angle)."""
    from startrack.identify.ndsia import unique_triangle_stars

    rng = np.random.default_rng(17)
    cat_v = db.catalog.vectors_icrs
    rows = db.stars[rng.integers(0, len(db), 150)]
    b = cat_v[rows] + rng.normal(0, 10 * ARCSEC, (150, 3, 3))
    # isosceles: the apex on the z axis, the base symmetric about it (cos to the apex equal, bit for bit)
    half = rng.uniform(0.02, 0.1, 40)
    rise = rng.uniform(0.02, 0.1, 40)
    iso = np.stack(
        [
            np.tile([0.0, 0.0, 1.0], (40, 1)),
            np.column_stack([half, rise, np.ones(40)]),
            np.column_stack([-half, rise, np.ones(40)]),
        ],
        axis=1,
    )
    b = np.concatenate([b, iso])
    b /= np.linalg.norm(b, axis=2, keepdims=True)
    eps3 = rng.uniform(30, 400, (b.shape[0], 3)) * ARCSEC
    got = unique_triangle_stars(db, b, eps3)
    want = np.array([_unique_by_brute_force(db, b[m], eps3[m], DET_MIN) for m in range(b.shape[0])])
    np.testing.assert_array_equal(got, want)
    assert np.count_nonzero(got[:150, 0] >= 0) >= 20  # the comparison holds unique triangles, not only misses


def test_false_star_on_top_of_a_star_is_not_identified(db):
    rng = np.random.default_rng(31)
    n_checked = 0
    for f in _frames(db, 1, 12, seed=31):
        res = identify_ndsia(f.vectors_cam, db, epsilon_rad=120 * ARCSEC)
        if not res.ok:
            continue
        # a spike 5" from the brightest core star: the pair is one unresolved source
        c = res.info["core"][0]
        d = np.cross(f.vectors_cam[c], rng.standard_normal(3))
        spike = f.vectors_cam[c] + 5 * ARCSEC * d / np.linalg.norm(d)
        v = np.vstack([f.vectors_cam, spike / np.linalg.norm(spike)])
        out = identify_ndsia(v, db, epsilon_rad=120 * ARCSEC)
        assert out.hip[-1] == -1 and out.hip[c] == -1
        assert out.info["n_unresolved"] == 2
        if out.ok:
            got = out.hip[:-1] >= 0
            np.testing.assert_array_equal(out.hip[:-1][got], f.hip[got])
        n_checked += 1
    assert n_checked >= 5


def test_max_stars_limits_the_search(db):
    f = next(f for f in _frames(db, 1, 10, seed=41) if len(f) >= 12)
    res = identify_ndsia(f.vectors_cam, db, epsilon_rad=120 * ARCSEC, max_stars=8)
    assert np.all(res.hip[8:] == -1) and res.timings_ms["total"] >= res.timings_ms.get("search", 0.0)
    if res.ok:
        got = res.hip >= 0
        np.testing.assert_array_equal(res.hip[got], f.hip[got])
    with pytest.raises(ValueError, match="max_stars"):
        identify_ndsia(f.vectors_cam, db, max_stars=3)


def test_post_fit_residual_check(db):
    frames = _frames(db, 7, 40, seed=51)
    ok = [f for f in frames if identify_ndsia(f.vectors_cam, db, epsilon_rad=120 * ARCSEC).ok][:4]
    assert ok
    for f in ok:
        res = identify_ndsia(f.vectors_cam, db, epsilon_rad=120 * ARCSEC, max_residual_deg=1e-5)
        assert not res.ok and "post-fit" in res.reason
    # residuals of these frames are a few hundred arcsec (2 % focal error): the default 1° keeps
    # every star, and a bound below them rejects the core
    for f in ok:
        full = identify_ndsia(f.vectors_cam, db, epsilon_rad=120 * ARCSEC, max_residual_deg=None)
        default = identify_ndsia(f.vectors_cam, db, epsilon_rad=120 * ARCSEC)
        np.testing.assert_array_equal(default.hip, full.hip)
        assert 30.0 < full.residual_rms_arcsec < 3600.0
        tight = identify_ndsia(f.vectors_cam, db, epsilon_rad=120 * ARCSEC, max_residual_deg=0.03)
        assert not tight.ok and "post-fit" in tight.reason
