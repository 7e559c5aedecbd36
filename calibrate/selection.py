"""Lens-model selection by cross-validation, and the residual map that tells a wrong model.

:func:`select_model` fits every candidate lens model (pinhole, OPENCV4, OPENCV5, and OPENCV8 when
the stars reach the corners) with :func:`~startrack.calibrate.solver.calibrate_camera` and scores
each by its held-out reprojection RMS: k-fold by frame (the intrinsics fitted on the other frames,
the held-out frame's attitude re-fitted to its stars with them, Wahba on the unprojected
centroids), or by star when there are fewer than 3 frames. The stars scored are the same for
every model: those that at least one model's full fit kept as inliers (a wrong model is charged
for the stars it cannot explain; a misidentified star is no model's inlier). The simplest model
whose held-out RMS is within ``tolerance`` of the best is chosen (a model whose distortion terms
needed priors only when nothing else is left); with no held-out score, the BIC.

:func:`residual_map` bins a fit's residual vectors over the imager and flags the cells whose mean
exceeds 3 standard errors (σ from the scatter within cells); the residuals are *structured*
(the model is wrong) when a cell is flagged and the χ² of all cell means against zero has a
p-value below ``alpha``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from startrack.attitude import solve_wahba_svd
from startrack.calibrate.matches import CalibrationError, FrameMatches
from startrack.calibrate.result import CalibrationResult
from startrack.calibrate.solver import calibrate_camera
from startrack.camera import Camera

CANDIDATES = ("pinhole", "opencv4", "opencv5", "opencv8")


@dataclass
class ModelScore:
    """One candidate's row of the comparison table (RMS per axis, px)."""

    model: str
    fxfy: bool = False
    n_params: int = 0
    rms_px: float = float("nan")
    heldout_rms_px: float = float("nan")
    bic: float = float("nan")
    determined: bool = False
    chosen: bool = False
    note: str = ""
    result: CalibrationResult | None = None

    def to_dict(self) -> dict:
        def num(x):
            return float(x) if np.isfinite(x) else None

        return {
            "model": self.model,
            "fxfy": self.fxfy,
            "parameters": self.n_params,
            "rms_px": num(self.rms_px),
            "heldout_rms_px": num(self.heldout_rms_px),
            "bic": num(self.bic),
            "determined": self.determined,
            "chosen": self.chosen,
            "note": self.note,
        }


@dataclass
class ModelSelection:
    """The comparison of candidate lens models and the chosen one.

    Attributes
    ----------
    scores : list of ModelScore
        One per candidate, in candidate order (simplest first).
    chosen : str
        The chosen model's name.
    chosen_fxfy : bool
        Whether the chosen fit has separate fx and fy (the extra candidate of :func:`select_model`).
    criterion : str
        ``"heldout"`` (cross-validated RMS, by ``cv``) or ``"bic"``.
    cv : str
        ``"frames"`` (k-fold by frame), ``"stars"`` (by star) or ``"none"``.
    """

    scores: list
    chosen: str
    criterion: str
    cv: str
    folds: int = 0
    notes: list = field(default_factory=list)
    chosen_fxfy: bool = False

    @property
    def result(self) -> CalibrationResult:
        """The chosen model's calibration."""
        return next(s.result for s in self.scores if s.chosen)

    def score(self, model: str, fxfy: bool = False) -> ModelScore:
        """The row of ``model`` (with one f, or with fx and fy)."""
        return next(s for s in self.scores if s.model == model and s.fxfy == fxfy)

    def table_lines(self) -> list[str]:
        """The comparison table as text lines."""
        lines = [f"{'model':<13} {'params':>6} {'RMS px':>8} {'held-out':>9} {'BIC':>10}  chosen"]
        for s in self.scores:
            name = s.model + (" fx,fy" if s.fxfy else "")
            lines.append(
                f"{name:<13} {s.n_params:>6d} {_fmt(s.rms_px, 8, 4)} {_fmt(s.heldout_rms_px, 9, 4)} "
                f"{_fmt(s.bic, 10, 1)}  {'*' if s.chosen else ''}{('  ' + s.note) if s.note else ''}"
            )
        return lines

    def to_dict(self) -> dict:
        return {
            "chosen": self.chosen,
            "chosen_fxfy": self.chosen_fxfy,
            "criterion": self.criterion,
            "cross_validation": self.cv,
            "folds": self.folds,
            "notes": list(self.notes),
            "table": [s.to_dict() for s in self.scores],
        }


