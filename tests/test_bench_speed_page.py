"""benchmarks/bench_speed.py keeps the sections of docs/performance.md that other scripts write."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    spec = importlib.util.spec_from_file_location("_bench_speed", ROOT / "benchmarks" / "bench_speed.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_regenerating_keeps_foreign_sections_once(tmp_path):
    b = _bench()
    old = tmp_path / "performance.md"
    old.write_text(
        "# P\n\nintro\n\n## Measurements\n\nold rows\n\n## The issue's targets\n\n- old\n\n"
        "## Scale-out (issue 18)\n\nscale table\n\n## Another\n\ntext\n"
    )
    page = "# P\n\nnew intro\n\n## Measurements\n\nnew rows\n\n## The issue's targets\n\n- new\n"
    new = page + b.kept_sections(old)
    assert "old rows" not in new and "- old" not in new and "new rows" in new
    assert (
        new.count("## Scale-out (issue 18)") == 1
        and "scale table" in new
        and new.index("## Another") > new.index("scale table")
    )
    old.write_text(new)
    assert page + b.kept_sections(old) == new  # a second regeneration changes nothing
    assert b.kept_sections(tmp_path / "absent.md") == ""
