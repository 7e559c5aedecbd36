"""Star trails of real frames: per-star trailed-PSF fits and the body rate that explains them.

A camera turning at body rate ω (rad/s, camera axes) during an exposure ``t`` smears each star along
the path :mod:`startrack.render.motion` renders: to first order the segment ``d = t · M(v) ω``
centred on the mid-exposure position, with ``M(v) = ∂p/∂ω`` the (2, 3) pixel motion per unit rate of
the direction ``v`` (``db/dτ = b × ω``, through the camera's projection). Its image is the round PSF
(σ) convolved with that segment, whose second-moment tensor is ``σ² I + d dᵀ / 12``.

:func:`fit_trailed` fits that model to star stamps (the pixel box folded in as its variance):
position, flux, background, the un-trailed σ and the trail's tensor as two sign-free components
``q = (L²/12) (cos 2θ, sin 2θ)`` (L the length, θ the direction from +x towards +y), smooth through
L = 0. :func:`fit_body_rate` fits ω (3 numbers) to the ``q`` of
all stars of all frames by robust Gauss–Newton least squares, each frame by its own exposure; ω and
−ω give the same trails (the sign is a convention: its largest component positive). The trail's
significance is the stars' mean fitted trail variance ``|d|²/12`` over its 1σ.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.special import erf

from startrack.app.twin.psf_fit import cut_stamps, fit_stamps

#: a trail is written to the scene when detected above this many σ ...
SIGNIFICANCE = 3.0
#: ... and its median length over the stars is at least this many times their size σ (shorter: the
#: star's major axis grows by < 15 %, which an elliptical PSF reproduces as well)
MIN_LENGTH_SIGMA = 2.0
#: fewer stars than this: no rate is fitted
MIN_STARS = 6
_SQRT2 = np.sqrt(2.0)
_PIXEL_VAR = 1.0 / 12.0  # a pixel box's variance per axis, px²


@dataclass(frozen=True)
class TrailFits:
    """Per-star trailed-PSF fits (all (N,)): position (px), flux (ADU), background (ADU), the un-trailed σ
    (px), the trail components ``q1, q2`` (px², see the module docstring), their 1σ and ``ok``."""

    x_px: np.ndarray
    y_px: np.ndarray
    flux_adu: np.ndarray
    background_adu: np.ndarray
    sigma_px: np.ndarray
    q_px2: np.ndarray  # (N, 2)
    q_sigma_px2: np.ndarray  # (N, 2)
    ok: np.ndarray

    @property
    def length_px(self) -> np.ndarray:
        """Trail length L (px)."""
        return np.sqrt(12.0 * np.hypot(self.q_px2[:, 0], self.q_px2[:, 1]))

    @property
    def angle_rad(self) -> np.ndarray:
        """Trail direction θ in [0, π), from +x towards +y."""
        return np.mod(0.5 * np.arctan2(self.q_px2[:, 1], self.q_px2[:, 0]), np.pi)


def trailed_model(p: np.ndarray, half_width: int) -> np.ndarray:
    """Trailed Gaussians for (N, 7) params ``x0, y0, F, bg, ln σ, q1, q2`` on (N, 2h+1, 2h+1) pixels.

    The pixel's box is folded in as its variance, ``σ² + 1/12`` px² (exact in second moments; the trail
    spans several pixels, so the box's higher moments do not matter).
    """
    d = np.arange(-half_width, half_width + 1, dtype=float)
    sig = np.sqrt(np.exp(2 * p[:, 4]) + _PIXEL_VAR)[:, None, None]
    qn = np.hypot(p[:, 5], p[:, 6])
    length = np.sqrt(12.0 * qn)[:, None, None]
    th = 0.5 * np.arctan2(p[:, 6], p[:, 5])
    c, s = np.cos(th)[:, None, None], np.sin(th)[:, None, None]
    dx = d[None, None, :] - p[:, 0, None, None]
    dy = d[None, :, None] - p[:, 1, None, None]
    u = dx * c + dy * s  # along the trail
    w = -dx * s + dy * c  # across it
    short = length < 1e-3 * sig
    safe = np.where(short, 1.0, length)
    along = np.where(
        short,
        np.exp(-0.5 * (u / sig) ** 2) / (np.sqrt(2 * np.pi) * sig),
        0.5 * (erf((u + safe / 2) / (_SQRT2 * sig)) - erf((u - safe / 2) / (_SQRT2 * sig))) / safe,
    )
    g = along * np.exp(-0.5 * (w / sig) ** 2) / (np.sqrt(2 * np.pi) * sig)
    return p[:, 2, None, None] * g + p[:, 3, None, None]


def _moment_start(stamps, dx0, dy0, sigma0_px: float) -> np.ndarray:
    """Starting parameters (N, 7) from each stamp's background-subtracted second moments."""
    n, m, _ = stamps.shape
    hw = (m - 1) // 2
    edge = np.concatenate([stamps[:, 0, :], stamps[:, -1, :], stamps[:, :, 0], stamps[:, :, -1]], axis=1)
    bg = np.median(edge, axis=1)
    z = np.clip(stamps - bg[:, None, None], 0, None)
    flux = np.clip(z.sum(axis=(1, 2)), 1.0, None)
    d = np.arange(-hw, hw + 1, dtype=float)
    mx = (z.sum(axis=1) @ d) / flux
    my = (z.sum(axis=2) @ d) / flux
    xx = (z.sum(axis=1) @ d**2) / flux - mx**2
    yy = (z.sum(axis=2) @ d**2) / flux - my**2
    xy = np.einsum("nij,i,j->n", z, d, d) / flux - mx * my
    q1 = np.clip(xx - yy, -(hw**2), hw**2)
    q2 = np.clip(2 * xy, -(hw**2), hw**2)
    return np.column_stack([dx0, dy0, flux, bg, np.full(n, np.log(max(sigma0_px, 0.3))), q1, q2])