def _fmt(x: float, width: int, digits: int) -> str:
    return f"{x:>{width}.{digits}f}" if np.isfinite(x) else f"{'-':>{width}}"


def corner_coverage(frames, camera: Camera, min_radius: float = 0.7) -> np.ndarray:
    """Stars per image quadrant (TL, TR, BL, BR) beyond ``min_radius`` of the half-diagonal from the centre."""
    counts = np.zeros(4, int)
    cx, cy = camera.center_px
    half_diag = 0.5 * np.hypot(camera.width_px, camera.height_px)
    for fm in frames:
        px = np.asarray(fm.px, float).reshape(-1, 2)
        d = px - (cx, cy)
        far = np.hypot(d[:, 0], d[:, 1]) > min_radius * half_diag
        quad = (d[:, 0] > 0).astype(int) + 2 * (d[:, 1] > 0).astype(int)
        counts += np.bincount(quad[far], minlength=4)
    return counts


def select_model(
    frames,
    initial: Camera,
    *,
    candidates=CANDIDATES,
    folds: int = 4,
    tolerance: float = 0.02,
    min_corner_stars: int = 10,
    min_stars_per_param: int = 15,
    try_fxfy: bool = True,
    **calibrate_kw,
) -> ModelSelection:
    """Fit every candidate lens model and choose one by cross-validated reprojection RMS.

    Parameters
    ----------
    frames : list of FrameMatches
    initial : Camera
        The nominal camera (every fit starts there).
    candidates : sequence of str
        Models to try, simplest first (names of :func:`calibrate_camera`'s ``model``).
    folds : int
        k of the k-fold cross-validation (at most the number of frames, or of stars).
    tolerance : float
        The simplest model whose held-out RMS is at most ``(1 + tolerance)`` × the best is chosen.
    min_corner_stars, min_stars_per_param : int
        OPENCV8 is tried only with this many stars in each image quadrant beyond 0.7 of the
        half-diagonal, and this many stars per intrinsic parameter.
    try_fxfy : bool
        When the choice was made by held-out RMS with one focal length, also fit the chosen model with
        fx and fy separately and take it when its held-out RMS is lower by more than ``tolerance``
        (an anisotropic scale: non-square pixels, or the atmosphere's refraction compressing the vertical
        of a levelled ground camera; the row is marked ``fx,fy``).
    **calibrate_kw
        Passed to :func:`calibrate_camera` for every fit (``priors_when_weak``, ``fit_fxfy_separately``, ...).

    Raises
    ------
    CalibrationError
        When no candidate could be fitted (with each one's reason).
    ValueError
        Bad options.
    """
    if folds < 2 or not tolerance >= 0 or not candidates:
        raise ValueError(f"need folds >= 2, tolerance >= 0 and candidates, got {folds}, {tolerance}, {candidates!r}")
    frames = list(frames)
    scores = [
        _fit_candidate(frames, initial, m, min_corner_stars, min_stars_per_param, calibrate_kw) for m in candidates
    ]
    fitted = [s for s in scores if s.result is not None]
    if not fitted:
        raise CalibrationError("no lens model could be fitted: " + "; ".join(f"{s.model}: {s.note}" for s in scores))
    keep = _union_inliers(frames, fitted)
    used = [i for i, f in enumerate(fitted[0].result.frames) if f.used]
    cv = "frames" if len(used) >= 3 else "stars"
    k = min(folds, len(used)) if cv == "frames" else folds
    for s in fitted:
        s.heldout_rms_px = _heldout_rms(frames, s.result, keep, used, k, cv, calibrate_kw)
    sel = _choose(scores, tolerance, cv, k)
    if try_fxfy and sel.criterion == "heldout" and not calibrate_kw.get("fit_fxfy_separately"):
        _try_fxfy(sel, frames, initial, (keep, used, k, cv), tolerance, calibrate_kw)
    return sel


