"""Gaussian priors on the free intrinsics of :func:`startrack.calibrate.solver.calibrate_camera`.

The priors always applied (``prior_sigma``) and those added when a term is weakly determined
(``priors_when_weak``): their default widths, the choice of the weak terms, the prior rows and
Jacobian of the whitened least-squares problem, and the posterior covariance they give.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from startrack.calibrate.model import IntrinsicsLayout
from startrack.calibrate.result import CalibrationResult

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
