"""Elliptical PSF of real frames: 2-D Gaussian fits to star stamps, and the PSF's variation across the field.

:func:`fit_elliptical` fits, for all stamps at once (Levenberg–Marquardt, numerical Jacobian), a
pixel-integrated elliptical Gaussian ``x0, y0, flux, background, σ_major, σ_minor, angle``; the
pixel integration is a 3×3 midpoint sum over each pixel plus the missing variance ``1/(12·9)``
px² per axis, exact in second moments. :func:`summarise_psf` turns the per-star fits into the
scene's ``[optics]`` terms: σ at the centre and its radial fraction (``σ(ρ) = σ0 (1 + a ρ²)``, ρ
the distance from the imager centre over the half-diagonal), the ellipticity ``1 - σ_minor/σ_major``
and the major axis angle (from +x towards +y, degrees), the last two from the mean of the shape
components (which has no noise bias, unlike the mean of each star's ellipticity).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_SUB = 3  # sub-samples per pixel axis
_SUB_OFFSETS = (np.arange(_SUB) + 0.5) / _SUB - 0.5
_SUB_VAR = 1.0 / (12.0 * _SUB * _SUB)  # variance the midpoint sum leaves out of a pixel's box


def cut_stamps(image, x_px, y_px, half_width: int):
    """Stamps (N, 2h+1, 2h+1) around the rounded positions, their integer centres (N, 2) and an in-image mask."""
    img = np.asarray(image, float)
    h, w = img.shape
    cx = np.round(np.asarray(x_px, float)).astype(int)
    cy = np.round(np.asarray(y_px, float)).astype(int)
    inside = (cx >= half_width) & (cx < w - half_width) & (cy >= half_width) & (cy < h - half_width)
    cx, cy = cx[inside], cy[inside]
    d = np.arange(-half_width, half_width + 1)
    stamps = img[cy[:, None, None] + d[None, :, None], cx[:, None, None] + d[None, None, :]]
    return stamps, np.column_stack([cx, cy]), inside


def _model(p: np.ndarray, half_width: int) -> np.ndarray:
    """Pixel-integrated elliptical Gaussians for (N, 7) params ``x0, y0, F, bg, ln σa, ln σb, θ``."""
    d = np.arange(-half_width, half_width + 1, dtype=float)
    sub = (d[:, None] + _SUB_OFFSETS[None, :]).ravel()  # (M·S,)
    sa2 = np.exp(2 * p[:, 4]) + _SUB_VAR
    sb2 = np.exp(2 * p[:, 5]) + _SUB_VAR
    c, s = np.cos(p[:, 6]), np.sin(p[:, 6])
    # inverse covariance of the ellipse (major axis at θ from +x towards +y)
    ixx = c * c / sa2 + s * s / sb2
    iyy = s * s / sa2 + c * c / sb2
    ixy = c * s * (1 / sa2 - 1 / sb2)
    dx = sub[None, None, :] - p[:, 0, None, None]  # (N, 1, MS)
    dy = sub[None, :, None] - p[:, 1, None, None]  # (N, MS, 1)
    q = ixx[:, None, None] * dx * dx + 2 * ixy[:, None, None] * dx * dy + iyy[:, None, None] * dy * dy
    g = np.exp(-0.5 * q) / (2 * np.pi * np.sqrt(sa2 * sb2))[:, None, None]
    n, m = p.shape[0], d.size
    g = g.reshape(n, m, _SUB, m, _SUB).mean(axis=(2, 4))
    return p[:, 2, None, None] * g + p[:, 3, None, None]


@dataclass(frozen=True)
class PsfFits:
    """Per-star elliptical Gaussian fits (all (N,)): position (px, image), flux (ADU), σ's (px), angle (rad)."""

    x_px: np.ndarray
    y_px: np.ndarray
    flux_adu: np.ndarray
    background_adu: np.ndarray
    sigma_major_px: np.ndarray
    sigma_minor_px: np.ndarray
    angle_rad: np.ndarray
    ok: np.ndarray

    @property
    def sigma_px(self) -> np.ndarray:
        """Geometric-mean σ, px."""
        return np.sqrt(self.sigma_major_px * self.sigma_minor_px)