def fit_trailed(image, x_px, y_px, sigma0_px: float, half_width: int, n_iter: int = 40) -> TrailFits:
    """Trailed-PSF fits at the given centroids (all at once), started from each stamp's moments.

    Returns :class:`TrailFits` aligned with the input (``ok`` False off the image or not converged to
    σ in [0.2, 8] px).
    """
    x, y = np.asarray(x_px, float), np.asarray(y_px, float)
    n_all = x.size
    out = np.full((n_all, 7), np.nan)
    qsig = np.full((n_all, 2), np.nan)
    ok_all = np.zeros(n_all, bool)
    stamps, centres, inside = cut_stamps(image, x, y, half_width)
    use = np.flatnonzero(inside)
    if use.size:
        p0 = _moment_start(stamps, x[use] - centres[:, 0], y[use] - centres[:, 1], sigma0_px)
        scale = np.column_stack(
            [np.full(use.size, 1e-3), np.full(use.size, 1e-3), 1e-4 * p0[:, 2] + 1e-3, np.full(use.size, 1e-2)]
        )
        scale = np.column_stack([scale, np.full((use.size, 3), 1e-4)])
        qmax = float(half_width) ** 2

        def clamp(pn):
            pn[:, 4] = np.clip(pn[:, 4], np.log(0.15), np.log(10.0))
            pn[:, 5:7] = np.clip(pn[:, 5:7], -qmax, qmax)

        def model(q):
            return trailed_model(q, half_width)

        p, cost = fit_stamps(stamps, p0, scale, model, clamp, half_width, n_iter)
        qsig[use] = _q_sigma(stamps, p, cost, scale, model)
        p[:, 0] += centres[:, 0]
        p[:, 1] += centres[:, 1]
        out[use] = p
        ok_all[use] = np.all(np.isfinite(p), axis=1) & (p[:, 2] > 0)
    sigma = np.exp(out[:, 4])
    ok_all &= np.isfinite(sigma) & (sigma > 0.2) & (sigma < 8.0) & np.all(np.isfinite(qsig), axis=1)
    return TrailFits(out[:, 0], out[:, 1], out[:, 2], out[:, 3], sigma, out[:, 5:7], qsig, ok_all)


def _q_sigma(stamps, p, cost, scale, model) -> np.ndarray:
    """1σ of ``q1, q2`` from the Jacobian at the fit and the residual variance per stamp."""
    n, k_par = p.shape
    base = model(p).reshape(n, -1)
    jac = np.empty((n, base.shape[1], k_par))
    for k in range(k_par):
        dp = p.copy()
        dp[:, k] += scale[:, k]
        jac[:, :, k] = (model(dp).reshape(n, -1) - base) / scale[:, k, None]
    dof = max(base.shape[1] - k_par, 1)
    jtj = np.einsum("npi,npj->nij", jac, jac) + 1e-12 * np.eye(k_par)
    with np.errstate(all="ignore"):
        cov = np.linalg.pinv(jtj) * (cost / dof)[:, None, None]
        return np.sqrt(np.clip(np.stack([cov[:, 5, 5], cov[:, 6, 6]], axis=1), 0, None))


