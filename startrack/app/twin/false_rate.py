"""The false detections a camera twin gives on its own: its noise peaks and hot pixels, with no false star drawn.

A real frame's false detections (unidentified, away from every catalogue star to the render limit,
:mod:`startrack.app.twin.measure`) are its noise peaks, hot pixels and other sources together. The twin
renders noise and hot pixels of its own, whose peaks the centroider detects as well (feb16: 26–50 a frame,
where the real frames have ~31 false detections in all), so drawing each frame's real count of false stars
on top counts them twice. :func:`twin_false_detections` renders each identified frame's twin (at its
attitude, exposure, sky, trail and zero-point scale) with ``[false_stars] max_count`` 0 and counts its
detections farther than the real frame's radius from every rendered catalogue star; the fit then draws
the difference (:attr:`startrack.app.twin.measure.FrameMeasurement.false_stars_drawn`).
"""

from __future__ import annotations

import numpy as np

from startrack.app.twin.matching import twin_renders
from startrack.app.twin.measure import away_from_stars, false_radius_px


def false_count(x_px, y_px, star_xy_px, radius_px: float) -> int:
    """Detections at (x, y) (px) farther than ``radius_px`` from every star of ``star_xy_px`` (S, 2)
    (:func:`startrack.app.twin.measure.away_from_stars`)."""
    return int(np.count_nonzero(away_from_stars(x_px, y_px, star_xy_px, radius_px)))


def twin_false_detections(
    scene_path, ident, exposures_s, skies_e_per_s=None, rates_deg_per_s=None, scales=None
) -> list[int] | None:
    """Per identified frame of ``ident``, the false detections of its twin rendered with no false star (module
    docstring); None when the scene cannot be rendered."""
    from startrack.app.truth import truth_stars
    from startrack.centroid import extract_centroids

    idx = list(range(len(ident)))
    frames = twin_renders(
        scene_path,
        idx,
        exposures_s,
        skies_e_per_s,
        rates_deg_per_s,
        scales=scales,
        false_stars={"max_count": 0},
    )
    if frames is None:
        return None
    out = []
    for f, fr in zip(ident, frames):
        c = extract_centroids(fr.image)
        xy, _ = truth_stars(fr.truth)
        out.append(false_count(c.x, c.y, xy, false_radius_px(getattr(f, "camera_rms_px", np.nan))))
    return out


__all__ = ["false_count", "twin_false_detections"]
