"""The cache folder: least-recently-used pruning under a cap, clear, and the cache command."""

import os
import time

import numpy as np
import pytest

from startrack import cachedir
from startrack.cli import main


def _file(folder, name, mib, age_s):
    p = folder / name
    p.write_bytes(b"\0" * int(mib * 2**20))
    t = time.time() - age_s
    os.utime(p, (t, t))
    return p


def test_prune_removes_the_least_recently_used_first(tmp_path):
    old = _file(tmp_path, "pyramid-aaa.npz", 1.0, 300)
    mid = _file(tmp_path, "ndsia-triangles-bbb.npz", 1.0, 200)
    new = _file(tmp_path, "pyramid-ccc.npz", 1.0, 100)
    other = _file(tmp_path, "notes.txt", 5.0, 1000)  # not a cache file: never touched
    assert [e.path for e in cachedir.entries(tmp_path)] == [new, mid, old]
    removed = cachedir.prune(int(2.5 * 2**20), folder=tmp_path)
    assert [e.path for e in removed] == [old]
    assert mid.exists() and new.exists() and other.exists()
    # touching makes a file the most recently used
    cachedir.touch(mid)
    removed = cachedir.prune(int(1.5 * 2**20), folder=tmp_path)
    assert [e.path for e in removed] == [new] and mid.exists()
    # the file just written is kept even when it alone is over the cap
    assert cachedir.prune(0, keep=[mid], folder=tmp_path) == [] and mid.exists()
    assert [e.path for e in cachedir.clear(tmp_path)] == [mid] and other.exists()


def test_cap_from_the_environment(monkeypatch):
    monkeypatch.setenv(cachedir.ENV_MAX_MB, "12.5")
    assert cachedir.max_cache_bytes() == int(12.5 * 2**20)
    monkeypatch.setenv(cachedir.ENV_MAX_MB, "lots")
    with pytest.raises(ValueError, match=cachedir.ENV_MAX_MB):
        cachedir.max_cache_bytes()
    with pytest.raises(ValueError, match=">= 0"):
        cachedir.max_cache_bytes(-1)


def test_writing_a_database_prunes_to_the_cap(tmp_path, monkeypatch, capsys):
    from startrack.identify.cache import cached_arrays

    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv(cachedir.ENV_MAX_MB, "1.5")
    stale = _file(tmp_path, "pyramid-old.npz", 1.0, 500)
    out = cached_arrays("test", {"n": 1}, lambda: {"a": np.arange(2**17, dtype=np.float64)})  # 1 MiB
    assert out["a"].size == 2**17
    assert not stale.exists() and len(cachedir.entries(tmp_path)) == 1
    assert "least recently used" in capsys.readouterr().err


def test_pruning_is_a_notice_that_quiet_silences(tmp_path, monkeypatch, capsys):
    from startrack.identify.cache import cached_arrays
    from startrack.io_util import set_notices

    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv(cachedir.ENV_MAX_MB, "1.5")
    stale = _file(tmp_path, "pyramid-old.npz", 1.0, 500)
    was = set_notices(False)
    try:
        cached_arrays("test", {"n": 2}, lambda: {"a": np.arange(2**17, dtype=np.float64)})
    finally:
        set_notices(was)
    assert not stale.exists()  # pruned all the same
    assert capsys.readouterr().err == ""


def test_cache_command(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    _file(tmp_path, "pyramid-a.npz", 0.5, 100)
    _file(tmp_path, "hip2-b.npz", 0.5, 10)
    assert main(["cache", "list"]) == 0
    out = capsys.readouterr().out
    assert "2 file(s)" in out and out.index("hip2") < out.index("pyramid")
    assert main(["cache", "prune", "--max-mb", "0.6"]) == 0
    assert "removed 1 file(s)" in capsys.readouterr().out
    assert main(["cache", "clear", "-q"]) == 0 and cachedir.entries(tmp_path) == []


def test_size_estimates_file_is_a_cache_file(tmp_path):
    from startrack import cachedir
    from startrack.app.databases import ESTIMATES_FILE

    (tmp_path / ESTIMATES_FILE).write_text("{}\n")
    (tmp_path / "notes.json").write_text("{}\n")  # not startrack's: left alone
    assert [(e.path.name, e.kind) for e in cachedir.entries(tmp_path)] == [(ESTIMATES_FILE, "size-estimates")]
    cachedir.clear(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.json"]