def _try_fxfy(sel: ModelSelection, frames, initial: Camera, folds: tuple, tolerance: float, kw: dict) -> None:
    """The chosen model with fx and fy separately: a row of the table, chosen when it predicts better."""
    keep, used, k, cv = folds
    base = next(s for s in sel.scores if s.chosen)
    kw = {**kw, "fit_fxfy_separately": True}
    extra = _fit_candidate(frames, initial, base.model, 0, 0, kw)
    extra.fxfy = True
    sel.scores.insert(sel.scores.index(base) + 1, extra)
    if extra.result is None:
        return
    extra.heldout_rms_px = _heldout_rms(frames, extra.result, keep, used, k, cv, kw)
    no_worse_fit = (extra.determined or not base.determined) and (
        not _distortion_held_by_prior(extra.result) or _distortion_held_by_prior(base.result)
    )
    if no_worse_fit and extra.heldout_rms_px * (1.0 + tolerance) < base.heldout_rms_px:
        base.chosen, extra.chosen, sel.chosen_fxfy = False, True, True
        sel.notes.append(
            f"fx and fy fitted separately: held-out RMS {extra.heldout_rms_px:.4g} px against "
            f"{base.heldout_rms_px:.4g} px with one f (fx - fy = "
            f"{extra.result.estimate['fx'] - extra.result.estimate['fy']:.3g} px: non-square pixels, or "
            "refraction compressing the vertical of a ground camera, which changes with the altitude)"
        )


def _fit_candidate(frames, initial, model, min_corner, min_per_param, kw) -> ModelScore:
    s = ModelScore(model)
    n_stars = sum(np.asarray(f.px).reshape(-1, 2).shape[0] for f in frames)
    if model == "opencv8":
        corners = corner_coverage(frames, initial)
        if corners.min() < min_corner or n_stars < min_per_param * 11:
            s.note = (
                f"not tried: needs >= {min_corner} stars in each corner (has {corners.tolist()}) and "
                f">= {min_per_param * 11} stars (has {n_stars})"
            )
            return s
    try:
        res = calibrate_camera(frames, initial, model=model, **kw)
    except (CalibrationError, ValueError) as exc:
        s.note = f"failed: {exc}"
        return s
    s.result, s.n_params, s.rms_px, s.bic = res, len(res.param_names), res.rms_after_px, res.bic
    s.determined = res.determined
    if res.warnings:
        s.note = "with priors"
    elif not res.determined:
        s.note = "not determined"
    return s


def _union_inliers(frames, fitted) -> list:
    """Per input frame, the stars that are an inlier of at least one fitted model."""
    keep = [np.zeros(np.asarray(f.px).reshape(-1, 2).shape[0], bool) for f in frames]
    for s in fitted:
        for i, rep in enumerate(s.result.frames):
            if rep.used:
                keep[i] |= rep.inlier
    return keep


def _subset(fm: FrameMatches, mask) -> FrameMatches:
    sig = fm.sigma_px
    if sig is not None and np.ndim(sig) == 1:
        sig = np.asarray(sig)[mask]
    return FrameMatches(
        name=fm.name,
        px=np.asarray(fm.px)[mask],
        r_icrs=np.asarray(fm.r_icrs)[mask],
        R_init=fm.R_init,
        hip=None if fm.hip is None else np.asarray(fm.hip)[mask],
        sigma_px=sig,
    )


def _warm(frames, full: CalibrationResult) -> list:
    """The frames with the full fit's attitudes as their starting ones (the folds then converge fast)."""
    out = []
    for fm, rep in zip(frames, full.frames):
        R = rep.R_cam_icrs if rep.R_cam_icrs is not None else fm.R_init
        out.append(FrameMatches(name=fm.name, px=fm.px, r_icrs=fm.r_icrs, R_init=R, hip=fm.hip, sigma_px=fm.sigma_px))
    return out


