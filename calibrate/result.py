"""What a calibration returns: the camera with 1σ uncertainties, per-frame attitudes and residuals."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from startrack.attitude import quaternion_from_matrix, radec_roll_from_R
from startrack.calibrate.matches import CalibrationError
from startrack.camera import Camera


@dataclass
class FrameReport:
    """One input frame's part in the calibration.

    Attributes
    ----------
    name : str
    used : bool
        The frame took part in the final fit.
    reason : str
        Why it was rejected (empty when used).
    n_stars : int
        Matched stars given.
    inlier : (N,) bool
        Stars used in the final fit (all False for a rejected frame).
    R_cam_icrs : (3, 3) or None
        Fitted attitude (None when rejected).
    residuals_before_px : (N, 2) or None
        ``project(R r) - px`` with the *initial* camera and the attitude re-fitted to the
        inliers with that camera (Wahba), px. None for a rejected frame.
    residuals_after_px : (N, 2) or None
        ``project(R r) - px`` with the calibrated camera and fitted attitude, px (None for a
        rejected frame).
    rms_before_px, rms_after_px : float
        Per-axis RMS of those residuals over the inliers, px (NaN when unused).
    hip : (N,) or None
        The input's catalogue ids, if given.
    """

    name: str
    used: bool
    reason: str
    n_stars: int
    inlier: np.ndarray
    R_cam_icrs: np.ndarray | None = None
    residuals_before_px: np.ndarray | None = None
    residuals_after_px: np.ndarray | None = None
    rms_before_px: float = float("nan")
    rms_after_px: float = float("nan")
    hip: np.ndarray | None = None

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inlier))

    def to_dict(self) -> dict:
        d = {
            "name": self.name,
            "used": self.used,
            "reason": self.reason,
            "n_stars": self.n_stars,
            "n_inliers": self.n_inliers,
            "rms_before_px": _num(self.rms_before_px),
            "rms_after_px": _num(self.rms_after_px),
        }
        if self.R_cam_icrs is not None:
            ra, dec, roll = radec_roll_from_R(self.R_cam_icrs)
            d["attitude"] = {
                "ra_deg": ra,
                "dec_deg": dec,
                "roll_deg": roll,
                "quaternion": [float(x) for x in quaternion_from_matrix(self.R_cam_icrs)],
            }
        return d


@dataclass
class CalibrationResult:
    """The calibrated camera and everything needed to judge it.

    Attributes
    ----------
    camera : Camera
        The calibrated camera (lens model of the fit).
    initial : Camera
        The starting camera, in the fit's lens model.
    param_names : tuple of str
        Free intrinsics, in the order of ``covariance`` (``f`` or ``fx, fy``; ``cx, cy``;
        distortion terms ``k1, k2, p1, p2[, k3]``).
    estimate, sigma : dict
        Name → fitted value and its 1σ (px for focal lengths and principal point).
    covariance : (P, P)
        Covariance of the free intrinsics, the per-frame attitudes marginalised.
    frames : list of FrameReport
        One per input frame, in input order.
    rms_before_px, rms_after_px : float
        Per-axis RMS reprojection error over the inliers of the used frames, px,
        with the initial and the calibrated camera.
    sigma_residual : float
        Residual standard deviation per axis in units of the input ``sigma_px``
        (px when none was given): ``sqrt(2·cost / dof)`` of the final fit.
    dof : int
        Residuals minus unknowns of the final fit.
    condition_number : float
        Of the intrinsics' marginal information matrix scaled to unit diagonal.
    determined : bool
        The estimate is determined (full rank, uncertainties below the limits). When False,
        ``reasons`` says why and :meth:`write_camera` refuses to write.
    reasons : list of str
    priors : dict
        Free-parameter name → ``{"mean", "sigma"}`` of the Gaussian prior it was fitted with (empty:
        no prior); the σ of such a term is the posterior's (stars and prior).
    warnings : list of str
        Why priors were added (a weakly determined principal point or distortion term), and the
        values they gave: the camera is usable, but those terms are partly the prior's.
    chi2 : float
        Sum of the squared whitened residuals of the final fit (priors excluded).
    n_residuals, n_unknowns : int
        Residuals (2 per inlier star) and unknowns (intrinsics + 3 per used frame) of the final fit.
    history : list of dict
        One record per solver iteration: ``round``, ``stage`` (``"robust"``/``"final"``),
        ``iteration``, ``f_px`` (mean of fx, fy), ``fx_px``, ``fy_px``, ``cx_px``, ``cy_px``, ``cost``
        (the solver's cost: half the sum of squared, robustified residuals).
    """

    camera: Camera
    initial: Camera
    param_names: tuple
    estimate: dict
    sigma: dict
    covariance: np.ndarray
    frames: list
    rms_before_px: float
    rms_after_px: float
    sigma_residual: float
    dof: int
    condition_number: float
    determined: bool
    reasons: list = field(default_factory=list)
    history: list = field(default_factory=list)
    priors: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    chi2: float = float("nan")
    n_residuals: int = 0
    n_unknowns: int = 0

    @property
    def bic(self) -> float:
        """Bayesian information criterion of the final fit, ``n·ln(χ²/n) + k·ln(n)`` (n residuals, k unknowns).

        The Gaussian likelihood with the noise scale unknown (profiled out), so that models fitted to the
        same stars compare whatever ``sigma_px`` was given; lower is better.
        """
        n = self.n_residuals
        if n <= 0 or not self.chi2 > 0:
            return float("nan")
        return float(n * np.log(self.chi2 / n) + self.n_unknowns * np.log(n))

    @property
    def R_cam_icrs(self) -> list:
        """Fitted attitude per input frame (None where the frame was rejected)."""
        return [f.R_cam_icrs for f in self.frames]

    @property
    def n_frames_used(self) -> int:
        return sum(f.used for f in self.frames)

    @property
    def n_stars_used(self) -> int:
        return sum(f.n_inliers for f in self.frames if f.used)

    @property
    def n_stars_rejected(self) -> int:
        """Stars of the used frames that were rejected as outliers."""
        return sum(f.n_stars - f.n_inliers for f in self.frames if f.used)

    def sigma_of(self, name: str) -> float:
        """1σ of ``f``, ``fx``, ``fy``, ``cx``, ``cy`` or a distortion term (0 when not fitted)."""
        if name in self.sigma:
            return self.sigma[name]
        if name in ("fx", "fy") and "f" in self.sigma:
            return self.sigma["f"] * (1.0 if name == "fx" else self.camera.fy_px / self.camera.fx_px)
        if name == "f" and "fx" in self.sigma:
            return 0.5 * float(np.hypot(self.sigma["fx"], self.sigma["fy"]))
        return 0.0

    def write_camera(self, path, note: str | None = None, valid_region_px=None) -> None:
        """Write the calibrated camera as an mrcal ``.cameramodel`` (atomically).

        The σ of every fitted term (and the priors, the warnings) go into the model's note, after
        ``note``; ``valid_region_px`` ((N, 2) closed polygon, px; default computed by
        :func:`startrack.calibrate.validity.valid_intrinsics_region`) is written as mrcal's
        ``valid_intrinsics_region``.

        Raises
        ------
        CalibrationError
            When the estimate is not determined; nothing is written.
        """
        if not self.determined:
            raise CalibrationError(f"not writing {path}: the calibration is not determined ({'; '.join(self.reasons)})")
        from startrack.calibrate.validity import valid_intrinsics_region, write_cameramodel

        if valid_region_px is None:
            valid_region_px = valid_intrinsics_region(self)
        text = "\n".join(([note] if note else []) + self.sigma_table())
        write_cameramodel(self.camera, path, note=text, valid_region_px=valid_region_px)

    def sigma_table(self) -> list[str]:
        """Lines ``name = value +- sigma`` of every fitted term (units: px for f, cx, cy), priors and warnings."""
        lines = ["startrack calibration, 1-sigma of the fitted terms (px for f, fx, fy, cx, cy):"]
        for n in self.param_names:
            pr = self.priors.get(n)
            extra = f"  (prior {pr['mean']:.6g} +- {pr['sigma']:.3g})" if pr else ""
            lines.append(f"  {n} = {self.estimate[n]:.9g} +- {self.sigma[n]:.3g}{extra}")
        lines += [f"  warning: {w}" for w in self.warnings]
        return lines

    def to_dict(self) -> dict:
        """A JSON-able report: fitted values with 1σ, RMS before/after, frames and stars used/rejected."""
        cam = self.camera
        params = {}
        for name in ("f", "fx", "fy", "cx", "cy"):
            val = {"f": cam.focal_length_px, "fx": cam.fx_px, "fy": cam.fy_px, "cx": cam.cx_px, "cy": cam.cy_px}[name]
            params[f"{name}_px"] = {
                "value": val,
                "sigma": _num(self.sigma_of(name)),
                "initial": {
                    "f": self.initial.focal_length_px,
                    "fx": self.initial.fx_px,
                    "fy": self.initial.fy_px,
                    "cx": self.initial.cx_px,
                    "cy": self.initial.cy_px,
                }[name],
            }
        dist = {
            n: {"value": float(self.estimate[n]), "sigma": _num(self.sigma[n])}
            for n in self.param_names
            if n not in ("f", "fx", "fy", "cx", "cy")
        }
        ox, oy = cam.boresight_offset_px()
        return {
            "camera": cam.to_dict(),
            "parameters": params,
            "distortion": dist,
            "optical_axis_offset_px": [ox, oy],
            "fitted": list(self.param_names),
            "covariance": [[_num(x) for x in row] for row in np.asarray(self.covariance)],
            "rms_before_px": _num(self.rms_before_px),
            "rms_after_px": _num(self.rms_after_px),
            "sigma_residual": _num(self.sigma_residual),
            "dof": int(self.dof),
            "condition_number": _num(self.condition_number),
            "determined": bool(self.determined),
            "reasons": list(self.reasons),
            "warnings": list(self.warnings),
            "priors": dict(self.priors),
            "bic": _num(self.bic),
            "frames_used": self.n_frames_used,
            "frames_rejected": len(self.frames) - self.n_frames_used,
            "stars_used": self.n_stars_used,
            "stars_rejected": self.n_stars_rejected,
            "frames": [f.to_dict() for f in self.frames],
            "iterations": len(self.history),
        }


def _num(x):
    """float, or None for NaN/inf (JSON has neither)."""
    x = float(x)
    return x if np.isfinite(x) else None
