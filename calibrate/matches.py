"""The calibration's input: one frame's matched stars (centroid ↔ catalogue vector)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class CalibrationError(ValueError):
    """The calibration cannot be done or its estimate is not determined (the message says why)."""


@dataclass
class FrameMatches:
    """Identified stars of one frame.

    Attributes
    ----------
    name : str
        Frame name (file name), used in reports and error messages.
    px : (N, 2) float
        Measured centroids in px (docs/architecture.md convention: x right, y down, (0, 0) the
        centre of the top-left pixel).
    r_icrs : (N, 3) float
        ICRS unit vectors of the catalogue stars matched to the centroids.
    R_init : (3, 3) float
        Initial ``R_cam_icrs`` (ICRS → camera), e.g. the identification's attitude
        solved with the nominal camera.
    sigma_px : float or (N,) float, optional
        1σ centroid noise per axis (px); weights the residuals by ``1/sigma_px``.
        Only relative values matter unless ``calibrate_camera(scale_covariance=False)``.
    hip : (N,) int, optional
        Catalogue ids, carried through to the report.
    """

    name: str
    px: np.ndarray
    r_icrs: np.ndarray
    R_init: np.ndarray
    sigma_px: np.ndarray | float | None = None
    hip: np.ndarray | None = None

    def __len__(self) -> int:
        return int(np.asarray(self.px).reshape(-1, 2).shape[0]) if np.asarray(self.px).size else 0


def check_frame(fm: FrameMatches) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Validated arrays of a frame: px (N, 2), unit r_icrs (N, 3), a rotation R_init, sigma_px (N,).

    Raises
    ------
    ValueError
        Naming the frame and the offending field.
    """
    name = fm.name
    try:
        px = np.asarray(fm.px, float)
        r = np.asarray(fm.r_icrs, float)
        R = np.asarray(fm.R_init, float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"frame {name!r}: px, r_icrs and R_init must be numeric arrays ({exc})") from None
    if px.size == 0 and r.size == 0:
        px, r = px.reshape(0, 2), r.reshape(0, 3)
    if px.ndim != 2 or px.shape[1] != 2:
        raise ValueError(f"frame {name!r}: px must be (N, 2), got shape {px.shape}")
    if r.ndim != 2 or r.shape[1] != 3 or r.shape[0] != px.shape[0]:
        raise ValueError(f"frame {name!r}: r_icrs must be (N, 3) with N = {px.shape[0]} as px, got {r.shape}")
    if not (np.all(np.isfinite(px)) and np.all(np.isfinite(r))):
        raise ValueError(f"frame {name!r}: px and r_icrs must be finite")
    norm = np.linalg.norm(r, axis=1)
    if np.any(np.abs(norm - 1.0) > 1e-6):
        raise ValueError(f"frame {name!r}: r_icrs rows must be unit vectors (norms {norm.min():.6g}..{norm.max():.6g})")
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"frame {name!r}: R_init must be a finite (3, 3) rotation, got shape {R.shape}")
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise ValueError(f"frame {name!r}: R_init is not a rotation matrix (R Rᵀ ≠ I or det < 0)")
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    n = px.shape[0]
    if fm.sigma_px is None:
        sig = np.ones(n)
    else:
        try:
            sig = np.asarray(fm.sigma_px, float)
        except (TypeError, ValueError):
            sig = np.array([np.nan])
        sig = np.full(n, float(sig)) if sig.ndim == 0 else sig
        if sig.shape != (n,) or not np.all(np.isfinite(sig)) or np.any(sig <= 0):
            raise ValueError(f"frame {name!r}: sigma_px must be a positive number or (N,) positive values")
    return px, r / norm[:, None], R, sig
