"""Does a calibrated camera identify the calibration frames at least as well as the nominal one?

:func:`compare_reidentification` identifies the frames' centroids again, with Pyramid alone and with
the configured method, once with the nominal and once with the calibrated camera (the nominal camera's
default-method pass is the calibration's own first pass). Both cameras get the same options: the
configured σ (or the σ ladder of :class:`~startrack.app.solver.SolverConfig` when σ is the default), the
same magnitude limit and databases. It also compares the two cameras on the stars both identified in
the same frame (the same centroid, the same HIP star), each with its own attitude (Wahba on the
unprojected centroids, no in-frame camera fit): the camera's own reprojection RMS, per axis, px.

The calibrated camera is *worse* when it identifies fewer frames than the nominal one with either
method, or when its RMS on the common stars exceeds the nominal camera's by more than
``rms_tolerance`` (a fraction). See docs/architecture.md (Calibration).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from startrack.app.solver import Solver
from startrack.attitude import solve_wahba_svd
from startrack.camera import Camera


@dataclass
class PassSummary:
    """One identification pass over the frames.

    Attributes
    ----------
    camera, method : str
        ``"nominal"`` or ``"calibrated"``; the identification method (``"pyramid"``, ``"auto"``...).
    identified : int
        Frames identified (accepted by the false-match test).
    frames : list of dict
        Per frame: ``name``, ``ok``, ``method``, ``stars``, ``residual_arcsec`` (the identification's RMS),
        ``sigma_arcsec`` (the σ of the ladder step that identified it).
    """

    camera: str
    method: str
    identified: int
    frames: list = field(default_factory=list)

    @property
    def median_residual_arcsec(self) -> float:
        r = [f["residual_arcsec"] for f in self.frames if f["ok"]]
        return float(np.median(r)) if r else float("nan")

    def to_dict(self) -> dict:
        return {
            "camera": self.camera,
            "method": self.method,
            "identified": self.identified,
            "median_residual_arcsec": _num(self.median_residual_arcsec),
            "frames": self.frames,
        }


@dataclass
class Reidentification:
    """The nominal and the calibrated camera on the calibration frames.

    Attributes
    ----------
    passes : dict
        ``{(camera, method): PassSummary}`` for camera in (nominal, calibrated) and method in
        (``"pyramid"``, the configured method).
    common_stars : int
        Stars identified as the same HIP star at the same centroid by both cameras (default method).
    rms_nominal_px, rms_calibrated_px : float
        Per-axis reprojection RMS of those stars with each camera (its own attitude per frame), px.
    worse : bool
        The calibrated camera identifies fewer frames, or its RMS exceeds the nominal one's by more than
        ``rms_tolerance``.
    reasons : list of str
        Why it is worse (empty otherwise).
    results : dict
        ``{(camera, method): [FrameResult, ...]}``, the passes themselves (not in :meth:`to_dict`).
    """

    passes: dict
    default_method: str
    n_frames: int
    common_stars: int
    rms_nominal_px: float
    rms_calibrated_px: float
    rms_tolerance: float
    worse: bool
    reasons: list = field(default_factory=list)
    results: dict = field(default_factory=dict, repr=False)

    def identified(self, camera: str, method: str) -> int:
        return self.passes[(camera, method)].identified

    def summary_lines(self) -> list[str]:
        """The comparison as text lines (Pyramid, the default method, the RMS on the common stars)."""
        n = self.n_frames
        lines = [
            f"Pyramid identifies {self.identified('nominal', 'pyramid')}/{n} frames with the nominal camera, "
            f"{self.identified('calibrated', 'pyramid')}/{n} with the calibrated one"
        ]
        if self.default_method != "pyramid":
            lines.append(
                f"the default method ({self.default_method}) identifies "
                f"{self.identified('nominal', self.default_method)}/{n} with the nominal camera, "
                f"{self.identified('calibrated', self.default_method)}/{n} with the calibrated one"
            )
        if self.common_stars:
            lines.append(
                f"reprojection RMS of the {self.common_stars} stars both identified: "
                f"{self.rms_nominal_px:.3f} px with the nominal camera, {self.rms_calibrated_px:.3f} px with "
                "the calibrated one (each with its own attitude, no in-frame fit)"
            )
        return lines

    def to_dict(self) -> dict:
        return {
            "default_method": self.default_method,
            "frames": self.n_frames,
            "passes": [p.to_dict() for p in self.passes.values()],
            "common_stars": self.common_stars,
            "rms_nominal_px": _num(self.rms_nominal_px),
            "rms_calibrated_px": _num(self.rms_calibrated_px),
            "rms_tolerance": self.rms_tolerance,
            "worse": self.worse,
            "reasons": list(self.reasons),
        }


def _num(x: float):
    return float(x) if np.isfinite(x) else None


def identify_pass(solver: Solver, camera: Camera, results, method: str, progress: bool = False, desc: str = ""):
    """The frames' centroids identified again with ``camera`` and ``method`` (a FrameResult per frame).

    The options are ``solver``'s (σ, or its ladder, magnitude limit, databases); each frame keeps its
    observation time and centroid σ.
    """
    from tqdm import tqdm

    cfg = replace(solver.config, method=method, mag_limit=solver.mag_limit, nd_mag_limit=solver.nd_mag_limit)
    other = Solver(camera, cfg, databases=solver.databases)
    out = []
    for res in tqdm(results, desc=desc or f"identify ({method})", unit="frame", disable=not progress, leave=False):
        sig = getattr(res.centroids, "sigma_px", None)
        sig = sig if sig is not None and np.size(sig) == res.x_px.size else None
        out.append(
            other.identify_centroids(
                res.x_px, res.y_px, res.flux, name=res.name, sigma_px=sig, obstime_utc=res.obstime_utc
            )
        )
    return out


def _summary(camera: str, method: str, passed) -> PassSummary:
    frames = []
    for r in passed:
        ok = bool(r.ok)
        ident = r.identification
        frames.append(
            {
                "name": r.name,
                "ok": ok,
                "method": ident.method if ok else None,
                "stars": ident.n_identified if ok else 0,
                "residual_arcsec": _num(float(ident.residual_rms_arcsec)) if ok else None,
                "sigma_arcsec": _num(float(ident.info.get("sigma_arcsec", np.nan))) if ok else None,
            }
        )
    return PassSummary(camera, method, sum(f["ok"] for f in frames), frames)


def common_star_rms(nominal: Camera, calibrated: Camera, passes_nominal, passes_calibrated) -> tuple:
    """(stars, RMS nominal px, RMS calibrated px) on the stars both passes identified alike.

    A star counts when the same centroid of the same frame is the same HIP star in both passes; frames
    with fewer than 3 such stars are skipped. Each camera gets its own attitude per frame (Wahba on
    its unprojected centroids); the RMS is per axis.
    """
    res_nom, res_cal = [], []
    for a, b in zip(passes_nominal, passes_calibrated):
        if not (a.ok and b.ok) or a.identification.hip.shape != b.identification.hip.shape:
            continue
        ha, hb = a.identification.hip, b.identification.hip
        same = (ha >= 0) & (ha == hb)
        if same.sum() < 3:
            continue
        px, r, _ = a.matched()
        keep = same[ha >= 0]
        px, r = px[keep], r[keep]
        for cam, out in ((nominal, res_nom), (calibrated, res_cal)):
            R = solve_wahba_svd(cam.unproject(px), r)
            out.append(cam.project(r @ R.T) - px)
    if not res_nom:
        return 0, float("nan"), float("nan")
    e_nom, e_cal = np.concatenate(res_nom), np.concatenate(res_cal)
    return int(e_nom.shape[0]), float(np.sqrt(np.mean(e_nom**2))), float(np.sqrt(np.mean(e_cal**2)))


def compare_reidentification(
    solver: Solver, calibrated: Camera, results, *, rms_tolerance: float = 0.05, progress: bool = False
) -> Reidentification:
    """Identify the frames again with both cameras and say whether the calibrated one is worse.

    Parameters
    ----------
    solver : Solver
        The nominal camera's solver that made ``results`` (its options are used for every pass).
    calibrated : Camera
    results : list of FrameResult
        The calibration's first pass (nominal camera, configured method), one per readable frame.
    rms_tolerance : float
        The calibrated camera is worse when its RMS on the common stars exceeds the nominal one's by
        more than this fraction.
    """
    if not rms_tolerance >= 0:
        raise ValueError(f"rms_tolerance must be >= 0, got {rms_tolerance}")
    default = solver.config.method
    raw = {("nominal", default): list(results)}
    if default != "pyramid":
        raw[("nominal", "pyramid")] = identify_pass(solver, solver.camera, results, "pyramid", progress, "nominal")
    for method in dict.fromkeys(("pyramid", default)):
        raw[("calibrated", method)] = identify_pass(solver, calibrated, results, method, progress, "calibrated")
    passes = {k: _summary(*k, v) for k, v in raw.items()}
    n, rms_nom, rms_cal = common_star_rms(
        solver.camera, calibrated, raw[("nominal", default)], raw[("calibrated", default)]
    )
    reasons = []
    for method in dict.fromkeys(("pyramid", default)):
        before, after = passes[("nominal", method)], passes[("calibrated", method)]
        if after.identified < before.identified:
            lost = [a["name"] for a, b in zip(before.frames, after.frames) if a["ok"] and not b["ok"]]
            reasons.append(
                f"{method} identifies {after.identified}/{len(results)} frames with the calibrated camera, "
                f"{before.identified}/{len(results)} with the nominal one (lost: {', '.join(lost)})"
            )
    if n and rms_cal > (1.0 + rms_tolerance) * rms_nom:
        reasons.append(
            f"the calibrated camera's reprojection RMS on the {n} stars both identified is {rms_cal:.3f} px, "
            f"the nominal camera's {rms_nom:.3f} px"
        )
    return Reidentification(
        passes=passes,
        default_method=default,
        n_frames=len(results),
        common_stars=n,
        rms_nominal_px=rms_nom,
        rms_calibrated_px=rms_cal,
        rms_tolerance=rms_tolerance,
        worse=bool(reasons),
        reasons=reasons,
        results=raw,
    )


__all__ = ["compare_reidentification", "common_star_rms", "identify_pass", "PassSummary", "Reidentification"]
