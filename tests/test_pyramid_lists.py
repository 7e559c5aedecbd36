"""Pyramid's star lists (identify.star_lists) give the triangles and completions of a brute force (issue 13).

Each observation pair's catalogue range grouped by star once a search, its bitmap and runs, and the third
side's filter: a triple's catalogue triangles are those of a numpy join of the two ranges (every 7th triple of
drifted frames with false stars and a wide σ, where most triangles are ambiguous), a completion looked up
in a list is the one a scan of the range gives, and searches sharing the thread's pools do not disturb
one another. The post-fit presence check (screened by a cone) counts what numpy counts.
"""

import numpy as np
import pytest

from startrack.attitude import random_attitudes
from startrack.camera import Camera
from startrack.catalog import load_catalog
from startrack.identify import pyramid_kernels as pk
from startrack.identify import star_lists as sl
from startrack.identify.pairs import build_pyramid_database, max_pair_angle_deg
from startrack.identify.pyramid import PyramidSearch, identify_pyramid
from startrack.render.vectors import observe_vectors

pytestmark = pytest.mark.jit  # the star lists' kernels are called directly, with tuples of arrays

NOM = Camera.from_mm(50.47, 0.018, 1024, 1024)
DRIFTED = Camera.pinhole(NOM.focal_length_px * 1.02, 1024, 1024, 511.5 + 10.24, 511.5 - 10.24)
SIGMA_ARCSEC = 100.0  # wide: most triangles ambiguous, some unique
CAT = load_catalog(5.10, 2000.0)


@pytest.fixture(scope="module")
def cat():
    return CAT


@pytest.fixture(scope="module")
def db():
    """The Hp <= 5.1 pairs up to the paper camera's diagonal."""
    return build_pyramid_database(CAT, max_pair_angle_deg(NOM))


def _frames(cat, n, seed, actual=DRIFTED):
    rng = np.random.default_rng(seed)
    return [
        observe_vectors(cat, R, NOM, actual, 10.0, rng, n_spikes=int(rng.integers(2, 8))).vectors_cam
        for R in random_attitudes(rng, n)
    ]


def _brute_triangles(db, search, i, j, k):
    """Every (I, J, K): (I, J) in the range of (i, j), (I, K) in that of (i, k), J·K in the window of θ_jk,
    the observed orientation where it is clear of the noise (numpy, from the pairs themselves)."""
    A, lo, hi = search.pair_bounds
    p1 = db.pair_rows[lo[i, j] : hi[i, j]].astype(np.int64)
    p2 = db.pair_rows[lo[i, k] : hi[i, k]].astype(np.int64)
    e1 = np.concatenate([p1, p1[:, ::-1]])  # (I, J) from either end
    e2 = np.concatenate([p2, p2[:, ::-1]])  # (I, K)
    a, b = np.nonzero(e1[:, 0][:, None] == e2[:, 0][None, :])
    tri = np.column_stack([e1[a, 0], e1[a, 1], e2[b, 1]])
    tri = tri[tri[:, 1] != tri[:, 2]]
    c = db.catalog_vectors_icrs
    d = np.einsum("ij,ij->i", c[tri[:, 1]], c[tri[:, 2]])
    eps = search.eps
    cos_lo = -1.0 if A[j, k] + eps >= np.pi else np.cos(A[j, k] + eps)
    cos_hi = 1.0 if A[j, k] - eps <= 0 else np.cos(A[j, k] - eps)
    tri = tri[(d >= cos_lo) & (d <= cos_hi)]
    bv = search.b
    tp_obs = np.dot(bv[i], np.cross(bv[j], bv[k]))
    if abs(tp_obs) > eps * (A[i, j] + A[i, k] + A[j, k]):
        tp_cat = np.einsum("ij,ij->i", c[tri[:, 0]], np.cross(c[tri[:, 1]], c[tri[:, 2]]))
        tri = tri[tp_obs * tp_cat >= 0]
    return tri


