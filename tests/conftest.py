"""Fixtures shared by the test modules: the paper's camera and scene, and the real-frame folder."""

import os
from pathlib import Path

import pytest

from startrack.camera import Camera

#: the paper's Table 2 camera: 1024 × 1024 px, f = 50.47 mm at 0.018 mm pitch
PAPER_FOCAL_PX = 2803.9
PAPER_SIZE_PX = 1024


@pytest.fixture(scope="session")
def paper_camera() -> Camera:
    """The paper's nominal camera (pinhole, principal point at the imager centre)."""
    return Camera.pinhole(PAPER_FOCAL_PX, PAPER_SIZE_PX, PAPER_SIZE_PX)


@pytest.fixture(scope="session")
def paper_scene():
    """A loader of the packaged paper scenes: ``paper_scene(1)`` is Test 1."""
    from startrack.scene import load_scene

    def load(test: int = 1):
        return load_scene(f"paper/test{int(test)}")

    return load


@pytest.fixture(scope="session")
def real_data() -> Path:
    """The folder of real frames (``STARTRACK_REAL_DATA``, set by ``.ci/run``); skips without it."""
    d = os.environ.get("STARTRACK_REAL_DATA")
    if not d:
        pytest.skip("STARTRACK_REAL_DATA is not set (path of ../shared/real)")
    path = Path(d)
    if not path.is_dir():
        pytest.skip(f"STARTRACK_REAL_DATA={d} is not a folder")
    return path
