"""One least-squares fit of the joint calibration problem (intrinsics and per-frame attitudes).

:class:`_Fit` holds the fixed parts of the problem (stars, parameterisation, solver options,
priors) of :func:`startrack.calibrate.solver.calibrate_camera`; :func:`_solve` runs scipy's
``least_squares`` over a subset of the stars with the analytic Jacobian (dense or sparse/LSMR
by problem size) and re-centres the attitudes on the fitted small rotations.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mrcal
import numpy as np

from startrack.calibrate.model import IntrinsicsLayout, StackedStars, assemble_jacobian, residuals_and_jacobian
from startrack.calibrate.priors import _Prior
from startrack.geometry import rotation_exp

_SPARSE_ABOVE = 25_000  # Jacobian entries above which the sparse (LSMR) path is used (measured faster)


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

    from scipy.optimize import least_squares  # here: scipy.optimize costs 0.1-0.2 s at start-up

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