def fit_elliptical(image, x_px, y_px, sigma0_px: float, half_width: int | None = None, n_iter: int = 30) -> PsfFits:
    """Fit elliptical pixel-integrated Gaussians at the given centroids (all at once).

    Returns :class:`PsfFits` aligned with the input positions (``ok`` False off the image or where
    the fit did not converge to a σ inside [0.2, 8] px).
    """
    x = np.asarray(x_px, float)
    y = np.asarray(y_px, float)
    hw = int(half_width) if half_width else int(np.clip(np.ceil(3.0 * sigma0_px + 1.0), 3, 8))
    stamps, centres, inside = cut_stamps(image, x, y, hw)
    n = stamps.shape[0]
    out = np.full((x.size, 7), np.nan)
    ok_all = np.zeros(x.size, bool)
    if n:
        p, ok = _lm(stamps, x[inside] - centres[:, 0], y[inside] - centres[:, 1], sigma0_px, hw, n_iter)
        p[:, 0] += centres[:, 0]
        p[:, 1] += centres[:, 1]
        out[inside] = p
        ok_all[inside] = ok
    sa, sb = np.exp(out[:, 4]), np.exp(out[:, 5])
    swap = sb > sa
    major, minor = np.where(swap, sb, sa), np.where(swap, sa, sb)
    angle = np.mod(np.where(swap, out[:, 6] + np.pi / 2, out[:, 6]), np.pi)
    ok_all &= np.isfinite(major) & (minor > 0.2) & (major < 8.0)
    return PsfFits(out[:, 0], out[:, 1], out[:, 2], out[:, 3], major, minor, angle, ok_all)


def _lm(stamps, dx0, dy0, sigma0_px: float, hw: int, n_iter: int):
    n = stamps.shape[0]
    edge = np.concatenate([stamps[:, 0, :], stamps[:, -1, :], stamps[:, :, 0], stamps[:, :, -1]], axis=1)
    bg0 = np.median(edge, axis=1)
    f0 = np.clip((stamps - bg0[:, None, None]).sum(axis=(1, 2)), 1.0, None)
    ls = np.log(max(sigma0_px, 0.3))
    p = np.column_stack([dx0, dy0, f0, bg0, np.full(n, ls), np.full(n, ls - 0.05), np.full(n, 0.3)])
    scale = np.column_stack([np.full(n, 1e-3), np.full(n, 1e-3), 1e-4 * f0 + 1e-3, np.full(n, 1e-2)])
    scale = np.column_stack([scale, np.full((n, 3), 1e-4)])

    def clamp(pn):
        pn[:, 4:6] = np.clip(pn[:, 4:6], np.log(0.15), np.log(10.0))

    p, _ = fit_stamps(stamps, p, scale, lambda q: _model(q, hw), clamp, hw, n_iter)
    ok = np.all(np.isfinite(p), axis=1) & (np.abs(p[:, 0]) < hw) & (np.abs(p[:, 1]) < hw) & (p[:, 2] > 0)
    return p, ok