def _heldout_rms(frames, full: CalibrationResult, keep, used, k: int, cv: str, kw) -> float:
    """Per-axis RMS (px) of the held-out stars over the k folds (NaN when a fold cannot be fitted).

    Each fold starts from the full fit (its camera and attitudes) with the same priors (same σ, centred
    on the full fit's values; the weak-term test is not repeated): a warm start, for speed.
    """
    frames = _warm(frames, full)
    initial = full.camera
    model = full.camera.lensmodel
    kw = {**kw, "priors_when_weak": False, "prior_sigma": {n: pr["sigma"] for n, pr in full.priors.items()} or None}
    res = []
    if cv == "frames":
        for fold in range(k):
            test = used[fold::k]
            train = [frames[i] for i in used if i not in test]
            try:
                cam = calibrate_camera(train, initial, model=model, **kw).camera
            except CalibrationError:
                return float("nan")
            for i in test:
                px, r = np.asarray(frames[i].px)[keep[i]], np.asarray(frames[i].r_icrs)[keep[i]]
                R = solve_wahba_svd(cam.unproject(px), r)
                res.append(cam.project(r @ R.T) - px)
    else:
        rng = np.random.default_rng(0)
        fold_of = [rng.permutation(len(m)) % k for m in keep]
        for fold in range(k):
            train = [_subset(frames[i], ~(fold_of[i] == fold)) for i in used]
            try:
                cal = calibrate_camera(train, initial, model=model, **kw)
            except CalibrationError:
                return float("nan")
            for j, i in enumerate(used):
                R = cal.frames[j].R_cam_icrs
                test = keep[i] & (fold_of[i] == fold)
                if R is None or not test.any():
                    continue
                px, r = np.asarray(frames[i].px)[test], np.asarray(frames[i].r_icrs)[test]
                res.append(cal.camera.project(r @ R.T) - px)
    if not res:
        return float("nan")
    e = np.concatenate(res)
    return float(np.sqrt(np.mean(e**2)))


def _choose(scores, tolerance: float, cv: str, k: int) -> ModelSelection:
    """The simplest model within ``tolerance`` of the best held-out RMS.

    Determined fits are preferred, and among them those whose distortion terms the stars determined
    alone: a model whose distortion needed priors is chosen only when no other model is left.
    """
    fitted = [s for s in scores if s.result is not None]
    pool = [s for s in fitted if s.determined] or fitted
    pool = [s for s in pool if not _distortion_held_by_prior(s.result)] or pool
    notes = []
    scored = [s for s in pool if np.isfinite(s.heldout_rms_px)]
    if scored:
        best = min(s.heldout_rms_px for s in scored)
        chosen = next(s for s in scored if s.heldout_rms_px <= best * (1.0 + tolerance))
        criterion = "heldout"
    else:
        notes.append("no held-out score (too few stars to cross-validate): chosen by BIC")
        with_bic = [s for s in pool if np.isfinite(s.bic)] or pool
        chosen = min(with_bic, key=lambda s: s.bic if np.isfinite(s.bic) else np.inf)
        criterion, cv = "bic", "none"
    chosen.chosen = True
    return ModelSelection(scores, chosen.model, criterion, cv, k, notes)


def _distortion_held_by_prior(result: CalibrationResult) -> bool:
    return any(n not in ("f", "fx", "fy", "cx", "cy") for n in result.priors)


# ---- residual map -----------------------------------------------------------------
@dataclass
class ResidualMap:
    """Mean residual vectors of a fit binned over the imager.

    Attributes
    ----------
    x_edges_px, y_edges_px : (nx + 1,), (ny + 1,)
        Cell edges, px.
    count : (ny, nx) int
        Inlier stars per cell.
    mean_px : (ny, nx, 2)
        Mean residual ``project - observed`` per cell, px (NaN for an empty cell).
    stderr_px : (ny, nx)
        Standard error of a cell mean per axis, px: ``σ_within / sqrt(n)`` (NaN where not evaluated).
    z : (ny, nx)
        Largest ``|mean| / stderr`` of the two axes (NaN where not evaluated).
    flagged : (ny, nx) bool
        Cells with ``z > z_flag`` (and at least ``min_count`` stars).
    sigma_within_px : float
        Per-axis residual σ about the cell means (the noise the structure is judged against), px.
    chi2, dof, p_value : float, int, float
        χ² of every evaluated cell mean against zero, its degrees of freedom, the p-value.
    structured : bool
        A cell is flagged and ``p_value < alpha``: the model leaves systematic residuals.
    """

    x_edges_px: np.ndarray
    y_edges_px: np.ndarray
    count: np.ndarray
    mean_px: np.ndarray
    stderr_px: np.ndarray
    z: np.ndarray
    flagged: np.ndarray
    sigma_within_px: float
    chi2: float
    dof: int
    p_value: float
    structured: bool

    def message(self) -> str:
        n = int(self.flagged.sum())
        if not self.structured:
            return (
                f"residual map: no structure ({n} of {int((self.count > 0).sum())} cells beyond 3 standard errors, "
                f"p = {self.p_value:.2g})"
            )
        worst = np.nanmax(np.hypot(self.mean_px[..., 0], self.mean_px[..., 1])[self.flagged])
        return (
            f"the chosen model leaves structured residuals: {n} cells of the {self.count.shape[1]}x"
            f"{self.count.shape[0]} map have a mean residual beyond 3 standard errors (largest {worst:.3g} px, "
            f"p = {self.p_value:.2g}); a richer lens model may be needed"
        )

    def to_dict(self) -> dict:
        def arr(a):
            return np.where(np.isfinite(a), a, np.nan).tolist()

        return {
            "cells": [int(self.count.shape[1]), int(self.count.shape[0])],
            "x_edges_px": self.x_edges_px.tolist(),
            "y_edges_px": self.y_edges_px.tolist(),
            "count": self.count.tolist(),
            "mean_px": arr(self.mean_px),
            "stderr_px": arr(self.stderr_px),
            "flagged": self.flagged.tolist(),
            "sigma_within_px": self.sigma_within_px,
            "chi2": self.chi2,
            "dof": self.dof,
            "p_value": self.p_value,
            "structured": self.structured,
            "message": self.message(),
        }


