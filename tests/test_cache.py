"""The memory-mapped database cache (identify/cache.py) and the triangle database's use of it."""

import json
import mmap
import os
import zipfile

import numpy as np
import pytest

from startrack.catalog import load_catalog
from startrack.identify import cache as cache_mod
from startrack.identify.cache import cache_path, cached_arrays, map_arrays, write_arrays
from startrack.identify.triangles import build_triangle_database


def _arrays():
    return {
        "ints": np.arange(1000, dtype=np.int32),
        "grid": np.arange(12.0).reshape(3, 4),
        "fortran": np.asfortranarray(np.arange(6.0).reshape(2, 3)),
        "empty": np.zeros((0, 3)),
        "scalar": np.float64(2.5),
        "text": np.array(["ab", "c"]),
    }


def _is_mapped(a: np.ndarray) -> bool:
    """Whether ``a`` is a view of a memory map (its base chain ends in an ``mmap``)."""
    base = a
    while isinstance(base, np.ndarray) and base.base is not None:
        base = base.base
    return isinstance(base, mmap.mmap)


@pytest.fixture
def cache_env(tmp_path, monkeypatch):
    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    calls = []

    def build():
        calls.append(1)
        return _arrays()

    return tmp_path, calls, build


def test_write_and_map_round_trip(tmp_path):
    path = tmp_path / "a.npz"
    write_arrays(path, _arrays())
    out = map_arrays(path)
    assert set(out) == set(_arrays())
    for k, v in _arrays().items():
        assert out[k].dtype == np.asarray(v).dtype and np.array_equal(out[k], v), k
    assert out["fortran"].flags.f_contiguous
    # the data are mapped, 64-byte aligned, copy-on-write: writing changes this copy, not the file
    for k in ("ints", "grid", "fortran", "scalar", "text"):
        assert _is_mapped(out[k]) and out[k].ctypes.data % 64 == 0, k
    out["ints"][0] = 77
    assert map_arrays(path)["ints"][0] == 0
    # an ordinary .npz for numpy
    with np.load(path) as z:
        assert np.array_equal(z["grid"], _arrays()["grid"]) and np.array_equal(z["text"], ["ab", "c"])
    with zipfile.ZipFile(path) as zf:
        assert {i.compress_type for i in zf.infolist()} == {zipfile.ZIP_STORED}


def test_unmappable_file_system_reads_the_arrays(tmp_path, monkeypatch):
    path = tmp_path / "a.npz"
    write_arrays(path, _arrays())

    def no_mmap(*a, **k):
        raise OSError(19, "No such device")

    monkeypatch.setattr(np, "memmap", no_mmap)
    out = map_arrays(path)
    for k, v in _arrays().items():
        assert np.array_equal(out[k], v) and not _is_mapped(out[k]), k
    assert out["fortran"].flags.f_contiguous


def test_map_refuses_compressed_and_truncated(tmp_path):
    path = tmp_path / "c.npz"
    np.savez_compressed(path, a=np.arange(10))
    with pytest.raises(ValueError, match="compressed"):
        map_arrays(path)
    path = tmp_path / "t.npz"
    write_arrays(path, {"a": np.arange(100000)})
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises((zipfile.BadZipFile, ValueError, OSError)):
        map_arrays(path)
    with pytest.raises(ValueError, match="dtype object"):
        write_arrays(tmp_path / "o.npz", {"a": np.array([object()])})


def test_cache_hit_is_memory_mapped(cache_env):
    _, calls, build = cache_env
    first = cached_arrays("demo", {"k": 1}, build)
    again = cached_arrays("demo", {"k": 1}, build)
    # the build's arrays are written, then mapped from the file (the build's memory goes back)
    assert len(calls) == 1 and _is_mapped(first["ints"]) and _is_mapped(again["ints"])
    assert all(np.array_equal(again[k], v) for k, v in _arrays().items())


def test_a_build_for_the_cache_says_so_unless_notices_are_off(cache_env, capsys):
    from startrack.io_util import set_notices

    _, calls, build = cache_env
    cached_arrays("demo", {"k": 7}, build, what="the demo table")
    err = capsys.readouterr().err.splitlines()
    assert len(calls) == 1 and len(err) == 2
    assert err[0].startswith("startrack: building the demo table") and str(cache_env[0]) in err[0]
    assert err[1].startswith("startrack: built the demo table in ") and err[1].endswith(" MB)")
    cached_arrays("demo", {"k": 7}, build)  # a hit: silent
    assert capsys.readouterr().err == ""
    was = set_notices(False)
    try:
        cached_arrays("demo", {"k": 8}, build)  # a miss with notices off (--quiet): built, silent
    finally:
        set_notices(was)
    assert len(calls) == 2 and capsys.readouterr().err == ""


def test_notices_off_reach_the_processes_started_meanwhile():
    import subprocess
    import sys

    from startrack.io_util import set_notices

    code = "from startrack.io_util import notice; notice('hello')"
    was = set_notices(False)
    try:
        quiet = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    finally:
        set_notices(was)
    loud = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert quiet.stderr == "" and loud.stderr == ("startrack: hello\n" if was else "")


