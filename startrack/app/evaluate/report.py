"""The evaluation's report: ``results.md`` (Tables 3 and 4 beside the paper's values, our metrics, peers,
false matches, figures) and ``results.json``; the machine and code version they were made with.

The page's sections are built in :mod:`startrack.app.evaluate.report_sections`, their cells
formatted by :mod:`startrack.app.evaluate.report_format`.

Every number the prose quotes about the tests (imager size, false stars,
centroid σ, optical-axis offsets) comes from the tests' scenes
(:meth:`~startrack.app.evaluate.config.TestCase.describe`), not from typed text.
"""

from __future__ import annotations

import os
import platform
from dataclasses import asdict
from pathlib import Path

import numpy as np

from startrack.app.evaluate.config import FALSE_FIELD_OFFSET
from startrack.app.evaluate.report_sections import (
    _beyond,
    _false_matches,
    _figures,
    _header,
    _intro,
    _peers,
    _table3,
    _table4,
    _warnings,
)


# ---- the machine and the code ---------------------------------------------------------------
def machine_description() -> dict:
    """CPU model, core count, OS, Python and key library versions of this machine."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    import scipy

    d = {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "usable_cores": usable,
        "os": f"{platform.system()} {platform.release()}",
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
    }
    from importlib.metadata import PackageNotFoundError, version

    # numba's version from its metadata: importing it costs ~0.13 s where the kernels are built ahead of time
    for dist in ("numba", "startrack", "cedar-solve", "tetra3rs"):
        try:
            d[dist] = version(dist)
        except PackageNotFoundError:
            pass
    return d


def code_version() -> dict:
    """The git commit of the startrack checkout (and whether tracked files differ from it), when known."""
    import subprocess

    root = Path(__file__).resolve().parents[3]
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "-uno"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return {}
    return {"git_commit": commit, "git_modified_files": [ln[3:] for ln in dirty.splitlines() if ln.strip()]}


# ---- the page and the files -----------------------------------------------------------------
def results_markdown(
    result,
    command: str,
    figures_prefix: str = "",
    machine: dict | None = None,
    figures: list | None = None,
    code: dict | None = None,
) -> str:
    """The results page of an ``EvalResult``: Table 3 and Table 4 layouts with the paper's values, our
    metrics, peers, false matches on random fields, figures."""
    L = _header(result, command, machine or machine_description(), code)
    L += _warnings(result) + _intro(result)
    for level in result.config.levels:
        L += _table3(result, level) + _beyond(result, level) + _table4(result, level) + [""]
    L += _peers(result) + _false_matches(result) + _figures(figures, figures_prefix)
    return "\n".join(L) + "\n"


def false_match_block(result, with_records: bool = True) -> dict:
    """The ``false_match`` block of ``results.json``: the Monte-Carlo's settings, summary rows and records."""
    cfg = result.config
    block = {
        "fields_per_test": cfg.false_fields,
        "stars": list(cfg.false_field_stars),
        "dense_share": cfg.false_dense_share,
        "dense_max_stars": cfg.false_dense_max_stars,
        "seed": f"numpy.random.default_rng([seed, test, {FALSE_FIELD_OFFSET} + field])",
        "summary": getattr(result, "false_summary", []),
    }
    if with_records:
        block["records"] = getattr(result, "false_records", [])
    return block


def write_report(
    result, out_dir, command: str, *, figures_subdir: str = "", with_records: bool = True, figures: bool = True
) -> dict:
    """Write ``results.md``, ``results.json`` and the histogram PNGs into ``out_dir``; returns the paths.

    ``figures_subdir`` puts the PNGs in a subfolder (``docs/figures/``);
    ``with_records=False`` leaves the per-run records out of the JSON (summaries only).
    """
    from startrack.app.evaluate.figures import write_figures
    from startrack.io_util import atomic_write_json, atomic_write_text, to_jsonable

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"-o {out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    fig_dir = out / figures_subdir if figures_subdir else out
    names = write_figures(result, fig_dir) if figures else []
    prefix = (figures_subdir.rstrip("/") + "/") if figures_subdir else ""
    machine = machine_description()
    code = result.code or code_version()
    md = results_markdown(result, command, prefix, machine, names, code)
    payload = {
        "command": command,
        "machine": machine,
        "code": code,
        "config": asdict(result.config),
        "tests": result.tests,
        "workers": result.workers,
        "wall_s": result.wall_s,
        "code_changed": result.code_changed,
        "peers": result.peers,
        "summary": result.summary,
        "figures": [dict(f, file=prefix + f["file"]) for f in names],
    }
    if with_records:
        payload["records"] = result.records
    if result.config.false_fields:
        payload["false_match"] = false_match_block(result, with_records)
    atomic_write_json(out / "results.json", to_jsonable(payload))
    atomic_write_text(out / "results.md", md)
    return {
        "markdown": out / "results.md",
        "json": out / "results.json",
        "figures": [fig_dir / f["file"] for f in names],
    }