@pytest.mark.parametrize("sigma_arcsec", [10.0, SIGMA_ARCSEC])
def test_pair_bounds_are_the_brute_force_ranges(cat, db, sigma_arcsec):
    """Each observation pair's catalogue range (pyramid_kernels._pair_bounds, a search's first read of the
    database) holds exactly the pairs whose angle is within ε of the observed one: numpy's searchsorted on
    the sorted angles, and the one-query k-vector's bounds."""
    from startrack.identify.kvector import kvector_bounds

    s = db.pair_angle_rad
    for v in _frames(cat, 4, 21) + _frames(cat, 2, 22, actual=NOM):
        search = PyramidSearch(v, db, sigma_arcsec=sigma_arcsec)
        A, lo, hi = search.pair_bounds
        n, eps = A.shape[0], search.eps
        iu = np.triu_indices(n, 1)
        assert np.array_equal(lo[iu], np.searchsorted(s, A[iu] - eps, side="left"))
        assert np.array_equal(hi[iu], np.searchsorted(s, A[iu] + eps, side="right"))
        assert np.array_equal(lo, lo.T) and np.array_equal(hi, hi.T)
        kv = db.kvector
        for a, x in zip(*iu):
            assert (lo[a, x], hi[a, x]) == kvector_bounds(s, kv.K, kv.m, kv.q, A[a, x] - eps, A[a, x] + eps)
        assert np.any(hi[iu] > lo[iu])  # the frames' pairs find catalogue pairs


def test_triangles_of_every_triple_are_the_brute_force(cat, db):
    seen = {"ambiguous": 0, "unique": 0}
    for v in _frames(cat, 2, 31):
        search = PyramidSearch(v, db, sigma_arcsec=SIGMA_ARCSEC)
        A, lo, hi = search.pair_bounds
        kv = db.kvector
        lists = sl.lists_for(search.owner, lo, hi, db.n_stars)
        list_part = lists[:7] + (lists[9],)
        buf = np.empty(2 * sl.BLOCK_PAIRS, np.int64)
        for t in range(0, search.triples.shape[0], 7):
            i, j, k = (int(x) for x in search.triples[t])
            if lo[i, j] == hi[i, j] or lo[i, k] == hi[i, k]:
                continue
            row = sl.make_list(i, j, db.pair_rows, lo, hi, list_part)
            row_jk = sl.make_filter(
                j, k, A[j, k], search.eps, db.pair_rows, kv.sorted_values, kv.K, kv.m, kv.q, *lists[7:9]
            )
            cos_lo, cos_hi = pk._cos_window(A[j, k], search.eps)
            tp = pk._triple(search.b, i, j, k)
            signed = abs(tp) > search.eps * (A[i, j] + A[i, k] + A[j, k])
            count, fI, fJ, fK = sl.triangles(
                list_part, row, lists[2][i, j], db.pair_rows, lo[i, k], hi[i, k], lists[7], row_jk,
                db.catalog_vectors_icrs, cos_lo, cos_hi, signed, tp, buf,
            )  # fmt: skip
            brute = _brute_triangles(db, search, i, j, k)
            assert count == min(len(brute), 2)
            if count == 1:
                assert (fI, fJ, fK) == tuple(brute[0])
            seen["ambiguous" if count > 1 else "unique"] += count > 0
    assert seen["ambiguous"] > 100 and seen["unique"] > 20  # both kinds met


def test_lists_are_runs_by_star_and_bitmaps(cat, db):
    """Each star's run holds its partners, the runs tile the list in star order, the bitmap is the
    stars present, the counters are left zero."""
    v = _frames(cat, 1, 32)[0]
    search = PyramidSearch(v, db, sigma_arcsec=SIGMA_ARCSEC)
    A, lo, hi = search.pair_bounds
    lists = sl.lists_for(search.owner, lo, hi, db.n_stars)
    part = lists[:7] + (lists[9],)
    partners, runs, start, end, built, bits, rank = lists[:7]
    for a, c in [(0, 1), (2, 7), (5, search.n_use - 1)]:
        row = sl.make_list(a, c, db.pair_rows, lo, hi, part)
        pairs = db.pair_rows[lo[a, c] : hi[a, c]]
        ends = np.concatenate([pairs, pairs[:, ::-1]])
        stars = np.unique(ends[:, 0])
        firsts = []
        for star in stars:
            first, stop = sl.partners_of(part, a, c, star)
            assert sorted(partners[first:stop]) == sorted(ends[ends[:, 0] == star, 1])
            firsts.append(first)
        assert np.all(np.diff(firsts) > 0) and firsts[0] == start[a, c]
        assert sl.partners_of(part, c, a, int(np.setdiff1d(np.arange(db.n_stars), stars)[0]))[0] == 0
        present = np.zeros(db.n_stars, bool)
        present[stars] = True
        got = np.unpackbits(bits[row].view(np.uint8), bitorder="little")[: db.n_stars].astype(bool)
        assert np.array_equal(got, present)
        assert not lists[9].any()
    assert sl.partners_of(part, 3, 4, 0) == (-1, -1)  # not made