def rate_matrix(camera, x_px, y_px, step_rad: float = 1e-5) -> np.ndarray:
    """(N, 2, 3) ``M = ∂p/∂ω``: pixel motion (px per rad of rotation) of the stars at ``x_px, y_px`` for a
    body rotation about each camera axis (``db/dτ = b × ω``, :mod:`startrack.render.motion`); NaN where a
    position is not finite."""
    q = np.column_stack([np.asarray(x_px, float), np.asarray(y_px, float)])
    out = np.full((q.shape[0], 2, 3), np.nan)
    good = np.all(np.isfinite(q), axis=1)
    if not good.any():
        return out
    b = camera.unproject(q[good])
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    cols = []
    for k in range(3):
        db = np.cross(b, np.eye(3)[k]) * step_rad
        cols.append((camera.project(b + db) - camera.project(b - db)) / (2 * step_rad))
    out[good] = np.stack(cols, axis=2)
    return out


def predicted_q(m_px: np.ndarray, omega) -> np.ndarray:
    """(N, 2) trail components ``(dx² − dy², 2 dx dy) / 12`` of the trails ``d = m_px ω`` (m_px (N, 2, 3):
    :func:`rate_matrix` times each star's exposure)."""
    d = m_px @ np.asarray(omega, float)
    return np.column_stack([d[:, 0] ** 2 - d[:, 1] ** 2, 2 * d[:, 0] * d[:, 1]]) / 12.0


def _q_jacobian(m_px: np.ndarray, omega) -> np.ndarray:
    """(2N, 3) ∂q/∂ω, rows ``q1`` then ``q2`` per star interleaved."""
    d = m_px @ np.asarray(omega, float)
    m1, m2 = m_px[:, 0, :], m_px[:, 1, :]
    j1 = (2 * d[:, 0, None] * m1 - 2 * d[:, 1, None] * m2) / 12.0
    j2 = 2 * (d[:, 0, None] * m2 + d[:, 1, None] * m1) / 12.0
    return np.stack([j1, j2], axis=1).reshape(-1, 3)


def _linear_start(m_px: np.ndarray, q: np.ndarray, w: np.ndarray) -> np.ndarray:
    """ω from the linear least squares on ``W = ω ωᵀ`` (6 unknowns), its rank-one part."""
    iu = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]
    m1, m2 = m_px[:, 0, :], m_px[:, 1, :]
    cols = []
    for i, j in iu:
        f = 1.0 if i == j else 2.0
        a1 = f * 0.5 * (m1[:, i] * m1[:, j] + m1[:, j] * m1[:, i] - m2[:, i] * m2[:, j] - m2[:, j] * m2[:, i]) / 12
        a2 = f * (m1[:, i] * m2[:, j] + m1[:, j] * m2[:, i]) / 12
        cols.append(np.stack([a1, a2], axis=1).reshape(-1))
    a = np.column_stack(cols) * w[:, None]
    sol = np.linalg.lstsq(a, q.reshape(-1) * w, rcond=None)[0]
    wm = np.zeros((3, 3))
    for (i, j), v in zip(iu, sol):
        wm[i, j] = wm[j, i] = v
    val, vec = np.linalg.eigh(wm)
    return vec[:, -1] * np.sqrt(max(val[-1], 0.0))


