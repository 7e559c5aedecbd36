"""The compiled NDSIA database build (issue 13) against brute force and the vectorised build it replaced."""

from itertools import combinations

import numpy as np
import pytest

from startrack.identify.cache import materialize
from startrack.identify.dihedral import dihedral_angles
from startrack.identify.ndkv import BLOCK, FENCE, NDKVector
from startrack.identify.triangles import (
    _build_arrays,
    close_pair_stars,
    neighbour_pairs,
    sorted_triangles,
    triangles_from_pairs,
)


def _sphere(n, seed):
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _reference_triangles(pairs, n):
    """The vectorised enumeration of FORMAT_VERSION 3 (sorted-key membership test), verbatim in effect."""
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    keys = pairs[:, 0] * n + pairs[:, 1]
    start = np.searchsorted(pairs[:, 0], np.arange(n + 1))
    n_cand = np.diff(start)[pairs[:, 1]]
    rep = np.repeat(np.arange(pairs.shape[0]), n_cand)
    within = np.arange(rep.size) - np.repeat(np.concatenate([[0], np.cumsum(n_cand)])[:-1], n_cand)
    i, j = pairs[rep, 0], pairs[rep, 1]
    k = pairs[start[j] + within, 1]
    cand = i * n + k
    pos = np.minimum(np.searchsorted(keys, cand), keys.size - 1)
    hit = keys[pos] == cand
    return np.column_stack([i[hit], j[hit], k[hit]])


