"""pyproject.toml's package list holds every subpackage, so that a (non-editable) install has them all."""

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_subpackage_is_listed():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed, dirs = set(cfg["packages"]), cfg["package-dir"]
    found = set()
    for name, folder in dirs.items():
        base = ROOT / folder
        for init in base.rglob("__init__.py"):
            rel = init.parent.relative_to(base).parts
            if "__pycache__" not in rel and not any(p.startswith(".") for p in rel):
                found.add(".".join((name, *rel)))
    # a folder mapped on its own (startrack.render -> render/) is not also a subfolder of startrack/
    assert found - listed == set(), "subpackages missing from [tool.setuptools] packages"
    assert {p for p in listed if p not in found} == set(), "listed packages without an __init__.py"