@dataclass(frozen=True)
class RateFit:
    """A body rate fitted to star trails.

    ``omega_rad_per_s`` (3,), camera axes (sign-free: −ω gives the same trails); ``cov`` (3, 3) its
    covariance; ``significance``: the stars' mean trail variance ``|d|²/12`` over its 1σ; ``n_stars``
    used (after the robust clip, ``kept``) of ``n_input``; ``median_length_px`` of the predicted trails
    and ``median_sigma_px`` of the stars' size σ (given to :func:`fit_body_rate`); ``rms_px2`` the
    residual of ``q``; ``reason`` why no
    rate was fitted (empty when one was).
    """

    omega_rad_per_s: np.ndarray
    cov: np.ndarray
    significance: float
    n_stars: int
    n_input: int
    median_length_px: float
    median_sigma_px: float
    rms_px2: float
    reason: str = ""
    kept: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # (n_input,) stars the fit kept

    @property
    def sigma_rad_per_s(self) -> np.ndarray:
        """(3,) 1σ per axis, rad/s."""
        return np.sqrt(np.clip(np.diag(self.cov), 0, None))

    @property
    def rate_sigma_rad_per_s(self) -> float:
        """1σ of ``|ω|`` (rad/s)."""
        n = float(np.linalg.norm(self.omega_rad_per_s))
        if n == 0:
            return float(np.sqrt(np.trace(self.cov) / 3))
        u = self.omega_rad_per_s / n
        return float(np.sqrt(max(u @ self.cov @ u, 0.0)))

    @property
    def significant(self) -> bool:
        """Detected above :data:`SIGNIFICANCE` σ and at least :data:`MIN_LENGTH_SIGMA` size σ long."""
        return (
            not self.reason
            and self.significance > SIGNIFICANCE
            and self.median_length_px >= MIN_LENGTH_SIGMA * self.median_sigma_px
        )


def star_size_px(q_px2, sigma_px) -> np.ndarray:
    """(N,) a trailed star's size: the geometric mean of its second-moment axes, ``(σ² (σ² + L²/12))^¼``
    (``σ`` NaN: the trail alone, ``sqrt(L²/12)``)."""
    qn = np.hypot(*np.asarray(q_px2, float).reshape(-1, 2).T)
    s2 = np.nan_to_num(np.asarray(sigma_px, float) ** 2, nan=0.0)
    return np.where(s2 > 0, (s2 * (s2 + qn)) ** 0.25, np.sqrt(qn))


def q_weights(q_sigma_px2, shape) -> np.ndarray:
    """(N, 2) weights 1/σ of the trail components: ``1 / sqrt(σ_q² + (0.05 px²)²)``, or ones without σ_q."""
    if q_sigma_px2 is None:
        return np.ones(shape)
    qs = np.asarray(q_sigma_px2, float).reshape(shape)
    return 1.0 / np.sqrt(qs**2 + 0.05**2)


def _none(reason: str, n_input: int, sigma_px: float = float("nan")) -> RateFit:
    return RateFit(np.zeros(3), np.full((3, 3), np.nan), 0.0, 0, n_input, 0.0, sigma_px, float("nan"), reason)


def fit_body_rate(m_px, q_px2, q_sigma_px2=None, sigma_px=None, n_iter: int = 30, clip: float = 3.5) -> RateFit:
    """Fit ω to stars' trail components (see the module docstring).

    Parameters
    ----------
    m_px : (N, 2, 3) array
        Each star's :func:`rate_matrix` times its frame's exposure (px per rad/s).
    q_px2 : (N, 2) array
        Measured trail components (px²), :class:`TrailFits` ``q_px2``.
    q_sigma_px2 : (N, 2) array, optional
        Their 1σ: weights ``1 / (σ² + (0.05 px²)²)``; default equal weights.
    sigma_px : (N,) array, optional
        The stars' size σ (px), for :attr:`RateFit.median_sigma_px`; default :func:`star_size_px`.

    Returns
    -------
    RateFit
        With ``reason`` set (and ω zero) when fewer than :data:`MIN_STARS` stars are given. The
        covariance is scaled by the robust residual variance (reduced χ² of the kept stars).
    """
    m = np.asarray(m_px, float).reshape(-1, 2, 3)
    q = np.asarray(q_px2, float).reshape(-1, 2)
    n = q.shape[0]
    if sigma_px is None and n:
        sigma_px = star_size_px(q, np.full(n, np.nan))
    sig_med = float(np.nanmedian(sigma_px)) if sigma_px is not None and np.size(sigma_px) else float("nan")
    if n < MIN_STARS:
        return _none(f"{n} star(s) with a trail fit (need at least {MIN_STARS})", n, sig_med)
    w = q_weights(q_sigma_px2, q.shape)
    keep = np.ones(n, bool)
    omega = _linear_start(m, q, w.reshape(-1))
    for it in range(5):
        omega = _best_start(m[keep], q[keep], w[keep], [omega] + (_starts(m[keep], q[keep]) if it == 0 else []), n_iter)
        r = ((q - predicted_q(m, omega)) * w).reshape(n, 2)
        rr = np.hypot(r[:, 0], r[:, 1])
        scale = 1.4826 * np.median(rr[keep]) + 1e-12
        new = rr <= clip * scale
        if np.array_equal(new, keep) or new.sum() < MIN_STARS:
            break
        keep = new
    r = ((q[keep] - predicted_q(m[keep], omega)) * w[keep]).reshape(-1)
    dof = max(r.size - 3, 1)
    chi2 = float(r @ r) / dof
    j = _q_jacobian(m[keep], omega) * w[keep].reshape(-1)[:, None]
    cov = np.linalg.pinv(j.T @ j) * chi2
    signif = _trail_significance(m[keep], omega, cov)
    if np.isfinite(omega).all() and omega[np.argmax(np.abs(omega))] < 0:
        omega = -omega
    d = m[keep] @ omega
    rms = float(np.sqrt(np.mean((q[keep] - predicted_q(m[keep], omega)) ** 2)))
    return RateFit(
        omega,
        cov,
        float(signif),
        int(keep.sum()),
        n,
        float(np.median(np.hypot(d[:, 0], d[:, 1]))),
        sig_med,
        rms,
        kept=keep,
    )


