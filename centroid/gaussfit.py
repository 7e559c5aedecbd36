"""Batched least-squares fit of a pixel-integrated 2-D Gaussian to star windows.

All stars are fitted at once with Levenberg–Marquardt on (N, 5) parameters
``x0, y0, flux, sigma, background``; the model of a pixel is the Gaussian
integrated over the pixel's square (erf differences), so that there is no
pixel-phase bias. Pixels with weight 0 (saturated, outside the image) are
left out of the fit.
"""

from __future__ import annotations

import numpy as np

_SQRT2 = np.sqrt(2.0)
_SQRT2PI = np.sqrt(2.0 * np.pi)
_SQRTPI = np.sqrt(np.pi)


def _axis_profile(coord, centre, sigma):
    """Pixel-integrated 1-D Gaussian and its derivatives over centre and sigma.

    ``coord`` (N, M) pixel centres, ``centre`` and ``sigma`` (N, 1).
    Returns (e, de_dcentre, de_dsigma), each (N, M).
    """
    from scipy.special import erf  # here: only refine='gaussian' needs scipy.special

    s2 = _SQRT2 * sigma
    a = (coord + 0.5 - centre) / s2
    b = (coord - 0.5 - centre) / s2
    ea = np.exp(-a * a)
    eb = np.exp(-b * b)
    e = 0.5 * (erf(a) - erf(b))
    de_dc = -(ea - eb) / (_SQRT2PI * sigma)
    de_ds = -(a * ea - b * eb) / (_SQRTPI * sigma)
    return e, de_dc, de_ds


def gaussian_model(params: np.ndarray, half_width: int):
    """Model windows for (N, 5) ``params`` on a (2h+1)² grid centred on 0; returns (N, 2h+1, 2h+1)."""
    c = np.arange(-half_width, half_width + 1, dtype=float)[None, :]
    n = params.shape[0]
    cc = np.broadcast_to(c, (n, c.shape[1]))
    ex, _, _ = _axis_profile(cc, params[:, 0:1], params[:, 3:4])
    ey, _, _ = _axis_profile(cc, params[:, 1:2], params[:, 3:4])
    return params[:, 2, None, None] * ey[:, :, None] * ex[:, None, :] + params[:, 4, None, None]


def _model_and_jacobian(p, cc):
    ex, dex_dc, dex_ds = _axis_profile(cc, p[:, 0:1], p[:, 3:4])
    ey, dey_dc, dey_ds = _axis_profile(cc, p[:, 1:2], p[:, 3:4])
    f = p[:, 2, None, None]
    exy = ey[:, :, None] * ex[:, None, :]
    model = f * exy + p[:, 4, None, None]
    n, m = ex.shape
    jac = np.empty((n, m, m, 5))
    jac[..., 0] = f * ey[:, :, None] * dex_dc[:, None, :]
    jac[..., 1] = f * dey_dc[:, :, None] * ex[:, None, :]
    jac[..., 2] = exy
    jac[..., 3] = f * (ey[:, :, None] * dex_ds[:, None, :] + dey_ds[:, :, None] * ex[:, None, :])
    jac[..., 4] = 1.0
    return model, jac.reshape(n, m * m, 5)


def fit_gaussians(
    windows: np.ndarray, weights: np.ndarray, p0: np.ndarray, n_iter: int = 20, sigma_bounds_px=(0.2, 6.0)
):
    """Fit pixel-integrated Gaussians to star windows.

    Parameters
    ----------
    windows : (N, 2h+1, 2h+1) float
        Pixel values (background-subtracted or not: a constant background is fitted).
    weights : (N, 2h+1, 2h+1) float
        Per-pixel weights (0 leaves a pixel out).
    p0 : (N, 5) float
        Start: ``x0, y0`` (px, relative to the window centre), ``flux``, ``sigma_px``
        (of the Gaussian before pixel integration), ``background``.
    n_iter : int
        Levenberg–Marquardt iterations.

    Returns
    -------
    params : (N, 5) float
    ok : (N,) bool
        False where the fit did not give finite parameters inside the window.
    """
    d = np.asarray(windows, float)
    n, m, _ = d.shape
    h = (m - 1) // 2
    wts = np.asarray(weights, float).reshape(n, m * m)
    data = d.reshape(n, m * m)
    cc = np.broadcast_to(np.arange(-h, h + 1, dtype=float)[None, :], (n, m))
    p = np.array(p0, float, copy=True)
    lam = np.full(n, 1e-2)
    model, jac = _model_and_jacobian(p, cc)
    res = data - model.reshape(n, -1)
    cost = np.sum(wts * res * res, axis=1)
    eye = np.eye(5)
    for _ in range(n_iter):
        jw = jac * wts[:, :, None]
        jtj = np.einsum("npi,npj->nij", jw, jac)
        g = np.einsum("npi,np->ni", jw, res)
        diag = np.einsum("nii->ni", jtj)
        a = jtj + lam[:, None, None] * (diag[:, :, None] * eye + 1e-12 * eye)
        try:
            step = np.linalg.solve(a, g[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            step = np.stack([np.linalg.lstsq(a[i], g[i], rcond=None)[0] for i in range(n)])
        p_new = p + step
        p_new[:, 3] = np.clip(p_new[:, 3], *sigma_bounds_px)
        p_new[:, 0:2] = np.clip(p_new[:, 0:2], -h, h)
        model_n, jac_n = _model_and_jacobian(p_new, cc)
        res_n = data - model_n.reshape(n, -1)
        cost_n = np.sum(wts * res_n * res_n, axis=1)
        better = np.isfinite(cost_n) & (cost_n < cost)
        p[better] = p_new[better]
        res[better] = res_n[better]
        jac[better] = jac_n[better]
        cost[better] = cost_n[better]
        lam = np.where(better, lam / 3.0, lam * 4.0)
        if np.all(np.abs(step[:, :2]).max(axis=1) < 1e-5):
            break
    ok = np.all(np.isfinite(p), axis=1) & (np.abs(p[:, 0]) < h) & (np.abs(p[:, 1]) < h) & (p[:, 2] > 0)
    return p, ok


__all__ = ["fit_gaussians", "gaussian_model"]
