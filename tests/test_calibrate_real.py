"""`startrack calibrate` on openstartracker's feb16 frames (../shared/real): the calibrated camera identifies
the frames no worse than the nominal one (issue 15: it used to report Pyramid 4/6 -> 0/6).

Set STARTRACK_REAL_DATA to the folder (``.ci/run`` does); without it the test is skipped. The truth here is
the nominal camera's own pass with the same options: the calibrated camera must identify at least as many
frames with Pyramid and with the default method, with no larger reprojection RMS on the common stars.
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
    REAL is None or not (REAL / "openstartracker" / "feb16").is_dir(),
    reason="real frames not available: set STARTRACK_REAL_DATA to ../shared/real (.ci/run does)",
)


def test_feb16_calibration_is_not_worse(tmp_path):
    nominal = tmp_path / "nominal.cameramodel"
    with redirect_stdout(io.StringIO()):
        assert main(["camera", "--pixscale-arcsec", "34.3", "--size", "1392x1040", "-o", str(nominal)]) == 0
    out, rep = tmp_path / "cal.cameramodel", tmp_path / "report.json"
    argv = ["calibrate", str(REAL / "openstartracker" / "feb16"), "--camera", str(nominal), "-o", str(out), "-q"]
    assert main(argv) == 0 and out.is_file()
    report = json.loads(rep.read_text())
    re = report["reidentification"]
    assert re["worse"] is False and re["reasons"] == []
    counts = {(p["camera"], p["method"]): p["identified"] for p in re["passes"]}
    assert counts[("nominal", "pyramid")] >= 4  # at the σ ladder's 5× step: the trailed stars scatter ~2.4 px
    for method in ("pyramid", "auto"):
        assert counts[("calibrated", method)] >= counts[("nominal", method)]
    assert counts[("calibrated", "auto")] == 6
    assert re["common_stars"] >= 150 and re["rms_calibrated_px"] <= re["rms_nominal_px"]
    assert report["identified_after"]["pyramid"] == counts[("calibrated", "pyramid")]
