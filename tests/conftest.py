"""Fixtures shared by the test modules: the paper's camera and scene, and the real-frame folder; the
order of the tests and the guard that keeps the test process on the ahead-of-time kernel build."""

import os
import warnings
from pathlib import Path

import pytest

from startrack import compiled
from startrack.camera import Camera


def pytest_collection_modifyitems(config, items):
    """Tests marked ``jit`` run last: they switch the process to numba for good (every kernel compiled on
    first use from then on, seconds each on a cold numba cache), and every other test should run the built
    kernels, as a user's process does."""
    items.sort(key=lambda item: item.get_closest_marker("jit") is not None)  # stable: the order otherwise kept


@pytest.fixture(autouse=True)
def _stays_on_the_kernel_build(request):
    """A test not marked ``jit`` that switches a process running the ahead-of-time build over to numba is named
    in a warning (the run's warnings summary): it met an argument type the build lacks, and every later test
    compiles its kernels on first use. Extend ``startrack.app.kernels.workload`` for it (or mark it ``jit``).
    A warning, not a failure: a build holds the types of its workload, and types differ between numpy versions."""
    before = compiled._JIT_ON
    yield
    if not before and compiled._JIT_ON and compiled._AOT and request.node.get_closest_marker("jit") is None:
        warnings.warn(
            pytest.PytestWarning(
                f"{request.node.nodeid} switched the test process from the ahead-of-time kernel build to numba "
                "(a kernel met argument types the build lacks): extend startrack.app.kernels.workload"
            ),
            stacklevel=1,
        )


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
