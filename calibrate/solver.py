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

from dataclasses import dataclass, field

import mrcal
import numpy as np
from scipy.optimize import least_squares

from startrack.attitude import solve_wahba_svd
from startrack.calibrate.covariance import marginal_information
from startrack.calibrate.matches import CalibrationError, FrameMatches, check_frame
from startrack.calibrate.model import (
    IntrinsicsLayout,
    StackedStars,
    assemble_jacobian,
    convert_intrinsics,
    lensmodel_of,
    residuals_and_jacobian,
)
from startrack.calibrate.result import CalibrationResult, FrameReport
from startrack.camera import Camera
from startrack.geometry import rotation_exp

_MAD_TO_SIGMA = 1.4826
_SPARSE_ABOVE = 25_000  # Jacobian entries above which the sparse (LSMR) path is used (measured faster)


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


#: default 1σ of the priors on distortion terms (centred on the starting camera's): radial terms
#: k1..k6 0.05, tangential p1, p2 and thin-prism s1..s4 0.01
DISTORTION_PRIOR_SIGMA = {
    "k1": 0.05,
    "k2": 0.05,
    "k3": 0.05,
    "k4": 0.05,
    "k5": 0.05,
    "k6": 0.05,
    "p1": 0.01,
    "p2": 0.01,
    "s1": 0.01,
    "s2": 0.01,
    "s3": 0.01,
    "s4": 0.01,
}


def distortion_prior_sigma(names, prior_distortion=None) -> dict:
    """1σ of the prior of every distortion term among ``names`` (see :func:`calibrate_camera`)."""
    terms = [n for n in names if n in DISTORTION_PRIOR_SIGMA]
    if prior_distortion is None:
        return {n: DISTORTION_PRIOR_SIGMA[n] for n in terms}
    if isinstance(prior_distortion, dict):
        out = {n: float(prior_distortion.get(n, DISTORTION_PRIOR_SIGMA[n])) for n in terms}
    else:
        out = {n: float(prior_distortion) for n in terms}
    if not all(v > 0 for v in out.values()):
        raise ValueError(f"prior_distortion must be > 0, got {prior_distortion!r}")
    return out


def _weak_terms(
    result: CalibrationResult, layout, max_sigma_pp_px: float, pp_sigma: float, dist_sigma: dict, given: dict
):
    """Priors ({name: 1σ}) for the weakly determined terms of ``result``, and a warning per group."""
    sig = result.sigma
    weak, notes = {}, []
    pp = [n for n in ("cx", "cy") if n in layout.names and n not in given]
    if pp and any(not np.isfinite(sig[n]) or sig[n] > max_sigma_pp_px for n in pp):
        weak.update({n: pp_sigma for n in pp})
        worst = max(sig[n] for n in pp)
        notes.append(
            f"the principal point is weakly determined by these stars (sigma {worst:.3g} px > "
            f"{max_sigma_pp_px:.3g} px without a prior): fitted with a prior, nominal ± {pp_sigma:.3g} px"
        )
    bad = [n for n, s in dist_sigma.items() if n not in given and (not np.isfinite(sig[n]) or sig[n] > s)]
    if bad:
        weak.update({n: dist_sigma[n] for n in bad})
        notes.append(
            "distortion terms weakly determined (sigma above the prior's): "
            + ", ".join(f"{n} (sigma {sig[n]:.3g})" for n in bad)
            + "; fitted with priors "
            + ", ".join(f"{n} = nominal ± {dist_sigma[n]:.3g}" for n in bad)
        )
    return weak, notes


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


