"""Joint least squares of the camera intrinsics and every frame's attitude from matched stars.

The unknowns are the free intrinsics (shared by all frames) and one small rotation per
frame about its current attitude (see :mod:`startrack.calibrate.model`); the residuals are
pixel reprojection errors through mrcal's lens model, with the analytic Jacobian.

Robustness: rounds of a robust fit (``loss``, scale from the residuals' MAD), after
each of which stars whose residual exceeds ``outlier_sigma`` robust standard deviations
(or ``max_residual_px``) are set aside (and re-admitted if they fit again) and frames left with
too few inliers are dropped. A last non-robust fit on the inliers gives the estimate,
and its Jacobian the covariance (:mod:`startrack.calibrate.covariance`), scaled by the
residual variance of that fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from startrack.attitude import solve_wahba_svd
from startrack.calibrate.covariance import marginal_information
from startrack.calibrate.lsq import _Fit, _subproblem
from startrack.calibrate.matches import CalibrationError, FrameMatches, check_frame
from startrack.calibrate.model import (
    IntrinsicsLayout,
    StackedStars,
    convert_intrinsics,
    lensmodel_of,
    residuals_and_jacobian,
)
from startrack.calibrate.priors import (
    DISTORTION_PRIOR_SIGMA,
    _posterior_covariance,
    _Prior,
    _weak_terms,
    distortion_prior_sigma,
)
from startrack.calibrate.rejection import _anneal, _check_final_set, _reject_outliers, _Rejection
from startrack.calibrate.result import CalibrationResult, FrameReport
from startrack.camera import Camera

__all__ = ["calibrate_camera", "DISTORTION_PRIOR_SIGMA", "distortion_prior_sigma"]


def calibrate_camera(
    frames: list[FrameMatches],
    initial: Camera,
    *,
    model: str | None = None,
    fit_fxfy_separately: bool = False,
    fit_principal_point: bool = True,
    fit_distortion: bool = True,
    loss: str = "soft_l1",
    outlier_sigma: float = 4.0,
    max_residual_px: float = 10.0,
    min_stars_per_frame: int = 4,
    min_inlier_fraction: float = 0.5,
    max_rounds: int = 8,
    max_iterations: int = 100,
    scale_covariance: bool = True,
    max_sigma_f_rel: float = 1e-3,
    max_sigma_pp_px: float | None = None,
    min_dof: int = 10,
    callback=None,
    sparse: bool | None = None,
    prior_sigma: dict | None = None,
    priors_when_weak: bool = False,
    prior_pp_px: float | None = None,
    prior_distortion=None,
) -> CalibrationResult:
    """Recover the intrinsics (f, cx, cy[, distortion]) and each frame's attitude.

    Parameters
    ----------
    frames : list of FrameMatches
        Matched stars per frame with an initial attitude. Invalid frames or frames with
        fewer than ``min_stars_per_frame`` stars are reported and skipped, not fatal.
    initial : Camera
        Starting camera (the nominal one); also fixes the imager size and, with
        ``fit_fxfy_separately=False``, the pixel aspect ratio fy/fx.
    model : {"pinhole", "opencv4", "opencv5", "opencv8"} or None
        Lens model to fit (None: the initial camera's). Distortion starts from the initial
        camera's terms, zero-padded.
    fit_fxfy_separately : bool
        Fit fx and fy (else one focal length f).
    fit_principal_point : bool
        Fit cx, cy (else keep the initial ones).
    fit_distortion : bool
        Fit the lens model's distortion terms (else keep the initial camera's, zero-padded).
    loss : str
        scipy ``least_squares`` loss of the robust rounds (``"soft_l1"``, ``"huber"``,
        ``"cauchy"``, ``"arctan"`` or ``"linear"``).
    outlier_sigma : float
        A star is an outlier when its residual norm exceeds this many robust (MAD)
        per-axis standard deviations. For Gaussian noise 4 rejects 3e-4 of good stars.
    max_residual_px : float
        A star is an outlier when its residual norm exceeds this many px, whatever the scatter.
    min_stars_per_frame : int
        A frame needs this many inliers to be used.
    min_inlier_fraction : float
        A frame whose inlier fraction falls below this is rejected (probably misidentified).
    max_rounds : int
        Robust fit / rejection rounds at most (stops when the inlier set is stable).
    max_iterations : int
        Solver iterations per fit (``max_nfev`` of least_squares).
    scale_covariance : bool
        Scale the covariance by the fitted residual variance (True: honest whatever the
        given ``sigma_px``; False: trust the given ``sigma_px`` as the true noise).
    max_sigma_f_rel, max_sigma_pp_px : float
        The estimate counts as not determined when σ_f/f or σ_cx, σ_cy exceed these
        (``max_sigma_pp_px`` defaults to 1 % of the imager's smaller side, the scale of the
        optical-axis shifts one wants to detect: the paper's 2 % offset is 10 px at 1024 px).
    min_dof : int
        The estimate counts as not determined with fewer residual degrees of freedom than
        this: the residual variance, hence every σ, would itself be too uncertain.
    callback : callable, optional
        Called with each history record (a dict) as the solver iterates.
    sparse : bool, optional
        Force the sparse (True) or dense (False) Jacobian path; default by problem size.
    prior_sigma : dict, optional
        Gaussian priors always applied: free-parameter name (``cx``, ``k1``, ...) → 1σ, centred on
        the ``initial`` camera's value (px for f, cx, cy; unitless for distortion terms).
    priors_when_weak : bool
        Fit first without priors (beyond ``prior_sigma``); when the principal point is weakly
        determined (σ_cx or σ_cy above ``max_sigma_pp_px``, or singular) or a distortion term is
        (σ above its prior σ), fit again with priors on those terms, and say so in ``warnings``,
        instead of returning a not-determined estimate.
    prior_pp_px : float, optional
        1σ (px) of that prior on cx and cy, centred on the initial camera's principal point;
        default 3 % of half the imager width.
    prior_distortion : dict or float, optional
        1σ of the priors on distortion terms (name → σ, or one σ for every term), centred on the
        initial camera's terms; default :data:`DISTORTION_PRIOR_SIGMA`.

    Returns
    -------
    CalibrationResult

    Raises
    ------
    CalibrationError
        No frames; no usable frame (with each frame's reason); fewer residuals than
        unknowns; every frame rejected as outliers.
    ValueError
        Bad options (unknown model or loss, ...).
    """
    lensmodel = lensmodel_of(model, initial.lensmodel)
    _check_options(loss, outlier_sigma, max_residual_px, min_stars_per_frame)
    frames = list(frames)
    if not frames:
        raise CalibrationError("no frames to calibrate from")
    base = convert_intrinsics(initial, lensmodel)
    layout = IntrinsicsLayout(lensmodel, fit_fxfy_separately, fit_principal_point, base[1] / base[0], fit_distortion)
    if max_sigma_pp_px is None:
        max_sigma_pp_px = 0.01 * min(initial.width_px, initial.height_px)
    opts = _Options(
        loss,
        max_iterations,
        callback,
        sparse,
        max_rounds,
        scale_covariance,
        _Rejection(outlier_sigma, max_residual_px, min_stars_per_frame, min_inlier_fraction, min_dof),
        (min_dof, max_sigma_f_rel, max_sigma_pp_px),
    )
    given = dict(prior_sigma or {})
    unknown = set(given) - set(layout.names)
    if unknown or not all(float(v) > 0 for v in given.values()):
        raise ValueError(f"prior_sigma must map free parameters {list(layout.names)} to 1σ > 0, got {given!r}")
    result = _calibrate_once(frames, initial, layout, base, opts, given)
    if not priors_when_weak:
        return result
    pp_sigma = 0.03 * initial.width_px / 2 if prior_pp_px is None else float(prior_pp_px)
    dist_sigma = distortion_prior_sigma(layout.names, prior_distortion)
    weak, notes = _weak_terms(result, layout, max_sigma_pp_px, pp_sigma, dist_sigma, given)
    if not weak:
        return result
    again = _calibrate_once(frames, initial, layout, base, opts, {**weak, **given})
    again.warnings = notes + [f"{n} = {again.estimate[n]:.6g} ± {again.sigma[n]:.3g} (with the prior)" for n in weak]
    return again


@dataclass(frozen=True)
class _Options:
    """Solver options of :func:`calibrate_camera`."""

    loss: str
    max_iterations: int
    callback: object
    sparse: bool | None
    max_rounds: int
    scale_covariance: bool
    rejection: _Rejection
    limits: tuple  # min_dof, max_sigma_f_rel, max_sigma_pp_px


def _calibrate_once(
    frames, initial: Camera, layout: IntrinsicsLayout, base, opts: _Options, prior_sigma: dict
) -> CalibrationResult:
    """One robust fit with the given priors (the body of :func:`calibrate_camera`)."""
    lensmodel = layout.lensmodel
    init_cam = Camera(lensmodel, base, initial.width_px, initial.height_px)
    rej = opts.rejection
    reports, data = _collect_frames(frames, rej.min_stars_per_frame)
    stars, R_ref = _stack(data, layout.size)
    prior = _Prior.of(layout, base, prior_sigma)
    fit = _Fit(stars, layout, base, opts.loss, opts.max_iterations, opts.callback, opts.sparse, prior=prior)
    p, R_ref, scale, front, rnd = _anneal(fit, layout.pack(base), R_ref, opts.max_rounds)
    p, R_ref, use, active, frame_reason = _reject_outliers(fit, rej, p, R_ref, scale, front, rnd, opts.max_rounds)
    dof = _check_final_set(use, active, layout.size, reports, data, frame_reason)
    if prior is not None:
        res_w = fit.residuals(p, R_ref)[0]
        fit.prior_scale = max(float(np.sqrt(np.mean(res_w[use] ** 2))), 1e-9) if opts.scale_covariance else 1.0
    p, R_ref = fit.solve(p, R_ref, use, active, "linear", 1.0, len({h["round"] for h in fit.history}), "final")
    chi2, cov, sig, mi, cond = _covariance(fit, p, R_ref, use, active, dof, opts.scale_covariance)
    camera = Camera(lensmodel, layout.unpack(p, base), initial.width_px, initial.height_px)
    reasons = _determination_reasons(
        p,
        sig,
        cond,
        mi.frame_rank_ok,
        layout.names,
        dof,
        int(use.sum()),
        int(active.sum()),
        opts.limits,
        prior.names if prior else (),
    )
    res_px = fit.residuals(p, R_ref)[1]
    before_all, after_all = _fill_frame_reports(
        reports, data, stars.frame, use, active, frame_reason, R_ref, res_px, init_cam
    )
    priors = (
        {}
        if prior is None
        else {n: {"mean": float(m), "sigma": float(s)} for n, m, s in zip(prior.names, prior.mean, prior.sigma)}
    )
    return CalibrationResult(
        camera=camera,
        initial=init_cam,
        param_names=layout.names,
        estimate=dict(zip(layout.names, map(float, p))),
        sigma=dict(zip(layout.names, map(float, sig))),
        covariance=cov,
        frames=reports,
        rms_before_px=_rms(np.concatenate(before_all)),
        rms_after_px=_rms(np.concatenate(after_all)),
        sigma_residual=float(np.sqrt(chi2 / dof)),
        dof=int(dof),
        condition_number=float(cond),
        determined=not reasons,
        reasons=reasons,
        history=fit.history,
        priors=priors,
        chi2=chi2,
        n_residuals=2 * int(use.sum()),
        n_unknowns=layout.size + 3 * int(active.sum()),
    )


# ---- sections of calibrate_camera -----------------------------------------------
def _check_options(loss, outlier_sigma, max_residual_px, min_stars_per_frame) -> None:
    if loss not in ("linear", "soft_l1", "huber", "cauchy", "arctan"):
        raise ValueError(f"loss must be linear, soft_l1, huber, cauchy or arctan, got {loss!r}")
    if not outlier_sigma > 0 or not max_residual_px > 0:
        raise ValueError(f"outlier_sigma and max_residual_px must be > 0, got {outlier_sigma}, {max_residual_px}")
    if min_stars_per_frame < 2:
        raise ValueError(f"min_stars_per_frame must be >= 2, got {min_stars_per_frame}")


def _collect_frames(frames, min_stars_per_frame: int):
    """Validate every frame: one FrameReport per input, and (input index, px, r, R_init, sigma) of the usable ones."""
    reports: list[FrameReport] = []
    data = []
    for i, fm in enumerate(frames):
        name = getattr(fm, "name", f"#{i}")
        try:
            px, r, R0, sig = check_frame(fm)
        except ValueError as exc:
            n = _safe_len(fm)
            reports.append(FrameReport(str(name), False, f"invalid input: {exc}", n, np.zeros(n, bool)))
            continue
        hip = None if fm.hip is None else np.asarray(fm.hip).copy()
        rep = FrameReport(str(name), False, "", px.shape[0], np.zeros(px.shape[0], bool), hip=hip)
        reports.append(rep)
        if px.shape[0] < min_stars_per_frame:
            rep.reason = f"only {px.shape[0]} matched stars (need >= {min_stars_per_frame})"
            continue
        data.append((i, px, r, R0, sig))
    if not data:
        raise CalibrationError("no usable frame: " + "; ".join(f"{r.name}: {r.reason}" for r in reports))
    return reports, data


def _stack(data, P: int):
    """All usable frames' stars as one StackedStars, and the initial attitudes (K, 3, 3)."""
    K = len(data)
    stars = StackedStars(
        np.concatenate([d[1] for d in data]),
        np.concatenate([d[2] for d in data]),
        np.concatenate([np.full(d[1].shape[0], k) for k, d in enumerate(data)]).astype(int),
        np.concatenate([d[4] for d in data]),
        K,
    )
    n_total = stars.px.shape[0]
    if 2 * n_total <= P + 3 * K:
        raise CalibrationError(
            f"too few stars to constrain the model: {n_total} stars in {K} frames give "
            f"{2 * n_total} residuals for {P + 3 * K} unknowns ({P} intrinsics + 3 per frame)"
        )
    return stars, np.array([d[3] for d in data])


def _covariance(fit: _Fit, p, R_ref, use, active, dof: int, scale_covariance: bool):
    """chi², the intrinsics' covariance (attitudes marginalised, priors added), 1σ, the marginal information of
    the stars and the condition number of the posterior information (scaled to unit diagonal)."""
    sub, R_sub = _subproblem(fit.stars, use, active, R_ref)
    x = np.concatenate([p, np.zeros(3 * sub.n_frames)])
    res, J_intr, J_rot = residuals_and_jacobian(x, sub, fit.layout, fit.base, R_sub)
    chi2 = float(res @ res)
    s2 = chi2 / dof if scale_covariance else 1.0
    mi = marginal_information(J_intr, J_rot, sub.frame, sub.n_frames)
    if fit.prior is None:
        cov, cond = mi.covariance * s2, mi.condition_number
    else:
        cov, cond = _posterior_covariance(mi.information / s2 + fit.prior.information(fit.layout.size))
    return chi2, cov, np.sqrt(np.clip(np.diag(cov), 0, None)), mi, cond


def _determination_reasons(
    p, sig, cond: float, frame_rank_ok: bool, names, dof: int, n_use: int, K_use: int, limits: tuple, with_prior=()
) -> list[str]:
    """Why the estimate is not determined (empty when it is); terms held by a prior are judged by it."""
    min_dof, max_sigma_f_rel, max_sigma_pp_px = limits
    reasons = []
    if dof < min_dof:
        reasons.append(
            f"only {dof} residual degrees of freedom ({n_use} stars in {K_use} frames; need >= {min_dof}): "
            "the uncertainties cannot be estimated"
        )
    if not np.isfinite(cond) or not frame_rank_ok:
        reasons.append(
            "the intrinsics are not determined by these stars (singular information matrix: "
            "too few stars or degenerate geometry)"
        )
        return reasons
    sf = sig[0] / p[0]
    if sf > max_sigma_f_rel:
        reasons.append(f"sigma_f/f = {sf:.2g} exceeds {max_sigma_f_rel:.2g}")
    for n in ("cx", "cy"):
        if n in names and n not in with_prior and sig[names.index(n)] > max_sigma_pp_px:
            reasons.append(f"sigma_{n} = {sig[names.index(n)]:.3g} px exceeds {max_sigma_pp_px:.3g} px")
    return reasons


def _fill_frame_reports(reports, data, frame, use, active, frame_reason, R_ref, res_px, init_cam: Camera):
    """Per-frame attitude, residuals before/after and RMS into ``reports``; the inliers' residuals (before, after)."""
    before_all, after_all = [], []
    for k, (i, px, r, R0, _) in enumerate(data):
        rep = reports[i]
        sel = frame == k
        inl = use[sel]
        rep.inlier = inl.copy()
        rep.used = bool(active[k])
        if not rep.used:
            rep.reason = frame_reason[k] or "rejected"
            rep.inlier[:] = False
            continue
        rep.R_cam_icrs = R_ref[k].copy()
        rep.residuals_after_px = res_px[sel].copy()
        R_b = solve_wahba_svd(init_cam.unproject(px[inl]), r[inl]) if inl.sum() >= 2 else R0
        rep.residuals_before_px = init_cam.project(r @ R_b.T) - px
        rep.rms_before_px = _rms(rep.residuals_before_px[inl])
        rep.rms_after_px = _rms(rep.residuals_after_px[inl])
        before_all.append(rep.residuals_before_px[inl])
        after_all.append(rep.residuals_after_px[inl])
    return before_all, after_all


# ---- helpers ------------------------------------------------------------------
def _safe_len(fm) -> int:
    try:
        return int(np.asarray(fm.px).reshape(-1, 2).shape[0])
    except Exception:
        return 0


def _rms(res) -> float:
    res = np.asarray(res, float)
    return float(np.sqrt(np.mean(res**2))) if res.size else float("nan")