def test_corrupt_or_stale_files_are_rebuilt(cache_env):
    tmp_path, calls, build = cache_env
    key = {"catalog": "abc", "angle": 29.0}
    cached_arrays("demo", key, build)
    path = cache_path("demo", key, 1)
    good = path.read_bytes()
    corruptions = {
        "truncated": good[: len(good) - 200],
        "garbage": b"not a zip file at all" * 10,
        "empty": b"",
    }
    for what, data in corruptions.items():
        path.write_bytes(data)
        out = cached_arrays("demo", key, build)
        assert np.array_equal(out["ints"], np.arange(1000)), what
        assert path.read_bytes() == good, what  # rewritten whole
    n = len(calls)
    # a member's array header claiming more data than the member holds
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo("ints.npy")
    with open(path, "r+b") as f:
        start = cache_mod._member_data_start(f, info)
        f.seek(start)
        head = f.read(128)
        i = head.index(b"(1000,)")
        f.seek(start + i)
        f.write(b"(9000,)")
    cached_arrays("demo", key, build)
    assert len(calls) == n + 1 and path.read_bytes() == good
    # a file of the old layout (numpy.savez of the same key text) is not read: the container version is in the key
    old_text = json.dumps({"key": cache_mod._canonical(key), "format_version": 1}, sort_keys=True)
    np.savez(path, **{cache_mod._KEY_FIELD: np.array(old_text)}, **_arrays())
    cached_arrays("demo", key, build)
    assert len(calls) == n + 2 and path.read_bytes() == good
    # the same arrays under another key (a renamed file) are not trusted
    other = cache_path("demo", {"catalog": "xyz", "angle": 29.0}, 1)
    other.write_bytes(good)
    cached_arrays("demo", {"catalog": "xyz", "angle": 29.0}, build)
    assert len(calls) == n + 3


def test_read_only_cache_folder_still_works(cache_env, monkeypatch, capsys):
    tmp_path, calls, build = cache_env
    key = {"k": 2}
    cached_arrays("demo", key, build)  # a valid file, written while the folder was writable
    os.chmod(tmp_path, 0o555)
    try:
        if os.geteuid() == 0:  # root ignores the mode: fail the temporary file as a read-only folder does

            def refuse(*a, **k):
                raise PermissionError(13, "Read-only file system")

            monkeypatch.setattr("startrack.io_util.tempfile.mkstemp", refuse)
        out = cached_arrays("demo", key, build)  # read: fine
        assert len(calls) == 1 and _is_mapped(out["ints"])
        out = cached_arrays("demo", {"k": 3}, build)  # miss: built, not written, no error
        assert len(calls) == 2 and np.array_equal(out["grid"], _arrays()["grid"])
        assert "could not write the cache file" in capsys.readouterr().err
        assert not cache_path("demo", {"k": 3}, 1).exists()
        assert sorted(p.name for p in tmp_path.iterdir()) == [cache_path("demo", key, 1).name]
    finally:
        os.chmod(tmp_path, 0o755)


def test_triangle_database_from_cache_equals_built(tmp_path, monkeypatch):
    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    cat = load_catalog(3.5, 2000.0)
    fov = np.radians(20.0)
    built = build_triangle_database(cat, fov, use_cache=False)
    build_triangle_database(cat, fov)  # writes the cache
    db = build_triangle_database(cat, fov)
    assert db.from_cache and len(db) == len(built) > 100
    assert np.array_equal(db.angles_rad, built.angles_rad) and np.array_equal(db.stars, built.stars)
    for name in ("entries", "kvs", "z0", "inv_h", "fence", "orders"):
        assert np.array_equal(getattr(db.ndkv, name), getattr(built.ndkv, name)), name
    # the tables are memory-mapped as stored (no copy on loading) and queries agree with a brute-force box test
    for a in (db.angles_rad, db.stars, db.ndkv.entries, db.ndkv.values):
        assert _is_mapped(a)
    lo, hi = built.angles_rad[7] - 0.01, built.angles_rad[7] + 0.01
    brute = np.flatnonzero(np.all((built.angles_rad >= lo) & (built.angles_rad <= hi), axis=1))
    assert np.array_equal(np.sort(db.ndkv.query(lo, hi)), brute)


def test_triangle_cache_with_bad_shapes_is_rebuilt(tmp_path, monkeypatch):
    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    cat = load_catalog(3.5, 2000.0)
    fov = np.radians(20.0)
    build_triangle_database(cat, fov)
    (path,) = tmp_path.glob("ndsia-triangles-*.npz")
    arrays = {k: np.array(v) for k, v in map_arrays(path).items()}
    arrays["ndkv_entries"] = arrays["ndkv_entries"][:, :-1]  # one triangle short
    write_arrays(path, arrays)
    db = build_triangle_database(cat, fov)
    assert not db.from_cache and db.ndkv.entries.shape == (3, len(db), 5)
    assert build_triangle_database(cat, fov).from_cache


def test_members_are_written_as_numpy_writes_them():
    """The cache's own writer (data written from the array, 64 kB at a time) gives numpy's bytes for C- and
    Fortran-ordered, empty, 0-d and text arrays, and a non-contiguous array's values in C order."""
    import io

    from startrack.identify.cache import _write_array

    arrays = dict(_arrays(), big=np.arange(50_000, dtype=np.float64).reshape(100, 500))
    for name, v in arrays.items():
        ours, theirs = io.BytesIO(), io.BytesIO()
        _write_array(ours, v)
        np.lib.format.write_array(theirs, np.asanyarray(v), allow_pickle=False)
        assert ours.getvalue() == theirs.getvalue(), name
    strided = np.arange(40.0).reshape(5, 8)[:, ::2]
    buf = io.BytesIO()
    _write_array(buf, strided)
    buf.seek(0)
    np.testing.assert_array_equal(np.lib.format.read_array(buf), strided)
    with pytest.raises(ValueError, match="object"):
        _write_array(io.BytesIO(), np.array([None, 1], dtype=object))
