"""Options of identification (:class:`SolverConfig`) and the defaults that depend on the camera.

:class:`startrack.app.solver.Solver` takes a config; see docs/architecture.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from startrack.camera import Camera
from startrack.catalog import raw_magnitudes

METHODS = ("auto", "pyramid", "ndsia")


def default_mag_limit(camera: Camera, stars_per_fov: float = 22.0, lo: float = 4.0, hi: float = 8.0) -> float:
    """Faintest Hp magnitude for which the field of view holds ``stars_per_fov`` catalogue stars on average.

    The identification databases use stars down to this limit. Clipped to ``[lo, hi]``
    and rounded to 0.05 mag.
    """
    fov = camera.fov_deg()
    solid_sr = np.radians(fov["horizontal"]) * np.radians(fov["vertical"])
    n_sky = stars_per_fov * 4 * np.pi / solid_sr
    mags = raw_magnitudes()
    k = int(min(n_sky, mags.size - 1))
    mag = np.partition(mags, k)[k]  # element k of the sorted magnitudes, without sorting them all
    return round(float(np.clip(np.round(mag / 0.05) * 0.05, lo, hi)), 2)


def default_sigma_arcsec(camera: Camera, centroid_error_px: float = 0.25) -> float:
    """A default 1σ direction error for range searches: ``centroid_error_px`` at the camera's plate scale."""
    return float(max(1.0, centroid_error_px * camera.pixel_scale_arcsec()))


