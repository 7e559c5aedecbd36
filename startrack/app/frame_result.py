"""What the identification service returns for a frame, and what it reads one from.

:class:`FrameResult`: everything known about one identified (or not) frame; :class:`LoadedFrame`: an
image file read for :meth:`startrack.app.solver.Solver.identify_image`. Both are re-exported by
:mod:`startrack.app.solver`. See docs/architecture.md ("Data flow").
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from startrack.camera import Camera
from startrack.catalog import Catalog


@dataclass
class FrameResult:
    """Everything known about one identified (or not) frame."""

    name: str
    x_px: np.ndarray
    y_px: np.ndarray
    flux: np.ndarray
    identification: object  # startrack.identify.result.Identification or None
    catalog: Catalog
    camera: Camera
    centroids: object | None = None  # startrack.centroid result when from an image
    timings_ms: dict = field(default_factory=dict)
    error: str = ""
    image: np.ndarray | None = None  # kept only when asked (for logging)
    obstime_utc: str | None = None
    velocity_kms: np.ndarray | None = None  # the observer velocity aberration was corrected for (ICRS, km/s)
    marginal_over: dict | None = None  # the camera terms' 1σ the attitude σ is marginal over (Solver.marginal_over)

    @property
    def ok(self) -> bool:
        return self.identification is not None and self.identification.ok

    @property
    def solved_camera(self) -> Camera:
        """The camera the attitude refers to: ``camera``, or its in-frame fit when one was made."""
        if self.identification is None:
            return self.camera
        return self.identification.camera_for(self.camera)

    def matched(self):
        """(px (M, 2), r_icrs (M, 3), hip (M,)) of the identified stars; ``r_icrs`` are the apparent
        (aberrated) directions when the frame was corrected for aberration."""
        hip = self.identification.hip
        sel = hip >= 0
        rows = self.catalog.rows_of(hip[sel])
        px = np.column_stack([self.x_px[sel], self.y_px[sel]])
        r = self.catalog.vectors_icrs[rows]
        if self.velocity_kms is not None:
            from startrack.aberration import aberrate

            r = aberrate(r, self.velocity_kms)
        return px, r, hip[sel]


@dataclass(frozen=True)
class LoadedFrame:
    """An image file read for :meth:`startrack.app.solver.Solver.identify_image` (by
    :meth:`~startrack.app.solver.Solver.read_frame`, possibly in
    another thread while the previous frame is identified: :mod:`startrack.app.prefetch`).

    Attributes
    ----------
    pixels : (H, W) float32
        The grey pixels (ADU), checked against the camera's size.
    name : str
        The frame's name (its path unless given).
    read_ms : float
        Milliseconds the file read and decode took (``timings_ms["read"]``).
    obstime_utc : str or None
        The time the file records (when the solver's config reads image times), else None.
    """

    pixels: np.ndarray
    name: str
    read_ms: float
    obstime_utc: str | None = None


__all__ = ["FrameResult", "LoadedFrame"]