@dataclass(frozen=True)
class _Prior:
    """Gaussian priors on some free intrinsics: rows ``s·(p[idx] - mean) / sigma`` of the whitened problem."""

    idx: np.ndarray
    mean: np.ndarray
    sigma: np.ndarray
    names: tuple

    @classmethod
    def of(cls, layout: IntrinsicsLayout, base, sigma_by_name: dict) -> _Prior | None:
        if not sigma_by_name:
            return None
        names = tuple(n for n in layout.names if n in sigma_by_name)
        idx = np.array([layout.names.index(n) for n in names])
        p0 = layout.pack(base)
        return cls(idx, p0[idx], np.array([float(sigma_by_name[n]) for n in names]), names)

    def rows(self, p, scale: float) -> np.ndarray:
        return scale * (np.asarray(p)[self.idx] - self.mean) / self.sigma

    def jacobian(self, n_cols: int, scale: float) -> np.ndarray:
        J = np.zeros((self.idx.size, n_cols))
        J[np.arange(self.idx.size), self.idx] = scale / self.sigma
        return J

    def information(self, P: int) -> np.ndarray:
        """Prior information (P, P) in the parameters' own units (1/σ² on the diagonal)."""
        out = np.zeros((P, P))
        out[self.idx, self.idx] = 1.0 / self.sigma**2
        return out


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
@dataclass
class _Fit:
    """The fixed parts of the least-squares problem: stars, parameterisation and solver options."""

    stars: StackedStars
    layout: IntrinsicsLayout
    base: np.ndarray
    loss: str
    max_iterations: int
    callback: object
    sparse: bool | None
    history: list = field(default_factory=list)
    prior: _Prior | None = None
    prior_scale: float = 1.0

    def residuals(self, p, R_ref):
        """Whitened and pixel residuals (M, 2) of every star, and whether it is in front of the camera."""
        return _all_residuals(p, self.stars, self.layout, self.base, R_ref)

    def solve(self, p, R_ref, use, active, loss, f_scale, rnd, stage):
        """One least-squares fit over the stars ``use`` of the ``active`` frames."""
        return _solve(
            p,
            R_ref,
            self.stars,
            use,
            active,
            self.layout,
            self.base,
            loss,
            f_scale,
            self.max_iterations,
            self.history,
            rnd,
            stage,
            self.callback,
            self.sparse,
            self.prior,
            self.prior_scale,
        )


@dataclass(frozen=True)
class _Rejection:
    """Outlier-rejection thresholds (see :func:`calibrate_camera`)."""

    outlier_sigma: float
    max_residual_px: float
    min_stars_per_frame: int
    min_inlier_fraction: float
    min_dof: int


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


def _anneal(fit: _Fit, p, R_ref, max_rounds: int):
    """Robust rounds with the loss scale shrinking to the residual scale until it settles.

    The initial residuals are dominated by the wrong camera and attitudes, not by noise:
    no star is judged before this settles. Returns p, R_ref, the scale, the in-front mask
    and the last round number.
    """
    active = np.ones(fit.stars.n_frames, bool)
    res_w, _, front = fit.residuals(p, R_ref)
    inlier = front.copy()
    if not inlier.any():
        raise CalibrationError("no matched star is in front of the camera with the initial attitudes (R_init)")
    scale = _robust_scale(res_w[inlier])
    rnd = 0
    for rnd in range(max_rounds):
        fit.prior_scale = max(scale, 1e-6)
        p, R_ref = fit.solve(p, R_ref, inlier, active, fit.loss, max(scale, 1e-6), rnd, "robust")
        res_w, _, front = fit.residuals(p, R_ref)
        inlier = front
        new_scale = _robust_scale(res_w[inlier]) if inlier.any() else scale
        settled = new_scale > 0.7 * scale
        scale = new_scale
        if settled:
            break
    return p, R_ref, scale, front, rnd


def _reject_frames(stars: StackedStars, new_inlier, active, frame_reason, rej: _Rejection):
    """Frames left with too few inliers (or too small an inlier fraction) are deactivated, with a reason."""
    new_active = active.copy()
    for k in np.flatnonzero(active):
        sel = stars.frame == k
        n_in, n = int(new_inlier[sel].sum()), int(sel.sum())
        if n_in < rej.min_stars_per_frame:
            new_active[k], frame_reason[k] = (
                False,
                (f"only {n_in} of {n} stars fit the camera (need >= {rej.min_stars_per_frame})"),
            )
        elif n_in < rej.min_inlier_fraction * n:
            new_active[k], frame_reason[k] = (
                False,
                (f"only {n_in} of {n} stars fit the camera (< {rej.min_inlier_fraction:.0%}): misidentified?"),
            )
    return new_active


