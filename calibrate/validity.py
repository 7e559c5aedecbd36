"""Where the calibrated intrinsics can be trusted: projection σ over the imager and mrcal's valid-intrinsics region.

mrcal computes a model's ``valid_intrinsics_region`` from its own optimisation inputs
(chessboard observations and their geometry), which a star calibration does not have. Here the
region is computed from the calibration's own covariance of the free intrinsics: the projection
of a fixed camera-frame direction moves with the intrinsics by ``G_p δp`` (mrcal's
``dq/dintrinsics``), less what a common rotation of the camera absorbs (the attitude is always
re-fitted to the stars, so a rotation-like change of the intrinsics is no error); the 1σ of the
remaining motion in its worst direction, ``σ_q``, is evaluated on a grid over the imager, and the
region is the contour ``σ_q = threshold_px`` around the part of the imager where it stays below.

Pixels follow docs/architecture.md ((x, y), x right, y down, (0, 0) the centre of the top-left
pixel).
"""

from __future__ import annotations

import mrcal
import numpy as np

from startrack.calibrate.model import IntrinsicsLayout, distortion_names, project_with_gradients
from startrack.camera import Camera
from startrack.geometry import skew


def layout_of(result) -> IntrinsicsLayout:
    """The :class:`IntrinsicsLayout` of a :class:`~startrack.calibrate.result.CalibrationResult`'s free terms."""
    cam = result.camera
    names = tuple(result.param_names)
    dist = distortion_names(cam.lensmodel)
    return IntrinsicsLayout(
        cam.lensmodel, "fx" in names, "cx" in names, cam.fy_px / cam.fx_px, bool(dist) and dist[0] in names
    )


def grid_px(camera: Camera, nx: int = 32, ny: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Grid node coordinates over the imager, edge to edge: x (nx,) and y (ny,) in px."""
    if nx < 2:
        raise ValueError(f"nx must be >= 2, got {nx}")
    ny = ny or max(2, int(round(nx * camera.height_px / camera.width_px)))
    return (np.linspace(-0.5, camera.width_px - 0.5, nx), np.linspace(-0.5, camera.height_px - 0.5, ny))


def projection_sigma_px(camera: Camera, layout: IntrinsicsLayout, covariance, q_px) -> np.ndarray:
    """Worst-direction 1σ (px) of the projection at pixels ``q_px`` from the intrinsics' covariance.

    Parameters
    ----------
    camera : Camera
        The calibrated camera (gradients are taken there).
    layout : IntrinsicsLayout
        Which intrinsics are free (the order of ``covariance``).
    covariance : (P, P)
        Covariance of the free intrinsics (px² for f, cx, cy).
    q_px : (M, 2)
        Pixels where σ is wanted (M >= 2, spread over the imager: the rotation absorbed is the
        one that best fits the change of all of them).

    Returns
    -------
    (M,) ndarray
        ``sqrt`` of the largest eigenvalue of each pixel's 2×2 projection covariance, px (inf where
        the covariance is not finite).
    """
    C = np.asarray(covariance, float)
    q = np.asarray(q_px, float).reshape(-1, 2)
    if C.shape != (layout.size, layout.size):
        raise ValueError(f"covariance must be ({layout.size}, {layout.size}) for {layout.names}, got {C.shape}")
    if not np.all(np.isfinite(C)):
        return np.full(q.shape[0], np.inf)
    v = camera.unproject(q)
    _, dq_dv, dq_di = project_with_gradients(camera.lensmodel, np.asarray(camera.intrinsics, float), v)
    Gp = layout.reduce_gradient(dq_di).reshape(-1, layout.size)  # (2M, P)
    Gw = (dq_dv @ -skew(v)).reshape(-1, 3)  # (2M, 3): d q / d small rotation
    A = Gp - Gw @ np.linalg.lstsq(Gw, Gp, rcond=None)[0]  # motion no rotation absorbs
    A = A.reshape(-1, 2, layout.size)
    cov_q = np.einsum("mip,pq,mjq->mij", A, C, A)
    ev = np.linalg.eigvalsh(0.5 * (cov_q + np.swapaxes(cov_q, 1, 2)))
    return np.sqrt(np.clip(ev[:, -1], 0, None))


def sigma_map_px(result, nx: int = 32, ny: int | None = None):
    """Projection σ (px) over a grid of the imager: x (nx,), y (ny,), σ (ny, nx)."""
    cam = result.camera
    xs, ys = grid_px(cam, nx, ny)
    X, Y = np.meshgrid(xs, ys)
    sig = projection_sigma_px(cam, layout_of(result), result.covariance, np.stack([X.ravel(), Y.ravel()], 1))
    return xs, ys, sig.reshape(X.shape)


def valid_intrinsics_region(result, threshold_px: float = 1.0, nx: int = 32) -> np.ndarray:
    """The region where the projection σ stays below ``threshold_px``, as mrcal's closed polygon (N, 2), px.

    The imager's outline when σ is below the threshold everywhere; ``(0, 2)`` (mrcal: valid nowhere)
    when it is nowhere below; else the largest contour of σ = threshold around low σ (from
    ``skimage.measure.find_contours``), first point repeated last.
    """
    if not threshold_px > 0:
        raise ValueError(f"threshold_px must be > 0, got {threshold_px}")
    xs, ys, sig = sigma_map_px(result, nx)
    if np.all(sig < threshold_px):
        x0, x1, y0, y1 = xs[0], xs[-1], ys[0], ys[-1]
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]])
    if not np.any(sig < threshold_px):
        return np.zeros((0, 2))
    from skimage.measure import find_contours

    big = np.where(np.isfinite(sig), sig, 1e30)
    padded = np.pad(big, 1, constant_values=max(float(big.max()), threshold_px) * 10.0)
    contours = [c for c in find_contours(padded, threshold_px) if len(c) >= 4]
    best = max(contours, key=_area)
    # padded (row, col) index → px, clipped to the imager's outline
    col = np.clip(best[:, 1] - 1, 0, xs.size - 1)
    row = np.clip(best[:, 0] - 1, 0, ys.size - 1)
    poly = np.stack([np.interp(col, np.arange(xs.size), xs), np.interp(row, np.arange(ys.size), ys)], 1)
    return np.asarray(mrcal.close_contour(poly), float)


def _area(c) -> float:
    """Absolute area of a polygon (shoelace)."""
    x, y = c[:, 1], c[:, 0]
    return float(abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1))) / 2)


def write_cameramodel(camera: Camera, path, note: str | None = None, valid_region_px=None) -> None:
    """Write ``camera`` as an mrcal ``.cameramodel`` atomically, with a note and a valid-intrinsics region.

    ``valid_region_px`` is an (N, 2) closed polygon (N >= 4) or ``(0, 2)`` (valid nowhere) in px, or None.
    """
    from startrack.io_util import atomic_path

    region = None if valid_region_px is None else np.asarray(valid_region_px, float).reshape(-1, 2)
    m = mrcal.cameramodel(
        intrinsics=(camera.lensmodel, np.array(camera.intrinsics, float)),
        imagersize=np.array([camera.width_px, camera.height_px]),
        extrinsics_rt_fromref=np.zeros(6),
        valid_intrinsics_region=region,
    )
    with atomic_path(path, suffix=".cameramodel") as tmp:
        m.write(str(tmp), note=note)
