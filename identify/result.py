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
        Algorithm-specific diagnostics (triangles tried, fitted camera, ...).
    """

    status: str
    method: str
    hip: np.ndarray
    R_cam_icrs: np.ndarray | None = None
    residual_rms_arcsec: float = float("nan")
    reason: str = ""
    timings_ms: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == IDENTIFIED

    @property
    def n_identified(self) -> int:
        return int(np.count_nonzero(self.hip >= 0))

    @classmethod
    def failed(cls, method: str, n: int, reason: str, **kw) -> "Identification":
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