def fit_stamps(stamps, p, scale, model, clamp, hw: int, n_iter: int):
    """Levenberg–Marquardt on all stamps at once (numerical Jacobian): ``(params, cost)``.

    ``p`` (N, K) starting parameters, the first two the position offsets (px, clipped to the stamp);
    ``scale`` (N, K) finite-difference steps; ``model(p)`` the (N, M, M) model stamps; ``clamp(p)``
    bounds a proposed step in place.
    """
    n, k_par = p.shape
    data = stamps.reshape(n, -1)
    p = p.copy()
    lam = np.full(n, 1e-2)
    res = data - model(p).reshape(n, -1)
    cost = np.sum(res * res, axis=1)
    eye = np.eye(k_par)
    for _ in range(n_iter):
        jac = np.empty((n, data.shape[1], k_par))
        for k in range(k_par):
            dp = p.copy()
            dp[:, k] += scale[:, k]
            jac[:, :, k] = (model(dp).reshape(n, -1) - (data - res)) / scale[:, k, None]
        jtj = np.einsum("npi,npj->nij", jac, jac)
        g = np.einsum("npi,np->ni", jac, res)
        diag = np.einsum("nii->ni", jtj)
        a = jtj + lam[:, None, None] * (diag[:, :, None] * eye + 1e-9 * eye)
        try:
            step = np.linalg.solve(a, g[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            step = np.stack([np.linalg.lstsq(a[i], g[i], rcond=None)[0] for i in range(n)])
        pn = p + step
        pn[:, 0:2] = np.clip(pn[:, 0:2], -hw, hw)
        clamp(pn)
        rn = data - model(pn).reshape(n, -1)
        cn = np.sum(rn * rn, axis=1)
        better = np.isfinite(cn) & (cn < cost)
        p[better], res[better], cost[better] = pn[better], rn[better], cn[better]
        lam = np.where(better, lam / 3.0, np.minimum(lam * 4.0, 1e8))
        if np.all(np.abs(step[:, :2]).max(axis=1) < 1e-5):
            break
    return p, cost


@dataclass(frozen=True)
class PsfSummary:
    """The scene's ``[optics]`` terms with 1σ: see the module docstring."""

    sigma_px: float
    sigma_sigma_px: float
    radial_fraction: float
    sigma_radial_fraction: float
    ellipticity: float
    sigma_ellipticity: float
    angle_deg: float
    sigma_angle_deg: float
    n_stars: int


def field_radius(x_px, y_px, width_px: int, height_px: int) -> np.ndarray:
    """ρ: distance from the imager centre ((W-1)/2, (H-1)/2) over the half-diagonal."""
    cx, cy = (width_px - 1) / 2, (height_px - 1) / 2
    half_diag = 0.5 * np.hypot(width_px, height_px)
    return np.hypot(np.asarray(x_px, float) - cx, np.asarray(y_px, float) - cy) / half_diag


def summarise_psf(fits: PsfFits, width_px: int, height_px: int) -> PsfSummary:
    """σ0 and the radial fraction (robust straight line of σ against ρ²), ellipticity and angle."""
    ok = fits.ok
    s = fits.sigma_px[ok]
    if s.size < 3:
        raise ValueError(f"PSF: {s.size} stars with a good fit (need at least 3)")
    rho2 = field_radius(fits.x_px[ok], fits.y_px[ok], width_px, height_px) ** 2
    keep = np.ones(s.size, bool)
    a = np.column_stack([np.ones(s.size), rho2])
    for _ in range(5):
        coef, *_ = np.linalg.lstsq(a[keep], s[keep], rcond=None)
        r = s - a @ coef
        mad = 1.4826 * np.median(np.abs(r[keep])) + 1e-9
        new = np.abs(r) <= 3.5 * mad
        if np.array_equal(new, keep) or new.sum() < 3:
            break
        keep = new
    r = (s - a @ coef)[keep]
    dof = max(int(keep.sum()) - 2, 1)
    s2 = float(r @ r) / dof
    if np.ptp(rho2[keep]) > 0.05 and keep.sum() >= 6:
        cov = np.linalg.inv(a[keep].T @ a[keep]) * s2
        sig0, sig_slope = float(np.sqrt(cov[0, 0])), float(np.sqrt(cov[1, 1]))
        s0, slope = float(coef[0]), float(coef[1])
    else:  # the stars do not span the field: no radial term
        s0, slope = float(np.mean(s[keep])), 0.0
        sig0, sig_slope = float(np.sqrt(s2 / keep.sum())), float("nan")
    frac = slope / s0
    sig_frac = float(np.hypot(sig_slope / s0, slope * sig0 / s0**2)) if slope else float("nan")
    # shape components (a² - b²)/(a² + b²) · (cos 2θ, sin 2θ), averaged
    a2, b2 = fits.sigma_major_px[ok][keep] ** 2, fits.sigma_minor_px[ok][keep] ** 2
    chi = (a2 - b2) / (a2 + b2)
    th = fits.angle_rad[ok][keep]
    c1, c2 = chi * np.cos(2 * th), chi * np.sin(2 * th)
    m1, m2 = float(np.mean(c1)), float(np.mean(c2))
    e1, e2 = float(np.std(c1) / np.sqrt(c1.size)), float(np.std(c2) / np.sqrt(c2.size))
    mod = float(np.hypot(m1, m2))
    sig_mod = float(np.hypot(m1 * e1, m2 * e2) / mod) if mod > 0 else float(np.hypot(e1, e2))
    ratio = np.sqrt((1 - mod) / (1 + mod))  # b/a from |χ|
    ell = float(1 - ratio)
    # d(1 - sqrt((1-m)/(1+m)))/dm = 1 / ((1+m)² · sqrt((1-m)/(1+m)))
    sig_ell = float(sig_mod / ((1 + mod) ** 2 * max(ratio, 1e-6)))
    angle = float(np.degrees(0.5 * np.arctan2(m2, m1)) % 180.0)
    sig_angle = float(np.degrees(0.5 * sig_mod / mod)) if mod > 0 else float("nan")
    return PsfSummary(s0, sig0, float(frac), float(sig_frac), ell, sig_ell, angle, sig_angle, int(keep.sum()))


__all__ = ["cut_stamps", "fit_elliptical", "fit_stamps", "PsfFits", "PsfSummary", "summarise_psf", "field_radius"]
