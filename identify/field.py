"""A catalogue cut to a cone around one frame's boresight, so that per-frame look-ups skip the rest of the sky.

After the chain found an answer, the extension, the audit and the false-match test ask many times
which catalogue stars an attitude puts on the imager (:func:`startrack.camera.stars_in_view`),
each time over the whole catalogue. :func:`field_catalog` keeps the stars within a cone a few
degrees wider than the field of view, once per frame, and :func:`stars_in_view_field` answers the
same question from them: exactly the rows of the whole catalogue that ``stars_in_view`` returns,
as long as the cone covers the one ``stars_in_view`` itself cuts (else it asks the whole catalogue).
See docs/architecture.md ("Identification").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from startrack.camera import Camera, stars_in_view
from startrack.catalog import Catalog


@dataclass(frozen=True)
class FieldCatalog:
    """The stars of ``catalog`` within ``radius_rad`` of ``axis_icrs``.

    Attributes
    ----------
    catalog : Catalog
        The whole catalogue (rows refer to it).
    rows : (M,) int64
        Its rows within the cone, ascending.
    vectors_icrs : (M, 3)
        Their ICRS unit vectors.
    axis_icrs : (3,)
        The cone's axis (ICRS unit vector).
    radius_rad : float
        The cone's half angle, rad.
    """

    catalog: Catalog
    rows: np.ndarray
    vectors_icrs: np.ndarray
    axis_icrs: np.ndarray
    radius_rad: float


def _view_cone_rad(camera: Camera) -> float:
    """Half angle (rad) of the cone :func:`startrack.camera.stars_in_view` cuts before projecting (its formula)."""
    return _view_cone_of(camera.width_px, camera.height_px, camera.cx_px, camera.cy_px, camera.focal_length_px)


@lru_cache(maxsize=256)
def _view_cone_of(width_px: int, height_px: int, cx_px: float, cy_px: float, focal_length_px: float) -> float:
    """:func:`_view_cone_rad` of a camera's size, principal point and focal length (a frame asks ~5 times for
    the same few cameras: the nominal one and its in-frame fits)."""
    cx0, cy0 = (width_px - 1) / 2.0, (height_px - 1) / 2.0  # Camera.center_px
    half_diag = np.hypot(width_px, height_px) / 2 + abs(cx_px - cx0) + abs(cy_px - cy0)
    return float(min(np.arctan(half_diag / focal_length_px) * 1.5 + 0.02, np.pi / 2 - 1e-6))


def field_catalog(catalog: Catalog, R_cam_icrs, camera: Camera, margin_deg: float = 5.0) -> FieldCatalog:
    """The stars of ``catalog`` within ``margin_deg`` beyond the view cone of ``camera`` at ``R_cam_icrs``.

    Parameters
    ----------
    catalog : Catalog
    R_cam_icrs : (3, 3)
        The attitude the cone is centred on (its boresight, row 2).
    camera : Camera
        The camera whose view cone (:func:`startrack.camera.stars_in_view`'s) is widened.
    margin_deg : float
        How far (deg) the attitude and the camera may move later before the cone stops covering
        the view (then :func:`stars_in_view_field` asks the whole catalogue).

    Returns
    -------
    FieldCatalog
    """
    axis = np.array(np.asarray(R_cam_icrs, float)[2], float)
    axis /= math.sqrt(axis.dot(axis))  # np.linalg.norm's operations
    radius = min(_view_cone_rad(camera) + np.radians(margin_deg), np.pi)
    from startrack.identify.extend_kernels import _cone_rows

    # by components (compiled: one pass, no temporaries): a threaded BLAS product waits for its threads on a
    # busy machine
    V = np.ascontiguousarray(catalog.vectors_icrs, float)
    rows = np.empty(V.shape[0], np.int64)
    rows = rows[: _cone_rows(V, axis, float(np.cos(radius)), rows)]
    return FieldCatalog(catalog, rows, V[rows], axis, float(radius))


def covers(field: FieldCatalog, R_cam_icrs, camera: Camera, slack_rad: float = 1e-6) -> bool:
    """True when ``field``'s cone holds every star ``stars_in_view`` would consider at ``R_cam_icrs``."""
    room = field.radius_rad - _view_cone_rad(camera) - slack_rad  # how far the boresight may be off the axis
    if room < 0:
        return False
    b = np.asarray(R_cam_icrs, float)[2]
    return float(b @ field.axis_icrs) >= float(np.cos(room)) * float(np.sqrt(b @ b))


def stars_in_view_field(field: FieldCatalog | Catalog, R_cam_icrs, camera: Camera, margin_px: float = 0.0):
    """:func:`startrack.camera.stars_in_view` of ``field.catalog``, from the cone's stars when it covers the view.

    ``field`` may also be a whole :class:`~startrack.catalog.Catalog` (then this is ``stars_in_view``).
    Returns ``(rows, v_cam, px)`` as ``stars_in_view`` does: rows of the whole catalogue, ascending,
    their camera-frame unit vectors and pixels.
    """
    if isinstance(field, Catalog):
        return stars_in_view(field, R_cam_icrs, camera, margin_px)
    if not covers(field, R_cam_icrs, camera):
        return stars_in_view(field.catalog, R_cam_icrs, camera, margin_px)
    R = np.asarray(R_cam_icrs, float)
    if camera.is_pinhole:
        return _in_view_pinhole(field, R, camera, margin_px)
    v = field.vectors_icrs @ R.T
    sel = np.flatnonzero(v[:, 2] > np.cos(_view_cone_rad(camera)))
    px = camera.project(v[sel])
    x, y = px[:, 0], px[:, 1]  # camera.in_image's test (the pixels are finite: every star is in front)
    lo, right, bottom = -0.5 + margin_px, camera.width_px - 0.5 - margin_px, camera.height_px - 0.5 - margin_px
    inside = (x >= lo) & (x <= right) & (y >= lo) & (y <= bottom)
    return field.rows[sel[inside]], v[sel[inside]], px[inside]


def _in_view_pinhole(field: FieldCatalog, R, camera: Camera, margin_px: float):
    """:func:`stars_in_view_field` for a pinhole camera, compiled
    (:func:`startrack.identify.extend_kernels._in_view_pinhole_v`: the same test and projection, by components)."""
    from startrack.identify.extend_kernels import _in_view_pinhole_v

    m = field.rows.size
    idx, v, px = np.empty(m, np.int64), np.empty((m, 3)), np.empty((m, 2))
    box = np.array([-0.5 + margin_px, camera.width_px - 0.5 - margin_px, camera.height_px - 0.5 - margin_px])
    k = _in_view_pinhole_v(
        field.vectors_icrs,
        np.ascontiguousarray(R),
        np.array(camera.intrinsics[:4], float),
        float(np.cos(_view_cone_rad(camera))),
        box,
        idx,
        v,
        px,
    )
    return field.rows[idx[:k]], v[:k], px[:k]


__all__ = ["FieldCatalog", "field_catalog", "covers", "stars_in_view_field"]
