"""Photometric zero point, colour term and vignetting from identified stars' fluxes.

The model of an identified star's measured rate ``F`` (electrons/s) with catalogue magnitude ``Hp``,
colour ``B-V`` and field radius ρ (distance from the imager centre over the half-diagonal)::

    F = ZP · 10**(-0.4 (Hp + c·(B-V))) · (1 + v2 ρ² + v4 ρ⁴)

``ZP`` the electrons/s of an Hp = 0, B-V = 0 star at the centre (the scene's
``zero_point_photons_per_s · quantum_efficiency``), ``c`` the colour term, ``v2, v4`` the
vignetting. It is fitted in magnitudes with a robust (soft-L1, 0.1 mag) least squares; 1σ from the
Jacobian scaled by the robust residual scatter. Terms the stars cannot determine (no colours, no
stars off-centre) are held at 0 and reported as not fitted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PhotometryFit:
    """The fitted terms (``names``: which of ``z, c, v2, v4`` were fitted) with their 1σ.

    ``z_mag``: -2.5 log10 ZP; ``zero_point_e_per_s`` = 10**(-0.4 z); ``rms_mag``: robust scatter of
    the residuals; ``inliers``: stars within 3 × that scatter; ``residual_mag``: per star.
    """

    z_mag: float
    colour_term: float
    v2: float
    v4: float
    sigma: dict
    names: tuple
    rms_mag: float
    n_stars: int
    residual_mag: np.ndarray

    @property
    def zero_point_e_per_s(self) -> float:
        return float(10.0 ** (-0.4 * self.z_mag))

    @property
    def sigma_zero_point_e_per_s(self) -> float:
        return float(self.zero_point_e_per_s * 0.4 * np.log(10) * self.sigma.get("z", np.nan))


def fit_photometry(rate_e_per_s, hp_mag, b_v=None, rho=None, fit_vignetting: bool = True) -> PhotometryFit:
    """Fit the module's model to stars (all arrays (N,)); ``b_v`` None or NaN: no colour term.

    ``ValueError`` for fewer than 3 stars with a positive rate.
    """
    from scipy.optimize import least_squares

    f = np.asarray(rate_e_per_s, float)
    hp = np.asarray(hp_mag, float)
    bv = np.full(f.shape, np.nan) if b_v is None else np.asarray(b_v, float)
    r = np.zeros(f.shape) if rho is None else np.asarray(rho, float)
    ok = np.isfinite(f) & (f > 0) & np.isfinite(hp)
    if ok.sum() < 3:
        raise ValueError(f"photometry: {int(ok.sum())} identified stars with a measured flux (need at least 3)")
    use_c = bool(np.sum(ok & np.isfinite(bv)) >= max(8, 0.5 * ok.sum()) and np.nanstd(bv[ok]) > 0.1)
    if use_c:
        ok &= np.isfinite(bv)
    bv = np.where(np.isfinite(bv), bv, 0.0)
    y = -2.5 * np.log10(f[ok]) - hp[ok]
    rr2 = r[ok] ** 2
    names = ["z"] + (["c"] if use_c else [])
    if fit_vignetting and ok.sum() >= 10 and np.percentile(r[ok], 90) > 0.4:
        names.append("v2")
        if np.sum(r[ok] > 0.7) >= 5:
            names.append("v4")

    def unpack(p):
        d = dict(zip(names, p))
        return d.get("z", 0.0), d.get("c", 0.0), d.get("v2", 0.0), d.get("v4", 0.0)

    def resid(p):
        z, c, v2, v4 = unpack(p)
        thr = np.clip(1 + v2 * rr2 + v4 * rr2 * rr2, 1e-3, None)
        return y - (z + c * bv[ok] - 2.5 * np.log10(thr))

    p0 = np.zeros(len(names))
    p0[0] = np.median(y)
    sol = least_squares(resid, p0, loss="soft_l1", f_scale=0.1)
    res = resid(sol.x)
    rms = float(1.4826 * np.median(np.abs(res - np.median(res))))
    inl = np.abs(res) <= 3 * max(rms, 0.02)
    jac = sol.jac[inl]
    try:
        cov = np.linalg.inv(jac.T @ jac) * max(rms, 1e-3) ** 2
        sig = dict(zip(names, np.sqrt(np.diag(cov)).tolist()))
    except np.linalg.LinAlgError:
        sig = {k: float("nan") for k in names}
    z, c, v2, v4 = unpack(sol.x)
    full = np.full(f.shape, np.nan)
    full[ok] = res
    return PhotometryFit(float(z), float(c), float(v2), float(v4), sig, tuple(names), rms, int(inl.sum()), full)


__all__ = ["PhotometryFit", "fit_photometry"]
