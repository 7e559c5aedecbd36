"""Camera.project's and Camera.unproject's pinhole fast paths (numpy, no mrcal call) against mrcal, bit for bit."""

import numpy as np
import pytest

from startrack.camera import Camera
from startrack.mrcal_import import mrcal


@pytest.mark.parametrize("intr", [(3127.3456, 3131.123, 521.77, 498.31), (800.0, 800.0, 511.5, 511.5)])
def test_pinhole_project_is_mrcal_bit_for_bit(intr):
    cam = Camera("LENSMODEL_PINHOLE", np.array(intr), 1024, 1024)
    rng = np.random.default_rng(0)
    v = rng.normal(size=(5000, 3))
    v[:3, 2] = 0.0
    v[3] = np.nan
    q = cam.project(v)
    ref = np.array(mrcal.project(np.ascontiguousarray(v), cam.lensmodel, np.array(cam.intrinsics)))
    ref[v[:, 2] <= 0] = np.nan
    assert np.array_equal(q, ref, equal_nan=True)
    assert np.all(np.isnan(q[v[:, 2] <= 0]))
    assert cam.project(v[5]).shape == (2,)
    assert cam.project(v[6:12].reshape(2, 3, 3)).shape == (2, 3, 2)
    with pytest.raises(ValueError, match="shape"):
        cam.project(v[:, :2])


@pytest.mark.parametrize("intr", [(3127.3456, 3131.123, 521.77, 498.31), (800.0, 800.0, 511.5, 511.5)])
def test_pinhole_unproject_is_mrcal_bit_for_bit_and_round_trips(intr):
    cam = Camera("LENSMODEL_PINHOLE", np.array(intr), 1024, 1024)
    rng = np.random.default_rng(1)
    q = rng.uniform(-200.0, 1200.0, size=(5000, 2))
    q[0] = np.nan
    v = cam.unproject(q)
    ref = mrcal.unproject(np.ascontiguousarray(q), cam.lensmodel, np.array(cam.intrinsics), normalize=True)
    assert np.array_equal(v, ref, equal_nan=True)
    assert np.allclose(np.linalg.norm(v[1:], axis=1), 1.0, atol=1e-15)
    assert np.max(np.abs(cam.project(v[1:]) - q[1:])) < 1e-9  # px
    assert cam.unproject(q[2]).shape == (3,)
    assert cam.unproject(np.zeros((0, 2))).shape == (0, 3)
