"""The non-dimensional (dihedral-angle) triangle database."""

from itertools import combinations

import numpy as np
import pytest

from startrack.camera import Camera
from startrack.catalog import load_catalog
from startrack.geometry import ARCSEC_PER_RAD, angle_between_rad, pairwise_angles_rad
from startrack.identify import triangles as tri_mod
from startrack.identify.dihedral import dihedral_angles, triple_product
from startrack.identify.triangles import build_triangle_database, neighbour_pairs, triangles_from_pairs


def test_pairs_and_triangles_match_brute_force():
    cat = load_catalog(3.0, epoch_jyear=1991.25)
    v = cat.vectors_icrs
    fov = np.radians(25.0)
    pairs = neighbour_pairs(v, fov)
    want = {(i, j) for i, j in combinations(range(len(cat)), 2) if angle_between_rad(v[i], v[j]) <= fov}
    assert set(map(tuple, pairs.tolist())) == want
    tri = triangles_from_pairs(pairs, len(cat))
    want_t = {
        t
        for t in combinations(range(len(cat)), 3)
        if all(p in want for p in ((t[0], t[1]), (t[0], t[2]), (t[1], t[2])))
    }
    got_t = set(map(tuple, tri.tolist()))
    assert len(got_t) == tri.shape[0]  # no duplicates
    assert got_t == want_t and len(want_t) > 1000


@pytest.mark.parametrize("fov_deg,n_pairs,n_tri", [(29.0, 75_980, 1_803_986), (20.7, 40_603, 534_655)])
def test_hp50_counts_from_design(fov_deg, n_pairs, n_tri):
    # Hp <= 5.0 (1,471 stars, J1991.25) at the diagonal / side FOV of the paper's camera
    cat = load_catalog(5.0, epoch_jyear=1991.25)
    assert len(cat) == 1471
    pairs = neighbour_pairs(cat.vectors_icrs, np.radians(fov_deg))
    assert pairs.shape[0] == n_pairs
    assert triangles_from_pairs(pairs, len(cat)).shape[0] == n_tri


def test_paper_database_layout_and_ndkv():
    cat = load_catalog(5.1)  # the paper scenes' catalogue (epoch 2025.0), shared with test_ndsia's cache
    assert len(cat) == 1668  # the paper's 1,673 stars (V <= 5.0)
    fov = np.radians(Camera.from_mm(50.47, 0.018, 1024, 1024).fov_deg()["diagonal"])
    db = build_triangle_database(cat, fov)
    assert 2_400_000 < len(db) < 2_900_000  # paper: 2,762,895
    assert db.angles_rad.shape == (len(db), 3) and db.stars.shape == (len(db), 3)
    assert np.all(np.diff(db.angles_rad, axis=1) >= 0)
    rng = np.random.default_rng(5)
    sample = rng.integers(0, len(db), 2000)
    v = cat.vectors_icrs[db.stars[sample]]
    # stars are in the order of their sorted dihedral angles
    np.testing.assert_allclose(dihedral_angles(v[:, 0], v[:, 1], v[:, 2]), db.angles_rad[sample], atol=1e-12)
    sides = angle_between_rad(v[:, 0], v[:, 1])
    assert sides.max() <= fov + 1e-12
    assert np.all(np.abs(triple_product(v[:, 0], v[:, 1], v[:, 2])) > 0)
    # each triangle appears once as a set of stars
    s = np.sort(db.stars[:200_000].astype(np.int64), axis=1)
    keys = (s[:, 0] * 2000 + s[:, 1]) * 2000 + s[:, 2]
    assert np.unique(keys).size == keys.size
    # orthogonal range searches on the real database against brute force
    eps = np.radians(30 / 3600)
    centres = db.angles_rad[sample[:20]] + rng.normal(0, eps / 2, (20, 3))
    offsets, rows = db.ndkv.query_many(centres - eps, centres + eps)
    cols = [np.ascontiguousarray(db.angles_rad[:, d]) for d in range(3)]
    for q in range(20):
        inside = np.ones(len(db), bool)
        for d in range(3):
            inside &= np.abs(cols[d] - centres[q, d]) <= eps
        want = np.flatnonzero(inside)
        np.testing.assert_array_equal(np.sort(rows[offsets[q] : offsets[q + 1]]), want)


def test_cache_round_trip_and_bad_input(tmp_path, monkeypatch):
    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    cat = load_catalog(3.5)
    first = build_triangle_database(cat, np.radians(20.0))
    assert not first.from_cache and len(list(tmp_path.glob("ndsia-triangles-*.npz"))) == 1
    again = build_triangle_database(cat, np.radians(20.0))
    assert again.from_cache
    np.testing.assert_array_equal(again.stars, first.stars)
    np.testing.assert_array_equal(again.ndkv.orders, first.ndkv.orders)
    other = build_triangle_database(cat, np.radians(19.0))  # a different key builds a new file
    assert not other.from_cache and len(other) < len(first)
    # a corrupt cache file is rebuilt (overwritten in place here, so the maps of it are let go first:
    # the cache itself only ever replaces a file by renaming a new one over it)
    first_stars = np.array(first.stars)
    del first, again, other
    for f in tmp_path.glob("ndsia-triangles-*.npz"):
        f.write_bytes(b"garbage")
    rebuilt = build_triangle_database(cat, np.radians(20.0))
    assert not rebuilt.from_cache
    np.testing.assert_array_equal(rebuilt.stars, first_stars)
    assert build_triangle_database(cat, np.radians(20.0)).from_cache
    with pytest.raises(ValueError, match="fov_rad"):
        build_triangle_database(cat, 2.0)
    with pytest.raises(ValueError, match="at least 3"):
        build_triangle_database(cat.subset(np.arange(2)), 0.3)
    assert tri_mod.FORMAT_VERSION >= 1


def test_close_doubles_are_left_out(tmp_path, monkeypatch):
    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    cat = load_catalog(5.1)
    albireo = [cat.index_of(95947), cat.index_of(95951)]  # 35" apart
    near = np.flatnonzero(cat.vectors_icrs @ cat.vectors_icrs[albireo[0]] > np.cos(np.radians(12.0)))
    sub = cat.subset(near)
    rows = [int(np.flatnonzero(sub.hip == h)[0]) for h in (95947, 95951)]
    db = build_triangle_database(sub, np.radians(20.0))
    assert set(rows) <= set(db.excluded.tolist())
    assert not np.isin(db.stars, db.excluded).any()
    # every excluded star really has a neighbour within the separation, and no other star does
    v = sub.vectors_icrs
    sep = pairwise_angles_rad(v) * ARCSEC_PER_RAD + np.eye(len(sub)) * 1e9
    np.testing.assert_array_equal(db.excluded, np.flatnonzero(sep.min(axis=1) < 300.0))
    everything = build_triangle_database(sub, np.radians(20.0), min_separation_rad=0.0)
    assert everything.excluded.size == 0 and np.isin(everything.stars, rows).any()
    assert len(everything) > len(db)
    with pytest.raises(ValueError, match="min_separation_rad"):
        build_triangle_database(sub, np.radians(20.0), min_separation_rad=-1.0)