def _starts(m, q) -> list:
    """Starting rates besides the linear one (the sign-free cost has several minima): the translation that
    makes the mean trail, with and without a roll, and small rates about each axis."""
    qbar = np.median(q, axis=0)
    length = np.sqrt(12.0 * np.hypot(*qbar))
    th = 0.5 * np.arctan2(qbar[1], qbar[0])
    dbar = length * np.array([np.cos(th), np.sin(th)])
    trans = np.linalg.lstsq(m.mean(axis=0), dbar, rcond=None)[0]
    scale = max(float(np.linalg.norm(trans)), 1e-9)
    roll = np.array([0.0, 0.0, scale])
    out = [trans, trans + roll, trans - roll]
    return out + [scale * e for e in np.eye(3)]


def _best_start(m, q, w, starts, n_iter: int) -> np.ndarray:
    """The Gauss–Newton solution of least cost over ``starts``."""
    best, best_cost = None, np.inf
    for st in starts:
        om = _gauss_newton(m, q, w, st, n_iter)
        r = ((q - predicted_q(m, om)) * w).reshape(-1)
        c = float(r @ r)
        if c < best_cost:
            best, best_cost = om, c
    return best


def _trail_significance(m, omega, cov) -> float:
    """The stars' mean trail variance ``|d|² / 12`` over its 1σ (propagated from ``cov``)."""
    d = m @ omega
    s = float(np.mean(np.sum(d * d, axis=1))) / 12.0
    g = 2.0 * np.einsum("ni,nij->j", d, m) / (12.0 * d.shape[0])
    sd = float(np.sqrt(max(g @ cov @ g, 0.0)))
    return s / sd if sd > 0 and np.isfinite(sd) else 0.0


def _gauss_newton(m, q, w, omega, n_iter: int) -> np.ndarray:
    """Damped Gauss–Newton on the weighted residuals ``(q − predicted_q) · w``."""
    om = np.asarray(omega, float).copy()
    wf = w.reshape(-1)

    def cost(o):
        r = ((q - predicted_q(m, o)) * w).reshape(-1)
        return float(r @ r)

    c, lam = cost(om), 1e-3
    if not np.any(om):  # ∂q/∂ω vanishes at 0: start off it
        om = np.full(3, 1e-9)
    for _ in range(n_iter):
        r = ((q - predicted_q(m, om)) * w).reshape(-1)
        j = _q_jacobian(m, om) * wf[:, None]
        jtj = j.T @ j
        step = np.linalg.lstsq(jtj + lam * (np.diag(np.diag(jtj)) + 1e-30 * np.eye(3)), j.T @ r, rcond=None)[0]
        cn = cost(om + step)
        if cn < c:
            om, c, lam = om + step, cn, lam / 3
            if np.linalg.norm(step) <= 1e-9 * max(np.linalg.norm(om), 1e-30):
                break
        else:
            lam *= 4
            if lam > 1e8:
                break
    return om


__all__ = [
    "TrailFits",
    "RateFit",
    "trailed_model",
    "fit_trailed",
    "rate_matrix",
    "predicted_q",
    "fit_body_rate",
    "q_weights",
    "star_size_px",
    "SIGNIFICANCE",
    "MIN_LENGTH_SIGMA",
    "MIN_STARS",
]
