"""The result every identification algorithm returns, and the shared final fit.

``Identification.hip`` is aligned with the input observations: entry ``i`` is
the HIP number assigned to observation ``i`` or -1 when it was not identified.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from startrack.attitude import angular_residuals_arcsec, solve_wahba_svd

IDENTIFIED = "identified"
FAILED = "failed"


@dataclass
class CameraFit:
    """An in-frame fit of the pinhole terms, made with one frame's identified stars.

    The attitude of the :class:`Identification` that holds it refers to this
    camera (the nominal one with f, cx, cy replaced; fy/fx and distortion kept).

    Attributes
    ----------
    focal_length_px, cx_px, cy_px : float
        Fitted focal length and principal point (px).
    principal_point_fitted : bool
        False when only f was fitted (cx, cy are the nominal camera's).
    rms_px : float
        RMS pixel residual (norm per star) of the fit.
    n_stars : int
        Stars the fit used.
    second_pass : str
        What the identification with the corrected camera gave (``"pyramid"`` or why it failed), or
        ``"extension"``: left to the extension by projection through it (centroids), or
        ``"carried"``: the camera an earlier frame fitted, through which Pyramid answered (``carry_camera``).
    sigma_focal_length_px, sigma_cx_px, sigma_cy_px : float or None
        1σ of the fitted terms (0 for a term held at the camera's value; None when unknown).
    """

    focal_length_px: float
    cx_px: float
    cy_px: float
    principal_point_fitted: bool
    rms_px: float
    n_stars: int
    second_pass: str = ""
    sigma_focal_length_px: float | None = None
    sigma_cx_px: float | None = None
    sigma_cy_px: float | None = None

    def apply_to(self, camera):
        """``camera`` (a :class:`startrack.camera.Camera`) with these pinhole terms."""
        return camera.with_pinhole_terms(self.focal_length_px, self.cx_px, self.cy_px)

    def to_dict(self) -> dict:
        return {
            "focal_length_px": float(self.focal_length_px),
            "cx_px": float(self.cx_px),
            "cy_px": float(self.cy_px),
            "principal_point_fitted": bool(self.principal_point_fitted),
            "rms_px": float(self.rms_px),
            "n_stars": int(self.n_stars),
            "second_pass": self.second_pass,
            "sigma_focal_length_px": _opt(self.sigma_focal_length_px),
            "sigma_cx_px": _opt(self.sigma_cx_px),
            "sigma_cy_px": _opt(self.sigma_cy_px),
        }


def _opt(x):
    return None if x is None else float(x)


@dataclass
class Identification:
    """Outcome of one star identification.

    Attributes
    ----------
    status : str
        ``"identified"`` or ``"failed"``.
    method : str
        The algorithm that produced it (``"pyramid"``, ``"ndsia"``, ...).
    hip : (N,) int64
        HIP number per input observation, -1 where unidentified.
    R_cam_icrs : (3, 3) or None
        Attitude (ICRS → camera) from the identified stars.
    residual_rms_arcsec : float
        RMS angle between observed and re-rotated catalogue vectors.
    reason : str
        Why it failed (empty when identified).
    timings_ms : dict
        Wall time per stage in milliseconds.
    info : dict
        Algorithm-specific diagnostics (triangles tried, ...).
    camera_fit : CameraFit or None
        The in-frame camera fit that ``R_cam_icrs`` refers to (None: the camera
        the observations were read with).
    acceptance : Acceptance or None
        The false-match test of the answer (:mod:`startrack.identify.acceptance`).
    attitude_covariance_arcsec2 : (3, 3) or None
        Covariance of the small rotation about the camera x, y, z axes that takes the
        estimated attitude to the true one, arcsec² (marginal over the fitted camera terms,
        and over held ones as uncertain as stated).
    relative_attitude_covariance_arcsec2 : (3, 3) or None
        The same conditional on the camera the attitude refers to (``camera_for``): the
        scatter between frames that share that camera (the camera's error, common to them,
        cancels in their relative rotation; the tracker's rate and window).
    held_pp_answer : tuple or None
        When the final fit freed the principal point: ``(camera, R_cam_icrs, fitted terms)`` of the
        same stars fitted with it held (f only), the model the F-test rejected. The false-match test
        tries both models and pays for the second try (see docs/architecture.md).
    """

    status: str
    method: str
    hip: np.ndarray
    R_cam_icrs: np.ndarray | None = None
    residual_rms_arcsec: float = float("nan")
    reason: str = ""
    timings_ms: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    camera_fit: CameraFit | None = None
    acceptance: object | None = None  # startrack.identify.acceptance.Acceptance, set by the service
    attitude_covariance_arcsec2: np.ndarray | None = None
    relative_attitude_covariance_arcsec2: np.ndarray | None = None
    held_pp_answer: tuple | None = None

    def camera_for(self, camera):
        """The camera the attitude refers to: ``camera`` (the one the observations were read with)
        with the in-frame fit applied when one was made."""
        fit = self.camera_fit
        if fit is None:
            return camera
        key = (camera, fit.focal_length_px, fit.cx_px, fit.cy_px)
        cached = self.__dict__.get("_camera_for")  # (key, camera): a frame asks ~4 times for the same one
        if cached is None or cached[0][0] is not camera or cached[0][1:] != key[1:]:
            cached = (key, fit.apply_to(camera))
            self.__dict__["_camera_for"] = cached
        return cached[1]

    @property
    def ok(self) -> bool:
        return self.status == IDENTIFIED

    @property
    def n_identified(self) -> int:
        return int(np.count_nonzero(self.hip >= 0))

    @classmethod
    def failed(cls, method: str, n: int, reason: str, **kw) -> Identification:
        return cls(status=FAILED, method=method, hip=np.full(int(n), -1, dtype=np.int64), reason=reason, **kw)


def fit_attitude(vectors_cam, catalog_vectors_icrs, rows, weights=None):
    """Solve Wahba for the observations with ``rows >= 0`` (catalogue row per observation).

    Returns ``(R_cam_icrs, residuals_arcsec)`` where the residuals are for the
    identified observations only (in input order).
    """
    rows = np.asarray(rows)
    sel = rows >= 0
    b = np.asarray(vectors_cam, float)[sel]
    r = np.asarray(catalog_vectors_icrs, float)[rows[sel]]
    R = solve_wahba_svd(b, r, None if weights is None else np.asarray(weights)[sel])
    return R, angular_residuals_arcsec(R, b, r)


def centroid_arrays(x_px, y_px, flux=None):
    """Validated centroid arrays: ``(x (N,), y (N,), flux (N,) or None)`` as float64, px.

    Raises ``ValueError`` when the lengths differ or a coordinate is not finite.
    """
    x = np.asarray(x_px, float).ravel()
    y = np.asarray(y_px, float).ravel()
    if x.shape != y.shape:
        raise ValueError(f"x and y must have the same length, got {x.size} and {y.size}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("centroid coordinates must be finite")
    if flux is None:
        return x, y, None
    f = np.asarray(flux, float).ravel()
    if f.shape != x.shape:
        raise ValueError(f"flux must have one value per centroid, got {f.size} for {x.size}")
    return x, y, f