def _reference_build(vectors, fov_rad, min_sep_rad):
    """The FORMAT_VERSION 6 build (numpy only): the same arrays, bytes and order the cache stores (the stars
    uint16: every catalogue here has fewer than 65,536)."""
    excluded = close_pair_stars(vectors, min_sep_rad)
    keep = np.setdiff1d(np.arange(vectors.shape[0]), excluded)
    pairs = keep[neighbour_pairs(vectors[keep], fov_rad)]
    tri = _reference_triangles(pairs, vectors.shape[0])
    ang = dihedral_angles(vectors[tri[:, 0]], vectors[tri[:, 1]], vectors[tri[:, 2]])
    order = np.argsort(ang, axis=1, kind="stable")
    ang = np.ascontiguousarray(np.take_along_axis(ang, order, axis=1))
    stars = np.ascontiguousarray(np.take_along_axis(tri, order, axis=1).astype(np.uint16))
    m, nd = ang.shape
    nb = max(1, m // 16)
    orders = np.stack([np.argsort(ang[:, d], kind="stable") for d in range(nd)])
    kvs = np.empty((nd, nb + 2), np.int64)
    z0, inv_h = np.zeros(nd), np.ones(nd)
    for d in range(nd):
        s = ang[orders[d], d]
        lo, hi = float(s[0]), float(s[-1])
        pad = 4 * np.finfo(float).eps * max(abs(lo), abs(hi), 1.0)
        lo, span = lo - pad, hi - lo + 2 * pad
        z0[d], inv_h[d] = lo, nb / span
        kvs[d, : nb + 1] = np.searchsorted(s, lo + np.arange(nb + 1) * (span / nb), side="left")
        kvs[d, nb + 1] = m
    entries, fence = _reference_blocked(ang, orders)
    return {
        "angles_rad": ang,
        "stars": stars,
        "n_pairs": np.int64(pairs.shape[0]),
        "excluded": excluded,
        "ndkv_entries": entries,
        "ndkv_kvs": kvs,
        "ndkv_z0": z0,
        "ndkv_inv_h": inv_h,
        "ndkv_fence": fence,
    }


def _reference_blocked(ang, orders):
    """FORMAT_VERSION 5's (and 6's) entries by a lexsort: per dimension d, sorted positions by (block, the
    next dimension's value, position); each entry the values as float32, then the row and the
    position; the fence every FENCE-th entry's next-dimension float32 value."""
    nd, m = orders.shape
    pos = np.arange(m)
    entries = np.empty((nd, m, nd + 2), np.int32)
    fence = np.empty((nd, -(-m // FENCE)))
    for d in range(nd):
        perm = np.lexsort((pos, ang[orders[d], (d + 1) % nd], pos // BLOCK))
        rows = orders[d][perm]
        entries[d, :, :nd] = ang[rows].astype(np.float32).view(np.int32)
        entries[d, :, nd] = rows
        entries[d, :, nd + 1] = perm
        fence[d] = ang[rows[::FENCE], (d + 1) % nd].astype(np.float32)
    return entries, fence


def test_triangles_match_brute_force():
    v = _sphere(220, seed=3)
    fov = np.radians(40.0)
    pairs = neighbour_pairs(v, fov)
    got = triangles_from_pairs(pairs, v.shape[0])
    cos_fov = np.cos(fov)
    close = (v @ v.T) >= cos_fov
    want = [(i, j, k) for i, j, k in combinations(range(v.shape[0]), 3) if close[i, j] and close[i, k] and close[j, k]]
    assert len(want) > 1000
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, np.array(want, np.int64))  # same triangles, lexicographic order


@pytest.mark.parametrize("seed, n, fov_deg, threads", [(0, 1500, 12.0, "1"), (1, 900, 25.0, "3")])
def test_build_is_byte_identical_to_the_vectorised_build(seed, n, fov_deg, threads, monkeypatch):
    monkeypatch.setenv("STARTRACK_BUILD_THREADS", threads)  # one thread, or each step shared by three
    v = _sphere(n, seed)
    min_sep = np.radians(0.4)  # a few close pairs left out
    got = materialize(_build_arrays(v, np.radians(fov_deg), min_sep))
    want = _reference_build(v, np.radians(fov_deg), min_sep)
    assert want["angles_rad"].shape[0] > 5000 and want["excluded"].size > 0
    assert list(got) == list(want)  # the cache file's member order too
    for name, w in want.items():
        g = np.asarray(got[name])
        assert g.dtype == w.dtype and g.shape == w.shape, name
        assert g.tobytes() == w.tobytes(), name


@pytest.mark.parametrize("piece_triangles, threads", [(1, "2"), (997, "3"), (10**9, "1"), (10**9, "4")])
def test_sorted_triangles_in_pieces_are_the_whole_arrays_to_the_bit(piece_triangles, threads, monkeypatch):
    """A cold build makes the angles and stars piece by piece (whole first vertices each), each piece's
    vertices shared by the threads: the same bytes as the whole arrays, whatever the piece size (one
    vertex a piece, a few thousand rows, one) and the threads."""
    from startrack.identify.triangles import sorted_triangle_pieces

    monkeypatch.setenv("STARTRACK_BUILD_THREADS", threads)

    v = _sphere(700, seed=4)
    pairs = neighbour_pairs(v, np.radians(20.0))
    ang, stars = sorted_triangles(pairs, v)
    m, angle_pieces, star_pieces = sorted_triangle_pieces(pairs, v, piece_triangles=piece_triangles)
    before = [p.copy() for p in star_pieces()]  # no angle pass yet: the stars made with their angles
    got_a = [p.copy() for p in angle_pieces()]
    got_s = [p.copy() for p in star_pieces()]  # after one: the vertices reordered by the pass's codes
    assert m == ang.shape[0] > 10000 and len(got_a) == len(got_s) == len(before)
    assert np.concatenate(before).tobytes() == stars.tobytes()
    assert (len(got_a) == 1) == (piece_triangles > m)
    assert np.concatenate(got_a).tobytes() == ang.tobytes()
    assert np.concatenate(got_s).tobytes() == stars.tobytes()
    assert sorted_triangle_pieces(np.zeros((0, 2), np.int64), v)[0] == 0


def test_sorted_triangles_angles_are_dihedral_angles():
    v = _sphere(300, seed=5)
    pairs = neighbour_pairs(v, np.radians(30.0))
    ang, stars = sorted_triangles(pairs, v)
    assert stars.dtype == np.int32 and np.all(np.diff(ang, axis=1) >= 0)
    # each sorted angle sits at its vertex (to rounding: the vertices are taken in another order here)
    np.testing.assert_allclose(dihedral_angles(v[stars[:, 0]], v[stars[:, 1]], v[stars[:, 2]]), ang, atol=1e-12)


def test_empty_and_tiny_inputs():
    v = _sphere(5, seed=2)
    assert triangles_from_pairs(np.zeros((0, 2), np.int64), 5).shape == (0, 3)
    ang, stars = sorted_triangles(np.zeros((0, 2), np.int64), v)
    assert ang.shape == (0, 3) and stars.shape == (0, 3)
    tri = triangles_from_pairs(np.array([[0, 1], [0, 2], [1, 2], [2, 3]]), 5)
    np.testing.assert_array_equal(tri, [[0, 1, 2]])


def test_ndkv_blocked_copies_refuse_bad_orders():
    data = np.random.default_rng(0).random((2 * BLOCK + 77, 3))
    k = NDKVector.build(data)
    entries, fence = _reference_blocked(data, np.stack([np.argsort(data[:, d], kind="stable") for d in range(3)]))
    np.testing.assert_array_equal(k.entries, entries)
    np.testing.assert_array_equal(k.fence, fence)
    for d in range(3):
        np.testing.assert_array_equal(k.orders[d], np.argsort(data[:, d], kind="stable"))
        np.testing.assert_array_equal(k.sorted_data[d], data[k.orders[d]].T)
    with pytest.raises(ValueError):
        NDKVector.build(data[:10], orders=np.full((3, 10), 10, np.int64))


def _arrays_of_db(db):
    k = db.ndkv
    return {
        "angles_rad": db.angles_rad,
        "stars": db.stars,
        "excluded": db.excluded,
        "entries": k.entries,
        "kvs": k.kvs,
        "z0": k.z0,
        "inv_h": k.inv_h,
        "fence": k.fence,
    }


def _assert_same_bytes(got, want):
    for name, w in want.items():
        g = np.asarray(got[name])
        assert g.dtype == w.dtype and g.shape == w.shape and g.tobytes() == w.tobytes(), name


def test_database_cut_from_a_wider_one_is_the_built_one():
    from startrack.catalog import load_catalog
    from startrack.identify.triangles import build_triangle_database

    cat = load_catalog(4.5, 2000.0)
    fov = np.radians(16.0)
    wide = build_triangle_database(cat, fov * 1.03, use_cache=False)
    built = build_triangle_database(cat, fov, use_cache=False)
    cut = build_triangle_database(cat, fov, use_cache=False, superset=wide)
    assert 0.8 * len(wide) < len(built) < len(wide) and built.fov_rad == cut.fov_rad == fov
    _assert_same_bytes(_arrays_of_db(cut), _arrays_of_db(built))
    # a narrower database cannot be cut down: it is ignored, the database is built
    narrow = build_triangle_database(cat, fov * 0.98, use_cache=False)
    again = build_triangle_database(cat, fov, use_cache=False, superset=narrow)
    _assert_same_bytes(_arrays_of_db(again), _arrays_of_db(built))


def test_store_cuts_a_calibrated_cameras_database_from_the_nominal_one(tmp_path, monkeypatch):
    import startrack.identify.triangles as tri
    from startrack.app.databases import DatabaseStore

    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    calls = []
    build, derive = tri._build_arrays, tri._derive_arrays
    monkeypatch.setattr(tri, "_build_arrays", lambda *a: calls.append("build") or build(*a))
    monkeypatch.setattr(tri, "_derive_arrays", lambda *a: calls.append("derive") or derive(*a))
    store = DatabaseStore()
    cat = store.catalog(4.5, 2000.0)
    fov = np.radians(16.0)
    store.triangles(cat, fov, 4.5, 1e9)  # the nominal camera
    db, limit = store.triangles(cat, fov / 1.005, 4.5, 1e9)  # f 0.5 % longer
    assert calls == ["build", "derive"] and limit == 4.5
    store.triangles(cat, fov * 1.005, 4.5, 1e9)  # f 0.5 % shorter: wider than any held, built
    assert calls == ["build", "derive", "build"]
    fresh = tri.build_triangle_database(cat.subset(cat.mag <= 4.5), fov / 1.005, use_cache=False)
    _assert_same_bytes(_arrays_of_db(db), _arrays_of_db(fresh))


def test_a_cached_wider_database_serves_a_new_process(tmp_path, monkeypatch):
    import startrack.identify.triangles as tri
    from startrack.catalog import load_catalog

    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    cat = load_catalog(4.5, 2000.0)
    fov = np.radians(16.0)
    tri.build_triangle_database(cat, fov * 1.01)  # cached, as a nominal camera's run leaves it
    fresh = tri.build_triangle_database(cat, fov, use_cache=False)
    calls = []
    build = tri._build_arrays
    monkeypatch.setattr(tri, "_build_arrays", lambda *a: calls.append("build") or build(*a))
    cut = tri.build_triangle_database(cat, fov)  # nothing held in memory: the cache file is the superset
    assert calls == [] and not cut.from_cache
    again = tri.build_triangle_database(cat, fov)  # and the cut is cached under its own key
    assert again.from_cache
    _assert_same_bytes(_arrays_of_db(again), _arrays_of_db(fresh))
    tri.build_triangle_database(cat, fov * 1.02)  # wider than any cached: built
    assert calls == ["build"]


def test_coded_row_sort_is_the_stable_row_sort():
    """sort_rows3_coded + apply_codes3 (the stars' pass after the angles') against np.argsort(kind="stable")
    per row, with ties in every position (equal angles keep their vertex order)."""
    from startrack.identify.triangle_kernels import apply_codes3, sort_rows3_coded

    rng = np.random.default_rng(12)
    cols = np.ascontiguousarray(rng.integers(0, 3, (3, 5000)).astype(float))  # many ties
    tri = rng.integers(0, 10**6, (5000, 3)).astype(np.int32)
    ang, codes = np.empty((5000, 3)), np.empty(5000, np.uint8)
    sort_rows3_coded(cols, tri, ang, codes)
    order = np.argsort(cols.T, axis=1, kind="stable")
    np.testing.assert_array_equal(ang, np.take_along_axis(cols.T, order, axis=1))
    stars = tri.copy()
    apply_codes3(stars, codes, stars)  # in place, as the build reorders its buffer
    np.testing.assert_array_equal(stars, np.take_along_axis(tri, order, axis=1))