def test_filter_holds_every_star_of_the_third_side(cat, db):
    v = _frames(cat, 1, 33)[0]
    search = PyramidSearch(v, db, sigma_arcsec=SIGMA_ARCSEC)
    A, lo, hi = search.pair_bounds
    kv = db.kvector
    lists = sl.lists_for(search.owner, lo, hi, db.n_stars)
    c = db.catalog_vectors_icrs
    for j, k in [(0, 1), (3, 9), (10, search.n_use - 1)]:
        row = sl.make_filter(j, k, A[j, k], search.eps, db.pair_rows, kv.sorted_values, kv.K, kv.m, kv.q, *lists[7:9])
        cos_lo, cos_hi = pk._cos_window(A[j, k], search.eps)
        d = c @ c.T
        J, K = np.nonzero((d >= cos_lo) & (d <= cos_hi) & ~np.eye(db.n_stars, dtype=bool))
        got = np.unpackbits(lists[7][row].view(np.uint8), bitorder="little")[: db.n_stars].astype(bool)
        assert J.size > 0 and got[J].all() and got[K].all()


def test_completion_by_list_is_the_scan(cat, db):
    """The reference and remaining stars found in a made list are those of the range's scan."""
    n_compared = 0
    for v in _frames(cat, 3, 34, actual=NOM):
        search = PyramidSearch(v, db)  # nominal frames: a pyramid confirmed
        A, lo, hi = search.pair_bounds
        kv = db.kvector
        res = search.run()
        if not res.ok:
            continue
        rows = res.info["catalog_rows"]
        pyr = np.array(res.info["pyramid"], np.int64)
        anchors_cat = rows[pyr].astype(np.int64)
        exclude = np.zeros(db.n_stars, bool)
        exclude[anchors_cat] = True
        lists = sl.lists_for(search.owner, lo, hi, db.n_stars)
        part = lists[:7] + (lists[9],)
        for x in range(search.n_use):
            if x in pyr:
                continue
            args = (search.b, db.catalog_vectors_icrs, db.pair_rows, kv.sorted_values, kv.K, kv.m, kv.q, search.eps)
            part[4][:] = False
            scanned = pk._unique_completion(*args, pyr, anchors_cat, 4, x, exclude, part)
            sl.make_list(x, int(pyr[0]), db.pair_rows, lo, hi, part)
            looked_up = pk._unique_completion(*args, pyr, anchors_cat, 4, x, exclude, part)
            assert looked_up == scanned
            n_compared += scanned >= 0
    assert n_compared > 10


def test_searches_sharing_the_pools_keep_their_answers(cat, db):
    """A search resumed after another one took the thread's pools gives its uninterrupted answer."""
    v1, v2 = _frames(cat, 2, 35)
    whole = identify_pyramid(v1, db, sigma_arcsec=SIGMA_ARCSEC)
    first = PyramidSearch(v1, db, sigma_arcsec=SIGMA_ARCSEC)
    first.run(300)
    identify_pyramid(v2, db, sigma_arcsec=SIGMA_ARCSEC)
    again = first.run()
    assert again.status == whole.status and np.array_equal(again.hip, whole.hip)
    for key in ("triples_tried", "unique_triangles", "ambiguous_triangles", "rejected_pyramids"):
        assert again.info[key] == whole.info[key]


def test_predicted_presence_is_the_numpy_count(cat, db):
    """The post-fit presence check (its cone screen aside) counts what numpy counts: the catalogue stars
    no fainter than the faintest identified one inside the observations' gnomonic box, and those seen."""
    rng = np.random.default_rng(36)
    c = db.catalog_vectors_icrs
    total = 0
    for R in random_attitudes(rng, 12):
        obs = observe_vectors(CAT, R, NOM, NOM, 10.0, rng, n_spikes=2)
        b = obs.vectors_cam / np.linalg.norm(obs.vectors_cam, axis=1)[:, None]
        rows = np.where(rng.random(len(b)) < 0.7, obs.catalog_rows, -1).astype(np.int64)
        cos_tol = np.cos(np.radians(30.0 / 3600.0))
        got = pk._predicted_presence(b, c, db.catalog_mag, rows, R, cos_tol)
        p = c @ R.T
        mag_lim = db.catalog_mag[rows[rows >= 0]].max()
        u = b[b[:, 2] > 0, :2] / b[b[:, 2] > 0, 2:]
        with np.errstate(divide="ignore", invalid="ignore"):
            g = p[:, :2] / p[:, 2:]
        inside = (db.catalog_mag <= mag_lim) & (p[:, 2] > 0) & np.all((g >= u.min(0)) & (g <= u.max(0)), axis=1)
        seen = (p[inside] @ b.T >= cos_tol).any(axis=1)
        assert got == (int(inside.sum()), int(seen.sum()))
        total += got[0]
    assert total > 50
