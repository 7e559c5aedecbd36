"""startrack.app.databases: size estimates remembered in the cache folder give the numbers counted afresh."""

import json

from startrack.app import databases
from startrack.catalog import load_catalog
from startrack.identify.sizing import estimate_pairs, estimate_triangles


def test_size_estimates_are_remembered(tmp_path, monkeypatch):
    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(databases, "_ESTIMATES", {})
    calls = []

    def counted(c):
        calls.append(len(c))
        return estimate_pairs(c, 0.3)

    c = load_catalog(4.0)
    f = databases.remembered_estimate("pairs", 0.3, counted)
    assert f(c) == f(c) == estimate_pairs(c, 0.3) and len(calls) == 1
    monkeypatch.setattr(databases, "_ESTIMATES", {})  # a new process reads the file
    assert f(c) == estimate_pairs(c, 0.3) and len(calls) == 1
    f(c.subset(c.mag <= 3.5))  # another catalogue
    databases.remembered_estimate("pairs", 0.31, counted)(c)  # another angle
    g = databases.remembered_estimate("triangles", 0.3, lambda c: estimate_triangles(c, 0.3))
    assert g(c) == estimate_triangles(c, 0.3)  # another kind
    assert len(calls) == 3
    assert len(json.loads((tmp_path / databases.ESTIMATES_FILE).read_text())) == 4
    (tmp_path / databases.ESTIMATES_FILE).write_text("{not json")
    monkeypatch.setattr(databases, "_ESTIMATES", {})  # unreadable: counted again, rewritten
    assert f(c) == estimate_pairs(c, 0.3) and len(calls) == 4
    assert len(json.loads((tmp_path / databases.ESTIMATES_FILE).read_text())) == 1


def test_database_plan_is_the_same_with_remembered_estimates(tmp_path, monkeypatch):
    """The magnitude plan of a database over its share: the same limit counted afresh and remembered."""
    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    c = load_catalog(5.0)
    angle = 0.35
    fresh = databases.plan_mag_limit(c, 5.0, lambda s: estimate_pairs(s, angle), 2000.0, power=2)
    for _ in range(2):  # counted and written, then read back
        monkeypatch.setattr(databases, "_ESTIMATES", {})
        est = databases.remembered_estimate("pairs", angle, lambda s: estimate_pairs(s, angle))
        assert databases.plan_mag_limit(c, 5.0, est, 2000.0, power=2) == fresh
    assert fresh[0] < 5.0  # the plan lowered the limit: several estimates were remembered