def fit_residuals(frames, result: CalibrationResult):
    """Pixel positions (M, 2) and residuals (M, 2) of the inlier stars of the used frames, px."""
    pos, res = [], []
    for fm, rep in zip(frames, result.frames):
        if rep.used and rep.residuals_after_px is not None:
            pos.append(np.asarray(fm.px, float).reshape(-1, 2)[rep.inlier])
            res.append(rep.residuals_after_px[rep.inlier])
    if not pos:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.concatenate(pos), np.concatenate(res)


def residual_map(
    frames,
    result: CalibrationResult,
    nx: int = 8,
    ny: int = 6,
    *,
    min_count: int = 5,
    z_flag: float = 3.0,
    alpha: float = 1e-3,
) -> ResidualMap:
    """Bin the fit's residuals in an ``nx`` × ``ny`` grid over the imager and test them for structure.

    ``frames`` are the FrameMatches the result was fitted to (for the star positions).
    """
    if nx < 1 or ny < 1 or min_count < 2:
        raise ValueError(f"need nx, ny >= 1 and min_count >= 2, got {nx}, {ny}, {min_count}")
    from scipy.stats import chi2 as chi2_dist

    cam = result.camera
    pos, res = fit_residuals(frames, result)
    xe = np.linspace(-0.5, cam.width_px - 0.5, nx + 1)
    ye = np.linspace(-0.5, cam.height_px - 0.5, ny + 1)
    ix = np.clip(np.searchsorted(xe, pos[:, 0], side="right") - 1, 0, nx - 1)
    iy = np.clip(np.searchsorted(ye, pos[:, 1], side="right") - 1, 0, ny - 1)
    cell = iy * nx + ix
    count = np.bincount(cell, minlength=nx * ny)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.stack([np.bincount(cell, res[:, a], nx * ny) / count for a in (0, 1)], 1)
        within = res - mean[cell]
        dof_w = max(len(res) - int((count > 0).sum()), 1)
        sigma_w = float(np.sqrt(np.sum(within**2) / (2 * dof_w))) if len(res) else float("nan")
        se = sigma_w / np.sqrt(count)
    ok = count >= min_count
    se = np.where(ok, se, np.nan)
    zz = np.abs(mean) / se[:, None]
    z = np.where(ok, np.nanmax(np.where(ok[:, None], zz, 0.0), axis=1), np.nan)
    flagged = ok & (z > z_flag)
    chi2 = float(np.sum(zz[ok] ** 2)) if ok.any() else 0.0
    dof = 2 * int(ok.sum())
    p = float(chi2_dist.sf(chi2, dof)) if dof else 1.0
    return ResidualMap(
        xe,
        ye,
        count.reshape(ny, nx),
        mean.reshape(ny, nx, 2),
        se.reshape(ny, nx),
        z.reshape(ny, nx),
        flagged.reshape(ny, nx),
        sigma_w,
        chi2,
        dof,
        p,
        bool(flagged.any() and p < alpha),
    )
