"""fit-scene on real frames (../shared/real, issue 19): the ESA tetra3 frames' twin against the frames.

Set STARTRACK_REAL_DATA to the folder (``.ci/run`` does); without it the test is skipped. The
nominal camera from the datasheet (``startrack camera``) is used as the camera (the solver's
in-frame fit absorbs its 1 % focal error); the twin, replayed at the frames' attitudes, must meet
issue 19's targets in the median over the eight pairs (background within 10 %, PSF σ 10 %, noise
20 %, detections and identified stars 25 %, zero point 0.1 mag) with photon transfer measured.
"""

from __future__ import annotations

import io
import json
import os
from contextlib import redirect_stdout
from pathlib import Path

import pytest

from startrack.cli import main

_ENV = os.environ.get("STARTRACK_REAL_DATA")
REAL = Path(_ENV) if _ENV else None
pytestmark = pytest.mark.skipif(
    REAL is None or not (REAL / "esa_tetra3").is_dir(),
    reason="real frames not available: set STARTRACK_REAL_DATA to ../shared/real (.ci/run does)",
)


def _cli(argv) -> int:
    with redirect_stdout(io.StringIO()):
        return main([str(a) for a in argv])


def test_esa_twin_meets_the_targets(tmp_path):
    cam = tmp_path / "nominal.cameramodel"
    assert _cli(["camera", "--focal-mm", "35", "--pixel-um", "6.9", "--size", "1024x768", "-o", cam]) == 0
    out = tmp_path / "esa.toml"
    rc = _cli(["fit-scene", REAL / "esa_tetra3", "-o", out, "--camera", cam, "--report", tmp_path / "esa.md", "-q"])
    assert rc == 0
    rep = json.loads((tmp_path / "esa.fit.json").read_text())
    assert rep["sensor_mode"] == "photon-transfer"
    assert rep["estimates"]["sensor.gain_e_per_adu"]["status"] == "measured"
    assert sum(f["identified"] for f in rep["frames"]) == 8
    summary = rep["comparison"]["summary"]
    assert all(s["met"] for s in summary.values()), summary