@dataclass
class SolverConfig:
    """Options of identification.

    Attributes
    ----------
    method : str
        ``"auto"`` (Pyramid, then NDSIA when Pyramid fails), ``"pyramid"`` or ``"ndsia"``.
    sigma_arcsec : float or None
        1σ direction error assumed by the range searches; default from the plate scale.
    n_sigma : float
        Range-search half width in σ: ε = ``n_sigma`` · σ (the paper: 3; a scene's
        ``[identify] epsilon_factor``), also the extension's match tolerance.
    mag_limit : float or None
        Catalogue magnitude limit of the Pyramid database; default: ~22 stars per FOV.
    nd_mag_limit : float or None
        Magnitude limit of the non-dimensional (triangle) database; default ``mag_limit``
        when that is given, else ~12 stars per FOV (the database grows with its square).
    max_stars : int
        Brightest centroids passed to identification.
    improved : bool
        The "beyond the paper" chain: NDSIA with per-triangle tolerances and hypotheses
        verified on the frame, then an in-frame camera fit and Pyramid again. False: the
        paper's NDSIA (ε = 3σ, unique triangles).
    focal_uncertainty : float or None
        1σ (fraction) of the true focal length about the camera's: NDSIA's search width, the final
        fit's prior and what the attitude σ is marginal over. None: 3 % for the searches and the
        model choice, and for the σ the camera model's stated one
        (:func:`startrack.camera_uncertainty.default_focal_uncertainty`: a ``startrack calibrate``
        note's σ_f/f, at least 1e-4; 3 % when it states none).
    oa_uncertainty_px : float or None
        1σ (px) of the optical axis about the camera's, the same three uses. None: 3 % of half the
        imager's larger side for the searches and the model choice, and for the σ
        :func:`startrack.camera_uncertainty.default_oa_uncertainty_px` (the calibrated σ of cx, cy,
        at least 1e-4 of f; else that 3 % rule).
    epoch_jyear : float
        Epoch of the catalogue positions.
    extend : bool
        After identification, match every other centroid to the catalogue star
        predicted at its position with the solved attitude (and fitted camera).
    extend_mag : float
        That matching uses stars down to ``mag_limit + extend_mag``.
    sigma_ladder : tuple of float
        With the default σ, a failed frame is tried again with σ times each factor.
    time_budget_ms : float or None
        Wall-time limit of the improved NDSIA per attempt (None: none, so that results
        never depend on the machine's load, as ``startrack evaluate`` needs).
    max_false_match_probability : float
        An answer is accepted only when a random field would match as well with at most
        this probability, the hypotheses tried included (:mod:`startrack.identify.acceptance`).
    obstime_utc : str or None
        Observation time (ISO 8601, UTC) for stellar aberration: the final fit compares the
        stars with their apparent directions for the observer's velocity (Earth's at that
        time plus ``velocity_kms``); None: the image's own time when it has one
        (``image_time``), else no aberration.
    velocity_kms : (3,) or None
        The observer's velocity relative to Earth (a spacecraft's orbit), GCRS axes, km/s;
        without any time it is taken as the whole observer velocity.
    image_time : bool
        Read a frame's time from FITS ``DATE-OBS`` or EXIF when ``obstime_utc`` is None.
    acceptance : bool
        Apply the false-match test (True for every answer startrack gives; ``startrack
        evaluate`` turns it off only to reproduce the paper's algorithms as specified).
    carry_camera : bool
        Frames of one camera, in turn: the camera the last accepted answer fitted (its focal length and
        principal point) is tried first on the next frame, by Pyramid with the stars re-read through it
        (:func:`startrack.identify.chain.identify_chain`'s ``carried_fit``; the hypotheses it tries count
        in the false-match test). A drifted camera then costs NDSIA and the refit on its first frame only.
        An answer then depends on the frames before it (their order, and which worker had them).
    max_triangles : float
        Cap on the triangle database (memory: ~60 bytes a triangle with its k-vector); the
        magnitude limit of that database is lowered (with a message) to stay under it.
    """

    method: str = "auto"
    sigma_arcsec: float | None = None
    n_sigma: float = 3.0
    mag_limit: float | None = None
    nd_mag_limit: float | None = None
    max_stars: int = 30
    improved: bool = True
    focal_uncertainty: float | None = None
    oa_uncertainty_px: float | None = None
    epoch_jyear: float = 2025.0
    extend: bool = True
    extend_mag: float = 1.0
    sigma_ladder: tuple = (1.0, 5.0)
    max_triangles: float = 8e6
    time_budget_ms: float | None = 3000.0
    max_false_match_probability: float = 1e-8
    acceptance: bool = True
    obstime_utc: str | None = None
    velocity_kms: tuple | None = None
    image_time: bool = True
    carry_camera: bool = False

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if not (np.isfinite(self.n_sigma) and self.n_sigma > 0):
            raise ValueError(f"n_sigma must be > 0, got {self.n_sigma}")
        if self.sigma_arcsec is not None and not self.sigma_arcsec > 0:
            raise ValueError(f"sigma_arcsec must be > 0, got {self.sigma_arcsec}")
        if self.focal_uncertainty is not None and not 0 <= self.focal_uncertainty < 0.5:
            raise ValueError(f"focal_uncertainty must be a fraction in [0, 0.5), got {self.focal_uncertainty}")
        if self.oa_uncertainty_px is not None and self.oa_uncertainty_px < 0:
            raise ValueError(f"oa_uncertainty_px must be >= 0, got {self.oa_uncertainty_px}")
        if self.obstime_utc is not None:
            from startrack.aberration import format_obstime, parse_obstime

            self.obstime_utc = format_obstime(parse_obstime(self.obstime_utc))
        if self.velocity_kms is not None:
            v = np.asarray(self.velocity_kms, float)
            if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) >= 299792.458:
                raise ValueError(f"velocity_kms must be 3 finite numbers (km/s, below c), got {self.velocity_kms!r}")
            self.velocity_kms = tuple(float(x) for x in v)
        if not 0 < self.max_false_match_probability < 1:
            raise ValueError(f"max_false_match_probability must be in (0, 1), got {self.max_false_match_probability}")
        if self.max_stars < 3:
            raise ValueError(f"max_stars must be >= 3, got {self.max_stars}")


def sigma_source(configured, stated: bool) -> str:
    """Where a camera term's 1σ came from: the config, the camera model's note, or the 3 % rule."""
    if configured is not None:
        return "config"
    return "camera model" if stated else "3 % rule"


__all__ = ["METHODS", "SolverConfig", "default_mag_limit", "default_sigma_arcsec", "sigma_source"]
