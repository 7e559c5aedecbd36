"""Compiled pinhole projection and unprojection (:meth:`startrack.camera.Camera.project`, ``unproject``).

mrcal's operations in mrcal's order, so the same bits (tests/test_camera_pinhole_fast.py checks them
against mrcal), without the ~10 µs of array calls a numpy version of a few dozen points costs (several a
frame; the extension's compiled pass unprojects with the same kernel).
"""

from __future__ import annotations

import numpy as np

from startrack.compiled import njit


@njit(cache=True, nogil=True)
def project_pinhole(v, intr, q_out):
    """Pixels (N, 2) of camera vectors ``v`` (N, 3) through a pinhole ``intr`` = (fx, fy, cx, cy) into ``q_out``:
    ``x · (1/z) · fx + cx`` (mrcal's order of operations), NaN where ``z`` is not > 0 (behind the camera)."""
    for i in range(v.shape[0]):
        z = v[i, 2]
        if z > 0:
            inv_z = 1.0 / z
            q_out[i, 0] = v[i, 0] * inv_z * intr[0] + intr[2]
            q_out[i, 1] = v[i, 1] * inv_z * intr[1] + intr[3]
        else:
            q_out[i, 0] = np.nan
            q_out[i, 1] = np.nan


@njit(cache=True, nogil=True)
def unproject_pinhole(q, intr, v_out):
    """Unit camera vectors (N, 3) of pixels ``q`` (N, 2) through a pinhole ``intr`` = (fx, fy, cx, cy) into
    ``v_out``: mrcal's normalised unprojection ``((x - cx)/fx, (y - cy)/fy, 1) / sqrt(u² + v² + 1)``."""
    for i in range(q.shape[0]):
        u = (q[i, 0] - intr[2]) / intr[0]
        w = (q[i, 1] - intr[3]) / intr[1]
        n = np.sqrt(u * u + w * w + 1.0)
        v_out[i, 0] = u / n
        v_out[i, 1] = w / n
        v_out[i, 2] = 1.0 / n


__all__ = ["project_pinhole", "unproject_pinhole"]