def _reject_outliers(fit: _Fit, rej: _Rejection, p, R_ref, scale, front, rnd: int, max_rounds: int):
    """Reject stars (re-admitting those that fit again) and frames left with too few, re-solve, repeat.

    Returns p, R_ref, the stars used (M,) bool, the active frames (K,) bool and each frame's rejection reason.
    """
    stars, P = fit.stars, fit.layout.size
    active = np.ones(stars.n_frames, bool)
    frame_reason = [""] * stars.n_frames
    inlier = front
    res_w, res_px, front = fit.residuals(p, R_ref)
    for rnd in range(rnd + 1, rnd + 1 + max_rounds):  # noqa: B020 (continues the round count of _anneal)
        use = inlier & active[stars.frame]
        n_used, k_used = int(use.sum()), int(np.unique(stars.frame[use]).size)
        dof_round = 2 * n_used - P - 3 * k_used
        if dof_round < rej.min_dof:
            break  # too few residual degrees of freedom to tell outliers from noise
        # the fitted residuals are smaller than the noise by sqrt(dof / m): undo that bias
        scale = _robust_scale(res_w[use]) * np.sqrt(2 * n_used / dof_round)
        norm_w = np.hypot(res_w[:, 0], res_w[:, 1])
        norm_px = np.hypot(res_px[:, 0], res_px[:, 1])
        new_inlier = front & (norm_w <= max(rej.outlier_sigma * scale, 1e-6)) & (norm_px <= rej.max_residual_px)
        new_active = _reject_frames(stars, new_inlier, active, frame_reason, rej)
        stable = np.array_equal(new_inlier & new_active[stars.frame], use) and np.array_equal(new_active, active)
        inlier, active = new_inlier, new_active
        if stable or not (inlier & active[stars.frame]).any():
            break
        p, R_ref = fit.solve(p, R_ref, inlier & active[stars.frame], active, fit.loss, max(scale, 1e-6), rnd, "robust")
        res_w, res_px, front = fit.residuals(p, R_ref)
    return p, R_ref, inlier & active[stars.frame], active, frame_reason


def _check_final_set(use, active, P: int, reports, data, frame_reason) -> int:
    """Residual degrees of freedom of the final inlier set (raises when nothing or too little is left)."""
    if not active.any() or not use.any():
        raise CalibrationError(
            "every frame was rejected: "
            + "; ".join(f"{reports[d[0]].name}: {frame_reason[k]}" for k, d in enumerate(data))
        )
    n_use, K_use = int(use.sum()), int(active.sum())
    dof = 2 * n_use - P - 3 * K_use
    if dof <= 0:
        raise CalibrationError(
            f"too few stars to constrain the model after outlier rejection: {n_use} stars in "
            f"{K_use} frames give {2 * n_use} residuals for {P + 3 * K_use} unknowns"
        )
    return dof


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


def _posterior_covariance(info):
    """Inverse of an information matrix in unit-diagonal form, and its condition number (inf when singular)."""
    P = info.shape[0]
    d = np.sqrt(np.clip(np.diag(info), 0, None))
    if np.any(d == 0):
        return np.full((P, P), np.inf), float("inf")
    n = info / np.outer(d, d)
    ev = np.linalg.eigvalsh(0.5 * (n + n.T))
    cond = float(ev[-1] / ev[0]) if ev[0] > 0 else float("inf")
    if not np.isfinite(cond) or cond > 1e14:
        return np.full((P, P), np.inf), float("inf")
    cov = np.linalg.inv(n) / np.outer(d, d)
    return 0.5 * (cov + cov.T), cond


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


def _robust_scale(res_w) -> float:
    """Per-axis standard deviation from the median absolute residual (robust to outliers)."""
    return float(_MAD_TO_SIGMA * np.median(np.abs(res_w)))


