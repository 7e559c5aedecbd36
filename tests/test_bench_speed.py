"""benchmarks/bench_speed.py: the table-building helpers on made-up numbers (no timing is asserted)."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("_bench_speed", ROOT / "benchmarks" / "bench_speed.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_ratio_and_missing_values(bench):
    assert bench.ratio(3.0, 2.0) == pytest.approx(1.5)
    for ours, theirs in [(1.0, math.nan), (math.nan, 1.0), (1.0, 0.0), (1.0, -2.0), (None, 1.0), (1.0, None)]:
        assert math.isnan(bench.ratio(ours, theirs))


def test_verdict_goal_floor_and_missed(bench):
    t = bench.Target("tetra3rs", 2.0, 3.0)
    row = lambda ours, peer: bench.Row("drifted", "identify", ours, tetra3rs=peer, target=t)  # noqa: E731
    assert bench.verdict(row(2.0, 1.0)) == "met"  # exactly on the goal
    assert bench.verdict(row(2.5, 1.0)) == "at least"
    assert bench.verdict(row(3.5, 1.0)) == "missed"
    assert bench.verdict(row(1.0, math.nan)) == "–"  # the peer was not measured
    assert bench.verdict(bench.Row("x", "y", 1.0)) == "–"  # no target
    cedar = bench.Row("feb16", "per frame", 50.0, tetra3rs=1.0, cedar=100.0, target=bench.Target("cedar", 1.0))
    assert bench.measured(cedar) == pytest.approx(0.5) and bench.verdict(cedar) == "met"
    mem = bench.Row("drifted", "peak", 240.0, tetra3rs=10.0, unit="MB", target=bench.Target("value", 200.0, 250.0))
    assert bench.measured(mem) == 240.0 and bench.verdict(mem) == "at least"


def test_target_text_and_bad_targets(bench):
    assert bench.Target("tetra3rs", 1.0, 1.5).text("ms") == "≤ 1× tetra3rs (at least ≤ 1.5×)"
    assert bench.Target("cedar", 1.0).text("ms") == "≤ 1× cedar-solve"
    assert bench.Target("value", 200.0, 250.0).text("MB") == "≤ 200 MB (at least ≤ 250 MB)"
    with pytest.raises(ValueError, match="against"):
        bench.Target("astrometry.net", 1.0)
    with pytest.raises(ValueError, match="floor >= goal"):
        bench.Target("tetra3rs", 2.0, 1.0)
    with pytest.raises(ValueError, match="goal > 0"):
        bench.Target("value", 0.0)


def test_median_ignores_missing(bench):
    assert bench.median([3.0, math.nan, 1.0, None, 2.0]) == 2.0
    assert math.isnan(bench.median([math.nan, None]))
    assert math.isnan(bench.median([]))


def test_tables_carry_every_row_and_column(bench):
    rows = [
        bench.Row(
            "drifted",
            "centroid, median",
            12.0,
            tetra3rs=10.0,
            cedar=80.0,
            target=bench.Target("tetra3rs", 1.0),
            work="500/450",
        ),
        bench.Row("drifted", "frames solved", 60, tetra3rs=58, unit="frames", note="of 60"),
        bench.Row(
            "drifted", "peak memory", 180.0, tetra3rs=90.0, unit="MB", target=bench.Target("value", 200.0, 250.0)
        ),
    ]
    text = bench.text_table(rows).splitlines()
    assert len(text) == 2 + len(rows)
    assert "1.20×" in text[2] and "0.15×" in text[2] and "missed" in text[2] and "500/450" in text[2]
    assert "60" in text[3] and "(of 60)" in text[3]
    md = bench.markdown_table(rows)
    assert len(md) == 2 + len(rows)
    assert all(line.count("|") == len(bench.COLUMNS) + 1 for line in md)
    summary = bench.target_summary(rows)
    assert len(summary) == 2  # the counts row has no target
    assert "measured 1.20×" in summary[0] and "**missed**" in summary[0]
    assert "measured 180 MB" in summary[1] and "**met**" in summary[1]


def test_run_child_reports_exit_code_output_and_memory(bench):
    run = bench.run_child([sys.executable, "-c", "import sys; print('hi'); sys.exit(3)"])
    assert run.returncode == 3 and run.stdout.strip() == "hi"
    assert run.wall_ms > 0 and run.peak_mb > 0
    big = bench.run_child([sys.executable, "-c", "b = bytearray(200 * 1024 * 1024); b[::4096] = b'x' * len(b[::4096])"])
    assert big.returncode == 0 and big.peak_mb >= 200 * 1.048 * 0.95  # the 200 MiB buffer, touched page by page
    assert run.peak_mb < big.peak_mb - 150


def test_reference_workload_is_two_positive_times(bench):
    sort_ms, fresh_ms = bench.reference_workload_ms(n_values=1 << 12, fresh_mb=1, repeats=1)
    assert sort_ms > 0 and fresh_ms > 0 and math.isfinite(sort_ms + fresh_ms)
    assert "2²¹ floats" in bench._reference_text((1.0, 2.0)) and "64 MB" in bench._reference_text((1.0, 2.0))


def test_cold_setups_remove_the_folders_before_the_last(bench, tmp_path, monkeypatch):
    """Each cold set-up but the last leaves no folder behind (their page cache would slow the next one's
    writes); the last stays for the warm set-ups; the median, peak and range are of every run."""
    seen = []

    def fake_setup(kind, args, cache):
        assert all(not f.exists() for f in seen[:-1])  # the folders of the runs before are gone
        cache.mkdir()
        (cache / "db.npz").write_bytes(b"x")
        seen.append(cache)
        return 100.0 * len(seen), 10.0 * len(seen)

    monkeypatch.setattr(bench, "_setup", fake_setup)
    folders = [tmp_path / f"c{k}" for k in range(3)]
    assert bench._setups("startrack", [], folders, keep=folders[-1]) == (200.0, 20.0, "100–300 ms")
    assert [f.exists() for f in folders] == [False, False, True]
    seen.clear()
    assert bench._setups("startrack", [], [tmp_path / "w0", tmp_path / "w1"])[0] == 150.0  # no keep: all stay
    assert (tmp_path / "w0").exists() and (tmp_path / "w1").exists()
