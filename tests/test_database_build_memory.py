"""Database builds that hold less memory (issue 13): the same arrays as before, made and stored with less.

Truth: the in-memory builds (``NDKVector.build``, ``build_kvector``, numpy's own ``.npy`` writer and
stable sort) and brute-force scans; the pieces, the stored-once Pyramid k-vector, the bucket sort and a
build whose entries read the angles back from the file being written must give the same bytes and answers.
"""

import io

import numpy as np
import pytest

from startrack.identify import cache as cache_mod
from startrack.identify.kvector import KVector, build_kvector, kvector_of_sorted
from startrack.identify.ndkv import NDKVector
from startrack.identify.ndkv_build import CHUNK, dimension_arrays, dimension_pieces


def _old_entries(data, od, d):
    """The entries as the numpy build made them (blocks of 16384 sorted positions, stable by the next value),
    with float32 values, then the row and the position."""
    m, nd = data.shape
    block = 1 << 14
    out = np.empty((m, nd + 2), np.int32)
    vals = out.view(np.float32)
    nb = -(-m // block)
    key = np.full(nb * block, np.inf)
    key[:m] = data[od, (d + 1) % nd]
    local = np.argsort(key.reshape(nb, block), axis=1, kind="stable") + (np.arange(nb) * block)[:, None]
    pos = local.reshape(-1)[:m]
    rows = od[pos]
    vals[:, :nd] = data[rows]
    out[:, nd] = rows
    out[:, nd + 1] = pos
    return out


@pytest.mark.parametrize("m", [0, 1, 7, 16384, 16385, CHUNK + 1000])
def test_pieces_are_the_entries_of_the_numpy_build(m):
    rng = np.random.default_rng(m)
    data = np.sort(rng.random((m, 3)), axis=1)
    if m > 20:
        data[::5, 1] = data[3, 1]  # ties in a secondary value: their order is the positions'
        data[::9, 0] = data[2, 0]
    data = np.ascontiguousarray(data)
    for d in range(3):
        od = np.argsort(data[:, d])
        kvs, line, fence, pieces = dimension_pieces(data, d, max(1, m // 16), od)
        parts = [p.copy() for p in pieces()]
        assert all(p.shape[0] <= CHUNK for p in parts)
        ent = np.concatenate(parts) if parts else np.zeros((0, 5), np.int32)
        np.testing.assert_array_equal(ent, _old_entries(data, od, d))
        np.testing.assert_array_equal(fence, ent.view(np.float32)[::64, (d + 1) % 3])
        whole = dimension_arrays(data, d, max(1, m // 16), od)
        np.testing.assert_array_equal(whole[0], ent)
        np.testing.assert_array_equal(whole[1], kvs)
        assert (whole[2], whole[3]) == line


def test_pieces_database_answers_like_brute_force():
    rng = np.random.default_rng(3)
    data = np.sort(rng.random((CHUNK + 5000, 3)), axis=1)
    kv = NDKVector.build(data)
    lo = data[rng.integers(0, len(data), 50)] - 0.01
    hi = lo + 0.02
    offsets, rows = kv.query_many(lo, hi)
    for q in range(50):
        want = np.flatnonzero(np.all((data >= lo[q]) & (data <= hi[q]), axis=1))
        np.testing.assert_array_equal(np.sort(rows[offsets[q] : offsets[q + 1]]), want)


def test_kvector_of_sorted_values_is_the_built_one():
    rng = np.random.default_rng(4)
    y = np.sort(np.concatenate([rng.random(5000), np.full(50, 0.5)]))  # ties too
    a, b = build_kvector(y), kvector_of_sorted(y)
    np.testing.assert_array_equal(a.order, np.arange(y.size))
    assert b.order is None and b.sorted_values is y
    np.testing.assert_array_equal(a.K, b.K)
    assert (a.m, a.q) == (b.m, b.q)
    for lo, hi in [(0.1, 0.2), (0.5, 0.5), (-1.0, 2.0), (0.7, 0.6)]:
        assert a.bounds(lo, hi) == b.bounds(lo, hi)
        np.testing.assert_array_equal(a.query(lo, hi), b.query(lo, hi))
    stored = b.to_arrays(with_values=False)
    assert set(stored) == {"kv_K", "kv_line"}
    again = KVector.from_arrays(stored, sorted_values=y)
    np.testing.assert_array_equal(again.query(0.2, 0.4), np.flatnonzero((y >= 0.2) & (y <= 0.4)))
    with pytest.raises(ValueError):
        KVector.from_arrays(stored, sorted_values=y[:-1])


def test_array_members_are_numpys_bytes(tmp_path):
    rng = np.random.default_rng(5)
    for arr in (rng.random((3 << 20) // 4 * 2), np.arange(10), rng.random((700, 4000)).T, np.array("key")):
        mine, theirs = io.BytesIO(), io.BytesIO()
        cache_mod._write_array(mine, arr)
        np.lib.format.write_array(theirs, arr, allow_pickle=False)
        assert mine.getvalue() == theirs.getvalue()


#: key sets of the stable sorts' tests: what a build meets and what breaks a bucket sort
SORT_KEYS = [
    np.zeros(0),
    np.array([1.0]),
    np.array([0.0, -0.0, 1.0, -0.0, 0.0, -1.0, -2.5, 3.0, np.pi]),  # signed zeros compare equal
    np.full(50, -0.0),  # one value: the input order
    np.random.default_rng(7).random(16384),
    np.random.default_rng(8).normal(size=100_000),  # both signs, long tails: crowded central buckets
    np.random.default_rng(9).integers(0, 5, 70_000) - 2.0,  # many ties in few buckets: merge-sorted
    np.r_[np.random.default_rng(10).random(5000) * 1e-9, 1e3],  # all but one key in the first bucket
    np.random.default_rng(11).uniform(0.01, 0.25, (30_000, 3))[:, 1],  # a strided column, as builds give
    np.nextafter(1.0, np.arange(2000) % 3 - 1.0),  # keys an ulp apart
    np.array([0.0, 1e-323, 5e-324, 0.0, 1e-323] * 3),  # subnormals apart: an infinite bucket scale
    np.array([1e308, -1e308, 0.0, -1e308, 1.0]),  # a range that overflows to infinity
]


@pytest.mark.parametrize("keys", SORT_KEYS)
def test_bucket_sort_is_a_stable_sort(keys):
    from startrack.identify.stable_sort import sorted_with_order

    order, sorted_keys = sorted_with_order(keys)
    want = np.argsort(keys, kind="stable")
    np.testing.assert_array_equal(order, want)
    np.testing.assert_array_equal(sorted_keys, keys[want])


@pytest.mark.parametrize("keys", SORT_KEYS)
def test_row_sort_is_a_stable_sort_carrying_the_rows(keys):
    from startrack.identify.stable_sort import sorted_rows

    rng = np.random.default_rng(keys.size)
    data = np.column_stack([rng.random(keys.size), keys, np.arange(keys.size) * 0.5])
    for table, kcol in ((data, 1), (keys[:, None], 0), (data[::-1][:, ::-1], 1)):  # reversed: strides of any sign
        order, rows = sorted_rows(table, kcol)
        want = np.argsort(table[:, kcol], kind="stable")
        np.testing.assert_array_equal(order, want)
        np.testing.assert_array_equal(rows, table[want])


@pytest.mark.parametrize("threads", [2, 3, 5])
def test_row_sort_shared_by_threads_is_the_same_stable_sort(threads, monkeypatch):
    """Each level of the sort cut in parts, one a thread: the same order and rows (the parts' rows in
    every bucket after those of the parts before), down to parts of one row and buckets left empty."""
    from startrack.identify import stable_sort

    monkeypatch.setattr(stable_sort, "PARALLEL_MIN_ROWS", 1)  # parts however few the rows
    for keys in SORT_KEYS:
        rng = np.random.default_rng(keys.size)
        data = np.column_stack([keys, rng.random(keys.size)])
        order, rows = stable_sort.sorted_rows(data, 0, threads=threads)
        want = np.argsort(keys, kind="stable")
        np.testing.assert_array_equal(order, want)
        np.testing.assert_array_equal(rows, data[want])


def test_row_sort_into_given_buffers():
    from startrack.identify.stable_sort import sorted_rows

    data = np.random.default_rng(14).random((200_000, 3))
    data[::3, 2] = 0.5  # ties
    out = (np.full(data.shape[0], -1, np.int64), np.full(data.shape, np.nan))
    for kcol in range(3):  # each column's sort into the buffers of the one before, as a build sorts them
        order, rows = sorted_rows(data, kcol, out=out, threads=2)
        assert order is out[0] and rows is out[1]
        want = np.argsort(data[:, kcol], kind="stable")
        np.testing.assert_array_equal(order, want)
        np.testing.assert_array_equal(rows, data[want])
    bad_outs = (
        (np.empty(data.shape[0], np.int32), np.empty(data.shape)),
        (np.empty(data.shape[0], np.int64), np.empty((3, data.shape[0])).T),  # not C-contiguous
        (np.empty(5, np.int64), np.empty(data.shape)),
    )
    for bad in bad_outs:
        with pytest.raises(ValueError, match="out must be"):
            sorted_rows(data, 0, out=bad)


@pytest.mark.parametrize("inclusive", [False, True])
def test_sorted_counts_are_searchsorted(inclusive):
    from startrack.identify.stable_sort import sorted_counts

    rng = np.random.default_rng(12)
    s = np.sort(np.concatenate([rng.random(3000), np.full(40, 0.25), [0.0, 1.0]]))
    for z in (
        np.sort(rng.uniform(-0.5, 1.5, 500)),
        np.linspace(0.0, 1.0, 101),  # grid values on the ends and on the run of ties
        np.array([0.25, 0.25, 0.25]),
        np.zeros(0),
    ):
        for values in (s, s[::2], np.zeros(0)):
            out = np.full(z.size, -1, np.int64)
            sorted_counts(values, z, inclusive, out)
            np.testing.assert_array_equal(out, np.searchsorted(values, z, side="right" if inclusive else "left"))


def test_entries_sorted_with_their_points_are_those_of_a_given_order():
    rng = np.random.default_rng(13)
    data = np.sort(rng.random((CHUNK + 3000, 3)), axis=1)
    data[::7, 2] = data[5, 2]  # ties in a sorted column: the stable order's
    data = np.ascontiguousarray(data)
    for d in range(3):
        own = dimension_arrays(data, d, 500)
        given = dimension_arrays(data, d, 500, np.argsort(data[:, d], kind="stable"))
        for a, b in zip(own, given):
            np.testing.assert_array_equal(a, b)


def test_bucket_sort_refuses_bad_keys():
    from startrack.identify.stable_sort import sorted_with_order

    for bad in (np.array([0.0, np.nan, 1.0]), np.array([np.inf, 1.0]), np.array([-np.inf])):
        with pytest.raises(ValueError, match="finite"):
            sorted_with_order(bad)
    with pytest.raises(ValueError, match="1-D"):
        sorted_with_order(np.zeros((2, 2)))
    from startrack.identify.stable_sort import sorted_rows

    table = np.zeros((3, 2))
    table[1, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        sorted_rows(table, 1)
    sorted_rows(table, 0)  # a NaN in a column carried along, not sorted by, is the caller's
    for bad_col in (-1, 2):
        with pytest.raises(ValueError, match="column"):
            sorted_rows(table, bad_col)
    with pytest.raises(ValueError, match="2-D"):
        sorted_rows(np.zeros(3), 0)


def test_pieces_read_earlier_members_from_the_file(tmp_path):
    a = np.arange(12.0).reshape(4, 3)
    twice = cache_mod.Pieces((4, 3), np.float64, lambda x: iter([2 * x]), needs=("a",))
    arrays = {"a": a, "n": np.int64(4), "b": twice}
    given = dict(arrays)
    cache_mod.write_arrays(tmp_path / "f.npz", given, consume=True)
    assert given == {}  # each value let go once written
    mapped = cache_mod.map_arrays(tmp_path / "f.npz")
    np.testing.assert_array_equal(mapped["b"], 2 * a)
    np.testing.assert_array_equal(np.load(tmp_path / "f.npz")["b"], 2 * a)
    np.testing.assert_array_equal(cache_mod.materialize(arrays)["b"], 2 * a)


def test_a_member_written_in_pieces_is_read_by_a_later_one(tmp_path):
    a = np.arange(12.0).reshape(4, 3)
    first = cache_mod.Pieces((4, 3), np.float64, lambda: iter([a[:1], a[1:]]))
    twice = cache_mod.Pieces((4, 3), np.float64, lambda x: iter([2 * x]), needs=("a",))
    cache_mod.write_arrays(tmp_path / "f.npz", {"a": first, "b": twice}, consume=True)
    mapped = cache_mod.map_arrays(tmp_path / "f.npz")
    np.testing.assert_array_equal(mapped["a"], a)
    np.testing.assert_array_equal(mapped["b"], 2 * a)
    np.testing.assert_array_equal(cache_mod.materialize({"a": first, "b": twice})["b"], 2 * a)


def test_a_write_failing_part_way_builds_again_in_memory(tmp_path, monkeypatch, capsys):
    from startrack.catalog import load_catalog
    from startrack.identify.triangles import build_triangle_database

    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    cat = load_catalog(4.0, 2000.0)
    ref = build_triangle_database(cat, np.radians(20.0), use_cache=False)

    def full_disk(*args, **kwargs):
        raise OSError("disk full (test)")

    monkeypatch.setattr(cache_mod, "_write_pieces", full_disk)  # after the angles and stars were let go
    db = build_triangle_database(cat, np.radians(20.0))
    assert "could not write" in capsys.readouterr().err and not db.from_cache
    for name in ("entries", "fence", "kvs", "z0", "inv_h"):
        np.testing.assert_array_equal(getattr(db.ndkv, name), getattr(ref.ndkv, name))
    np.testing.assert_array_equal(db.stars, ref.stars)
    np.testing.assert_array_equal(db.angles_rad, ref.angles_rad)
