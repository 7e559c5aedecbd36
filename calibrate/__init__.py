"""startrack.calibrate: recover the camera intrinsics (f, cx, cy[, distortion]) from identified stars.

Input is plain data, one :class:`FrameMatches` per frame (centroids in px, matched ICRS
unit vectors, an initial attitude); :func:`calibrate_camera` fits the intrinsics shared by
all frames and one attitude per frame by least squares on pixel reprojection errors
through mrcal's lens models, with outlier rejection and an honest covariance;
:func:`cramer_rao_bound` gives the physical limit for the same stars (:func:`attitude_bound`
for one frame's attitude); :func:`fit_frame` is the single-frame fit (f, cx, cy and attitude,
principal point held by a prior) on the same model, and :func:`select_frame_model` the final
fit of identification (f, and the principal point only when the stars ask for it).
"""

from startrack.calibrate.covariance import (
    attitude_bound,
    boresight_bound_arcsec,
    cramer_rao_bound,
    marginal_information,
)
from startrack.calibrate.frame_fit import FrameFit, fit_frame_model, select_frame_model
from startrack.calibrate.frame_refit import fit_frame
from startrack.calibrate.matches import CalibrationError, FrameMatches
from startrack.calibrate.result import CalibrationResult, FrameReport
from startrack.calibrate.solver import calibrate_camera

__all__ = [
    "FrameMatches",
    "CalibrationResult",
    "FrameReport",
    "CalibrationError",
    "calibrate_camera",
    "cramer_rao_bound",
    "marginal_information",
    "attitude_bound",
    "boresight_bound_arcsec",
    "fit_frame",
    "fit_frame_model",
    "select_frame_model",
    "FrameFit",
]
