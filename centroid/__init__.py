"""startrack.centroid: star detection and sub-pixel centroids.

``extract_centroids(image, ...) -> CentroidResult`` is the entry point (see
:mod:`startrack.centroid.extract`); pixel convention of docs/architecture.md: x the
column, y the row, (0, 0) the centre of the top-left pixel.
"""

from startrack.centroid.background import BackgroundMap, estimate_background
from startrack.centroid.extract import REFINE_MODES, CentroidFlag, CentroidResult, RejectReason, extract_centroids

__all__ = [
    "extract_centroids",
    "CentroidResult",
    "CentroidFlag",
    "RejectReason",
    "REFINE_MODES",
    "BackgroundMap",
    "estimate_background",
]