def _all_residuals(p, stars: StackedStars, layout, base, R_ref):
    """Whitened and pixel residuals (M, 2) of every star, and whether it is in front of the camera."""
    intr = layout.unpack(p, base)
    v = np.einsum("mij,mj->mi", R_ref[stars.frame], stars.r_icrs)
    q = np.asarray(mrcal.project(np.ascontiguousarray(v), layout.lensmodel, intr))
    res_px = q - stars.px
    front = v[:, 2] > 0
    res_px[~front] = np.inf
    return res_px / stars.sigma_px[:, None], res_px, front


def _subproblem(stars: StackedStars, use, active, R_ref):
    """The stars in ``use`` with frames re-indexed over the active frames."""
    idx = np.cumsum(active) - 1
    sub = stars.subset(use)
    sub.frame = idx[sub.frame]
    sub.n_frames = int(active.sum())
    return sub, R_ref[active]


def _solve(
    p,
    R_ref,
    stars,
    use,
    active,
    layout,
    base,
    loss,
    f_scale,
    max_iterations,
    history,
    rnd,
    stage,
    callback,
    sparse,
    prior=None,
    prior_scale=1.0,
):
    """One least-squares fit over the used stars; returns the intrinsics and the re-centred attitudes."""
    sub, R_sub = _subproblem(stars, use, active, R_ref)
    P = layout.size
    n = P + 3 * sub.n_frames
    use_sparse = (2 * len(sub.frame) * n > _SPARSE_ABOVE) if sparse is None else bool(sparse)
    cache = {}

    def fun(x):
        res, Ji, Jr = residuals_and_jacobian(x, sub, layout, base, R_sub)
        cache["x"], cache["J"] = x.copy(), (Ji, Jr)
        if prior is None:
            return res
        return np.concatenate([res, prior.rows(x[:P], prior_scale)])

    def jac(x):
        if "x" not in cache or not np.array_equal(cache["x"], x):
            fun(x)
        Ji, Jr = cache["J"]
        J = assemble_jacobian(Ji, Jr, sub.frame, sub.n_frames, use_sparse)
        if prior is None:
            return J
        Jp = prior.jacobian(n, prior_scale)
        if use_sparse:
            from scipy.sparse import csr_matrix, vstack

            return vstack([J, csr_matrix(Jp)], format="csr")
        return np.vstack([J, Jp])

    def cb(intermediate_result):
        intr = layout.unpack(intermediate_result.x[:P], base)
        n_done = sum(1 for h in history if h["round"] == rnd and h["stage"] == stage)
        rec = {
            "round": int(rnd),
            "stage": stage,
            "iteration": n_done,
            "f_px": float(0.5 * (intr[0] + intr[1])),
            "fx_px": float(intr[0]),
            "fy_px": float(intr[1]),
            "cx_px": float(intr[2]),
            "cy_px": float(intr[3]),
            "cost": float(intermediate_result.cost),
        }
        history.append(rec)
        if callback is not None:
            callback(rec)

    x0 = np.concatenate([p, np.zeros(3 * sub.n_frames)])
    # tight LSMR tolerances: the default ones give inexact steps and hundreds of iterations
    kw = dict(tr_solver="lsmr", tr_options={"atol": 1e-12, "btol": 1e-12}) if use_sparse else {}
    sol = least_squares(
        fun,
        x0,
        jac=jac,
        method="trf",
        loss=loss,
        f_scale=f_scale,
        x_scale="jac",
        max_nfev=max_iterations,
        ftol=1e-12,
        xtol=1e-12,
        gtol=1e-12,
        callback=cb,
        **kw,
    )
    p_new = sol.x[:P]
    omega = sol.x[P:].reshape(-1, 3)
    R_new = R_ref.copy()
    R_new[active] = rotation_exp(omega) @ R_sub
    # keep the attitudes exact rotations after re-centring
    U, _, Vt = np.linalg.svd(R_new)
    return p_new, U @ Vt
