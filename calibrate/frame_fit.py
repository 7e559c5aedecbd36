"""Single-frame fits of the attitude and camera terms to one frame's identified stars, and their model choice.

:func:`fit_frame_model` is the weighted, robust (Huber) fit of the attitude and, optionally, f and the
principal point, with a Gaussian prior on each camera term and an honest covariance; :func:`select_frame_model`
frees the principal point only when an F-test asks for it (the final fit of identification). The same
measurement model as the multi-frame :func:`startrack.calibrate.calibrate_camera`
(:func:`startrack.calibrate.model.residuals_and_jacobian`: mrcal projection and gradients, one left rotation
increment of the attitude), solved by Gauss–Newton steps; for a pinhole camera each fit is one compiled call
(:mod:`startrack.calibrate.frame_fit_kernels`). The chain's in-frame refit, :func:`fit_frame`, is
:mod:`startrack.calibrate.frame_refit` (one camera fitter for in-frame and multi-frame fits,
docs/architecture.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from startrack.calibrate.frame_fit_kernels import FIT_BAD_SIGMA, FIT_BEHIND, FIT_NOT_FINITE
from startrack.calibrate.model import IntrinsicsLayout, projection_residuals
from startrack.camera import Camera
from startrack.geometry import rotation_exp

#: prior degrees of freedom of the ``"shrink"`` variance factor (:func:`fit_frame_model`): the stated σ
#: counts as much as this many residuals
SHRINK_PRIOR_DOF = 4.0
#: the ``"shrink"`` fits' Huber threshold follows the residuals' robust scale down to this fraction of
#: the stated σ (:func:`_huber_weights`)
HUBER_MIN_SCALE = 0.25


def _check_shapes(px, r_icrs, R_init, sigma_px, prior_pp_px):
    """(M, 2) pixels, (M, 3) vectors and a 3×3 matrix as float arrays, their shapes and the scalars checked."""
    q = np.asarray(px, float)
    r = np.asarray(r_icrs, float)
    R = np.asarray(R_init, float)
    if q.ndim != 2 or q.shape[1] != 2 or q.shape[0] < 3:
        raise ValueError(f"px must be (M, 2) with M >= 3 stars, got shape {q.shape}")
    if r.shape != (q.shape[0], 3):
        raise ValueError(f"r_icrs must be ({q.shape[0]}, 3) like px, got shape {r.shape}")
    if R.shape != (3, 3):
        raise ValueError(f"R_init must be (3, 3), got shape {R.shape}")
    if not sigma_px > 0:
        raise ValueError(f"sigma_px must be > 0, got {sigma_px}")
    if prior_pp_px is not None and not prior_pp_px > 0:
        raise ValueError(f"prior_pp_px must be > 0 (or None for the default), got {prior_pp_px}")
    return q, r, R


def _normalised(q, r, R):
    """Finite inputs checked, the vectors to unit norm, ``R`` to the nearest rotation, no star behind the
    camera (the same arithmetic as the compiled ``frame_fit_kernels._checked_frame``)."""
    if not (np.isfinite(q).all() and np.isfinite(r).all() and np.isfinite(R).all()):
        _refuse(FIT_NOT_FINITE)
    r = r / np.linalg.norm(r, axis=1, keepdims=True)
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    if np.any(r @ R[2] <= 0):  # the boresight component, (r @ R.T)[:, 2]
        _refuse(FIT_BEHIND)
    return q, r, R


#: the messages of the inputs a fit refuses, by the codes the compiled fit returns
_REFUSALS = {
    FIT_NOT_FINITE: "px, r_icrs and R_init must be finite",
    FIT_BEHIND: "a star is behind the camera with R_init (r_icrs · boresight <= 0)",
    FIT_BAD_SIGMA: "sigma_px must be finite and > 0",
}


def _refuse(code: int):
    raise ValueError(_REFUSALS[code])


def _linearise(layout: IntrinsicsLayout, base, p, R, q, r, sigma_px):
    """Whitened residuals (2M,) and Jacobian (2M, P + 3) in the free intrinsics and a left rotation increment ω.

    The measurement model of :func:`startrack.calibrate.model.residuals_and_jacobian` at ω = 0
    (``R ← exp([ω×]) R``, so dv/dω = -[v×]), without its per-frame bookkeeping.
    """
    v = r @ R.T
    res, J_intr, dq_dv, w = projection_residuals(layout, layout.unpack(p, base), v, q, sigma_px)
    m = v.shape[0]
    minus_skew_v = np.zeros((m, 3, 3))
    minus_skew_v[:, 0, 1], minus_skew_v[:, 0, 2], minus_skew_v[:, 1, 2] = v[:, 2], -v[:, 1], v[:, 0]
    minus_skew_v[:, 1, 0], minus_skew_v[:, 2, 0], minus_skew_v[:, 2, 1] = -v[:, 2], v[:, 1], -v[:, 0]
    J_rot = (dq_dv @ minus_skew_v) * w[:, None, None]
    return res, np.concatenate([J_intr, J_rot], axis=2).reshape(2 * m, -1)


def _gauss_newton_step(J, res) -> np.ndarray:
    """The least-squares step ``-argmin |J δ + res|`` through column-scaled normal equations.

    Scaling every column to unit norm keeps the normal matrix well conditioned (f in px and the
    rotation in rad differ by ~10⁴); a fraction of lstsq's cost for these few columns.
    """
    scale = np.sqrt(np.einsum("ij,ij->j", J, J))
    scale[scale == 0] = 1.0
    Js = J / scale
    try:
        return -np.linalg.solve(Js.T @ Js, Js.T @ res) / scale
    except np.linalg.LinAlgError:
        return -np.linalg.lstsq(J, res, rcond=None)[0]


@dataclass
class FrameFit:
    """A weighted, robust single-frame fit of the attitude and (some) pinhole terms, with covariance.

    Attributes
    ----------
    camera : Camera
        The camera the attitude refers to (the starting one with the fitted terms replaced).
    R_cam_icrs : (3, 3)
        Fitted attitude, ICRS → camera.
    names : tuple of str
        The free parameters in covariance order: the fitted intrinsics among ``f``, ``cx``,
        ``cy`` (px), then ``wx``, ``wy``, ``wz``, a small rotation about the camera x, y, z
        axes (rad; ``R ← exp([w×]) R``).
    covariance : (P, P)
        Their covariance (px², px·rad, rad²), scaled up by ``scale²`` when the residuals
        exceed the stated centroid errors.
    chi2 : float
        Weighted sum of squared whitened residuals of the stars (prior terms excluded).
    dof : int
        ``2 M`` minus the free parameters.
    scale : float
        ``max(1, sqrt(chi2 / dof))``: the factor applied to the σ of the covariance.
    rms_px : float
        RMS pixel residual (norm per star), px.
    weights : (M,)
        The robust (Huber) weight of each star, 1 for a star within ``huber_k`` σ.
    marginal_rotation_covariance_rad2 : (3, 3) or None
        Set by :func:`select_frame_model` when it held camera terms: the expected squared
        error of this attitude with the held terms uncertain as their priors state (see
        :attr:`attitude_covariance_rad2`); None when every term was fitted.
    held_fit : FrameFit or None
        Set by :func:`select_frame_model` when it freed the principal point: the fit it made with
        the principal point held (the alternative the F-test rejected), so that an answer can be
        tested under both models (the false-match test: ``Solver.acceptance_of``).
    """

    camera: Camera
    R_cam_icrs: np.ndarray
    names: tuple
    covariance: np.ndarray
    chi2: float
    dof: int
    scale: float
    rms_px: float
    weights: np.ndarray
    marginal_rotation_covariance_rad2: np.ndarray | None = None
    held_fit: FrameFit | None = None

    @property
    def rotation_covariance_rad2(self) -> np.ndarray:
        """3×3 covariance of the small rotation about the camera x, y, z axes (rad²), marginal over the
        fitted camera terms (their correlation with the attitude included), conditional on the held ones."""
        return self.covariance[-3:, -3:]

    @property
    def attitude_covariance_rad2(self) -> np.ndarray:
        """The attitude's honest 3×3 covariance (rad², camera axes): marginal over every camera term.

        With every pinhole term fitted this is :attr:`rotation_covariance_rad2`. When
        :func:`select_frame_model` held the principal point (or f) at the camera's value, a
        true axis elsewhere biases the attitude, which the conditional covariance does not
        cover; the held terms are then marginalised over their posterior instead (the fit
        with every term free and the stated priors), and the difference between this
        attitude and that fit's is added: ``C_full + Δw Δwᵀ``, the posterior expected squared
        error of the held attitude.
        """
        m = self.marginal_rotation_covariance_rad2
        return self.rotation_covariance_rad2 if m is None else m

    def sigma_of(self, name: str) -> float:
        """1σ of a free parameter (px or rad); 0 for one that was not fitted."""
        if name not in self.names:
            return 0.0
        i = self.names.index(name)
        return float(np.sqrt(max(self.covariance[i, i], 0.0)))


def fit_frame_model(
    px,
    r_icrs,
    R_init,
    camera: Camera,
    *,
    sigma_px,
    fit_focal: bool = True,
    fit_principal_point: bool = False,
    prior_pp_px: float | None = None,
    prior_f_px: float | None = None,
    huber_k: float = 3.0,
    iterations: int = 10,
    rescale: str = "up",
) -> FrameFit:
    """Fit the attitude and, optionally, f and the principal point to one frame's stars, robustly.

    Gauss–Newton on calibrate's measurement model (mrcal projection), each star weighted by
    its own ``sigma_px`` and by a Huber weight (iteratively reweighted: a star whose whitened
    residual norm exceeds ``huber_k`` counts as ``huber_k / |e|``), with a Gaussian prior of
    1σ ``prior_pp_px`` on the principal point when it is fitted.

    Parameters
    ----------
    px : (M, 2)
        Pixel coordinates of the stars (as read with ``camera``), px.
    r_icrs : (M, 3)
        Their catalogue unit vectors.
    R_init : (3, 3)
        Starting ``R_cam_icrs``.
    camera : Camera
        Starting camera; fy/fx and distortion are kept.
    sigma_px : float or (M,)
        1σ centroid error per image axis, px.
    fit_focal, fit_principal_point : bool
        Which pinhole terms are free (the rotation always is).
    prior_pp_px : float, optional
        Prior 1σ of the principal point (default 5 % of half the width).
    prior_f_px : float, optional
        Prior 1σ (px) of a Gaussian prior holding f near the starting one when it is fitted;
        None: no prior.
    huber_k : float
        Huber threshold in σ (``inf``: plain least squares).
    rescale : {"up", "both", "shrink"}
        How the covariance follows the residuals: ``"up"`` scales it up when χ²/dof > 1
        (the stated σ is a floor); ``"both"`` by χ²/dof either way (the stated σ is only a
        starting guess: the a-posteriori variance factor); ``"shrink"`` by
        ``(χ² + ν₀) / (dof + ν₀)`` with ν₀ = :data:`SHRINK_PRIOR_DOF`: the residuals' variance
        factor pulled towards 1 when there are few of them (a stated σ believed to within a
        factor, e.g. a centroider's σ with a systematic floor); its Huber threshold then follows
        the residuals' robust scale as well (:func:`_huber_weights`).

    Returns
    -------
    FrameFit
    """
    if rescale not in ("up", "both", "shrink"):
        raise ValueError(f"rescale must be 'up', 'both' or 'shrink', got {rescale!r}")
    q, r, R = _check_shapes(px, r_icrs, R_init, 1.0, prior_pp_px)
    m = q.shape[0]
    sig = np.asarray(sigma_px, float)
    sig = sig.copy() if sig.shape == (m,) else np.broadcast_to(sig, (m,)).copy()
    if prior_f_px is not None and not prior_f_px > 0:
        raise ValueError(f"prior_f_px must be > 0 (or None), got {prior_f_px}")
    pp = float(prior_pp_px) if prior_pp_px is not None else 0.05 * camera.width_px / 2
    prior = (pp if fit_principal_point else None, prior_f_px if fit_focal else None, fit_focal)
    layout = IntrinsicsLayout(
        camera.lensmodel, False, fit_principal_point, camera.fy_px / camera.fx_px, fit_distortion=False
    )
    keep = np.empty(layout.size + 3, bool)
    keep.fill(True)
    keep[0] = fit_focal  # column 0 is f
    names = tuple(n for n, k in zip(layout.names + ("wx", "wy", "wz"), keep) if k)
    base = np.array(camera.intrinsics, float)
    p = layout.pack(base)
    adaptive = rescale == "shrink"
    fast = _fit_frame_compiled(layout, base, p, R, q, r, sig, prior, keep, huber_k, adaptive, iterations, rescale)
    if fast is not None:
        p, R, res, wts, chi2, cov, scale, rms, dof = fast
    else:  # another lens model, or a singular step: the numpy loop
        q, r, R = _normalised(q, r, R)
        if not (np.isfinite(sig) & (sig > 0)).all():
            _refuse(FIT_BAD_SIGMA)
        fit = _iterate_numpy(layout, base, p, R, q, r, sig, prior, keep, huber_k, adaptive, iterations)
        p, R, res, wts, chi2, cov = fit
        dof = max(2 * m - int(np.count_nonzero(keep)), 1)
        scale = float(np.sqrt(chi2 / dof))
        if rescale == "up":
            scale = max(1.0, scale)
        elif rescale == "shrink":
            scale = float(np.sqrt((chi2 + SHRINK_PRIOR_DOF) / (dof + SHRINK_PRIOR_DOF)))
        cov = cov * scale**2
        d = res.reshape(m, 2) * sig[:, None]
        rms = float(np.sqrt(np.add.reduce(d[:, 0] ** 2 + d[:, 1] ** 2) / m))  # np.mean(np.sum(d**2, 1)), its sums
    return FrameFit(
        camera=camera.with_intrinsics(layout.unpack(p, base)),
        R_cam_icrs=R,
        names=names,
        covariance=cov,
        chi2=chi2,
        dof=dof,
        scale=scale,
        rms_px=rms,
        weights=wts,
    )


def _iterate_numpy(layout, base, p, R, q, r, sig, prior, keep, huber_k, adaptive, iterations):
    """:func:`fit_frame_model`'s iterations in numpy (any lens model) and, at their solution, the whitened
    residuals, Huber weights, χ² and the unscaled covariance: ``(p, R, res, wts, χ², cov)``."""
    p0 = p.copy()
    P = layout.size
    for _ in range(iterations):
        res, J = _linearise(layout, base, p, R, q, r, sig)
        wts = _huber_weights(res, huber_k, adaptive=adaptive)
        sw = np.repeat(np.sqrt(wts), 2)
        res, J = res * sw, J[:, keep] * sw[:, None]
        res, J = _with_prior(res, J, p, p0, prior)
        step = np.zeros(P + 3)
        step[keep] = _gauss_newton_step(J, res)
        p = p + step[:P]
        R = rotation_exp(step[P:]) @ R
        if np.max(np.abs(step[:P]), initial=0.0) < 1e-7 and np.linalg.norm(step[P:]) < 1e-11:
            break
    res, J = _linearise(layout, base, p, R, q, r, sig)
    wts = _huber_weights(res, huber_k, adaptive=adaptive)
    sw = np.repeat(np.sqrt(wts), 2)
    chi2 = float(np.sum((res * sw) ** 2))
    _, Jw = _with_prior(res * sw, J[:, keep] * sw[:, None], p, p0, prior)
    return p, R, res, wts, chi2, _covariance(Jw)


def _covariance(Jw) -> np.ndarray:
    """``(JᵀJ)⁺`` through unit-norm columns: f and cx, cy (px) against the rotation (rad) make the
    plain normal matrix so ill-conditioned that its pseudo-inverse is asymmetric at ~10⁻⁶ (roundoff)."""
    col = np.sqrt(np.einsum("ij,ij->j", Jw, Jw))
    col[col == 0] = 1.0
    Js = Jw / col
    C = np.linalg.pinv(Js.T @ Js) / np.outer(col, col)
    return 0.5 * (C + C.T)


def _kernel_args(layout, base, p, R, q, r, sig, prior, keep, huber_k, adaptive) -> tuple:
    """The leading arguments the pinhole kernels share (contiguous arrays; -1 for an absent prior)."""
    pp, pf, _ = prior
    return (
        np.ascontiguousarray(q),
        np.ascontiguousarray(r),
        np.ascontiguousarray(R),
        np.ascontiguousarray(sig),
        np.ascontiguousarray(p, dtype=float),
        float(layout.aspect),
        float(base[2]),
        float(base[3]),
        bool(layout.fit_principal_point),
        np.ascontiguousarray(keep),
        -1.0 if pp is None else float(pp),
        -1.0 if pf is None else float(pf),
        float(huber_k),
        bool(adaptive),
        float(HUBER_MIN_SCALE),
    )


def _compiled_layout(layout) -> bool:
    """Whether the pinhole kernels fit ``layout``: a pinhole camera, one focal length, no distortion terms."""
    return layout.lensmodel == "LENSMODEL_PINHOLE" and not layout.separate_fxfy and not layout.fit_distortion


def _fit_frame_compiled(layout, base, p, R, q, r, sig, prior, keep, huber_k, adaptive, iterations, rescale):
    """:func:`fit_frame_model` compiled for a pinhole camera in one call
    (:func:`startrack.calibrate.frame_fit_kernels._fit_frame_pinhole`: the inputs' checks and normalisation,
    the iterations, the solution's whitened residuals, Huber weights, χ², scaled covariance and RMS):
    ``(p, R, res, wts, χ², cov, scale, rms, dof)``, or None (another lens model, a singular step: the numpy
    loop). Raises ValueError for the inputs :func:`fit_frame_model` refuses."""
    if not _compiled_layout(layout):
        return None
    from startrack.calibrate.frame_fit_kernels import IRLS_DONE, IRLS_SINGULAR, RESCALE_CODES, _fit_frame_pinhole

    m, nk = q.shape[0], int(np.count_nonzero(keep))
    r_checked, R_checked = np.empty((m, 3)), np.empty((3, 3))
    p_out, R_out = np.empty_like(p), np.empty((3, 3))
    res, wts, cov, stats = np.empty(2 * m), np.empty(m), np.empty((nk, nk)), np.empty(4)
    status = _fit_frame_pinhole(
        *_kernel_args(layout, base, p, R, q, r, sig, prior, keep, huber_k, adaptive),
        int(iterations),
        1e-7,
        1e-11,
        RESCALE_CODES[rescale],
        float(SHRINK_PRIOR_DOF),
        r_checked,
        R_checked,
        p_out,
        R_out,
        res,
        wts,
        cov,
        stats,
    )
    if status == IRLS_SINGULAR:
        return None
    if status != IRLS_DONE:
        _refuse(status)
    chi2, scale, rms, dof = stats
    return p_out, R_out, res, wts, float(chi2), cov, float(scale), float(rms), int(dof)


def _huber_weights(res, k: float, adaptive: bool = False) -> np.ndarray:
    """Per-star Huber weights of whitened residuals (2M,) flattened star by star.

    ``adaptive``: the threshold is ``k`` times the residuals' robust scale (per axis, from the
    median squared norm: ``median χ²₂ = 1.386``), clipped to [:data:`HUBER_MIN_SCALE`, 1], for a
    stated σ that is an upper estimate (a centroid floor): outliers are then judged against the
    scatter the stars show, never more leniently than against the stated σ.
    """
    e = np.sqrt(np.sum(res.reshape(-1, 2) ** 2, axis=1))
    if adaptive and e.size:
        k = k * float(np.clip(np.sqrt(np.median(e**2) / 1.386), HUBER_MIN_SCALE, 1.0))
    with np.errstate(divide="ignore"):
        return np.where(e <= k, 1.0, k / np.maximum(e, 1e-300))


def _with_prior(res, J, p, p0, prior):
    """Append the prior rows to whitened residuals and Jacobian.

    ``prior``: ``(σ_pp or None, σ_f or None, f free)``; the principal point (cx, cy:
    packed columns 1, 2) and f (packed column 0) are held near ``p0`` by Gaussian priors
    of these 1σ (px) when not None (a term given a prior must be free). Among the kept
    columns f comes first when it is free, then cx, cy.
    """
    pp, pf, f_free = prior
    rows, vals = [], []
    i0 = 1 if f_free else 0
    if pf is not None:
        row = np.zeros(J.shape[1])
        row[0] = 1.0 / pf
        rows.append(row)
        vals.append((p[0] - p0[0]) / pf)
    if pp is not None:
        for k in (0, 1):
            row = np.zeros(J.shape[1])
            row[i0 + k] = 1.0 / pp
            rows.append(row)
            vals.append((p[1 + k] - p0[1 + k]) / pp)
    if not rows:
        return res, J
    return np.concatenate([res, vals]), np.vstack([J, rows])


def select_frame_model(
    px,
    r_icrs,
    R_init,
    camera: Camera,
    *,
    sigma_px,
    prior_pp_px: float,
    prior_f_px: float | None = None,
    min_stars_focal: int = 5,
    min_stars_pp: int = 5,
    alpha: float = 0.01,
    huber_k: float = 3.0,
    rescale: str = "up",
) -> FrameFit:
    """The single-frame model the stars support: rotation, + f, + principal point.

    f is fitted whenever at least ``min_stars_focal`` stars are given (it is nearly
    independent of the attitude, so it costs the attitude little). The principal point is
    freed (with its prior) only when that lowers χ² significantly, by an F-test at level
    ``alpha`` (2 more terms, the larger model's residual variance), with at least ``min_stars_pp`` stars:
    in one frame it is nearly degenerate with the attitude, and freeing it without need
    costs accuracy. Returns the chosen :class:`FrameFit`.

    The fit with every term free (f with the prior ``prior_f_px`` (1σ, px; None: none), the
    principal point with ``prior_pp_px``, both centred on ``camera``) is always made: when
    the chosen model holds a term, its :attr:`FrameFit.attitude_covariance_rad2` is
    marginalised over the held terms' stated uncertainty through that fit (a held axis
    that moved biases the attitude; the conditional covariance would not cover it).
    """
    m = np.asarray(px).shape[0]
    fit_f = m >= min_stars_focal
    kw = dict(sigma_px=sigma_px, huber_k=huber_k, rescale=rescale)
    base = fit_frame_model(px, r_icrs, R_init, camera, fit_focal=fit_f, fit_principal_point=False, **kw)
    full = fit_frame_model(
        px,
        r_icrs,
        base.R_cam_icrs,
        camera,
        fit_focal=True,
        fit_principal_point=True,
        prior_pp_px=prior_pp_px,
        prior_f_px=prior_f_px,
        **kw,
    )
    if m >= min_stars_pp and fit_f and _f_test_p_value(base, full, sigma_is_floor=rescale == "up") < alpha:
        full.held_fit = base
        return full
    base.marginal_rotation_covariance_rad2 = held_attitude_covariance_rad2(base.R_cam_icrs, full)
    return base


def held_attitude_covariance_rad2(R_held, full: FrameFit) -> np.ndarray:
    """Posterior expected squared error (rad², camera axes) of an attitude fitted with camera terms held.

    ``full`` is the fit with every term free under its prior; its attitude ``R_full`` and
    rotation covariance ``C`` are the posterior of the attitude with the camera terms
    marginalised. The held attitude ``R_held = exp([Δw×]) R_full`` is off its mean by Δw,
    so its expected squared error is ``C + Δw Δwᵀ`` (averaged over cameras drawn from the
    priors this is exact to first order; for one camera it covers a held term's bias).
    """
    d = np.asarray(R_held, float) @ full.R_cam_icrs.T
    dw = 0.5 * np.array([d[2, 1] - d[1, 2], d[0, 2] - d[2, 0], d[1, 0] - d[0, 1]])
    C = full.rotation_covariance_rad2 + dw[:, None] * dw[None, :]  # np.outer's products
    return 0.5 * (C + C.T)


def _f_test_p_value(base: FrameFit, free: FrameFit, sigma_is_floor: bool = False) -> float:
    """p-value of freeing the 2 terms of ``free`` (the principal point) against ``base``.

    The χ² gain is compared with the residual variance of the larger model, not with the
    stated σ alone: a σ that is off by a factor scales both alike, and the simpler model's
    own χ² is inflated precisely when it lacks the terms. When the σ is known
    (``sigma_is_floor``: stated, as ``rescale="up"`` takes it) the variance is that σ or
    more, never less, and the gain is a χ²₂ (likelihood ratio) test: the F-test's heavy
    tail at 10–36 degrees of freedom missed axis offsets the stars showed at 2–4σ (the
    p99 of error / bound on the paper's Tests 5 and 7 was 4.6 and 4.1, all held axes).
    Otherwise (a σ only estimated) the F-test with the larger model's variance.
    """
    gain = max(base.chi2 - free.chi2, 0.0)
    if sigma_is_floor:
        var = max(free.chi2 / max(free.dof, 1), 1.0)
        return float(np.exp(-0.5 * gain / var))  # survival function of χ²₂
    var = max(free.chi2 / free.dof, 1e-300)
    # survival function of F(2, d) at x, in closed form (scipy.special's fdtrc, without its ~0.1 s import)
    d = float(free.dof)
    return float((1.0 + 2.0 * (0.5 * gain / var) / d) ** (-0.5 * d))
