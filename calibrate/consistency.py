"""Are a folder's frames consistent with one camera?

A joint calibration assumes that every frame was taken by the same camera. When that is
false (a folder mixing two cameras, a focus change between frames) the joint fit still
returns *a* camera, fitting none of the frames. Two symptoms tell, both from the frames
themselves, without truth:

* **Spread of per-frame fits.** Each frame is calibrated alone (one f, cx, cy and its
  attitude, the distortion held), which gives θ_k = (f, cx, cy) with a covariance C_k
  scaled by that frame's own residual variance. Where a frame does not determine the
  principal point (σ above ``max_sigma_pp_px``) only its f takes part (its marginal σ).
  For one camera the information-weighted mean θ̄ = (Σ C_k⁻¹)⁻¹ Σ C_k⁻¹ θ_k leaves

      χ² = Σ_k (θ_k - θ̄)ᵀ C_k⁻¹ (θ_k - θ̄)  ~  χ²(Σ_k dim θ_k - dim θ̄),

  and a small p-value says that the frames disagree beyond their σ. Real lenses scatter a
  little beyond their σ (unmodelled distortion moves each frame's f with its star field), so
  the frames are called inconsistent only when the scatter is also large: the Birge ratio
  sqrt(χ²/dof), the factor by which the σ would have to grow to explain the spread, exceeds
  ``max_birge_ratio`` (default 4: two cameras 2 % apart give about 500, the real frames of
  docs/real-data.md 1.0 to 2.1, pinhole or OPENCV4). A significant but small excess is reported as ``"excess scatter"``.
* **Residuals far above the centroid error.** The joint fit's per-axis residual σ against
  the frames' own in-frame residual σ (pooled over the per-frame fits): one camera gives a
  ratio near 1, a camera that fits no frame a ratio of many.

The frames that disagree are those outside the largest mutually consistent group (seeded by
the frame that agrees pairwise with most others, grown and pruned against the group's mean).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2 as chi2_dist

from startrack.calibrate.matches import CalibrationError, FrameMatches
from startrack.calibrate.solver import calibrate_camera
from startrack.camera import Camera

PARAMS = ("f", "cx", "cy")


@dataclass
class FrameEstimate:
    """One frame's own camera fit.

    Attributes
    ----------
    name : str
    tested : bool
        The frame takes part in the spread test.
    reason : str
        Why not (empty when tested).
    params : tuple of str
        The parameters it contributes (``("f", "cx", "cy")`` or ``("f",)``).
    value : (3,)
        Fitted f, cx, cy, px (NaN when the fit failed).
    covariance : (3, 3)
        Their covariance, px² (the attitude marginalised; scaled by the frame's residual variance).
    sigma_residual_px : float
        The frame's own per-axis residual σ, px.
    dof : int
        Residual degrees of freedom of the frame's fit.
    n_stars : int
        Stars used in the frame's fit.
    chi2 : float
        The frame's share of the spread χ² (against the mean of all tested frames).
    """

    name: str
    tested: bool
    reason: str = ""
    params: tuple = ()
    value: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    covariance: np.ndarray = field(default_factory=lambda: np.full((3, 3), np.nan))
    sigma_residual_px: float = float("nan")
    dof: int = 0
    n_stars: int = 0
    chi2: float = float("nan")

    @property
    def sigma(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.covariance), 0, None))

    def to_dict(self) -> dict:
        d = {
            "name": self.name,
            "tested": self.tested,
            "reason": self.reason,
            "params": list(self.params),
            "n_stars": self.n_stars,
            "dof": self.dof,
            "sigma_residual_px": _num(self.sigma_residual_px),
            "chi2": _num(self.chi2),
        }
        for j, p in enumerate(PARAMS):
            d[f"{p}_px"] = {"value": _num(self.value[j]), "sigma": _num(self.sigma[j])}
        return d


@dataclass
class ConsistencyResult:
    """Verdict on whether the frames are consistent with one camera.

    Attributes
    ----------
    verdict : {"consistent", "excess scatter", "inconsistent", "not tested"}
        ``"excess scatter"``: the spread is significant but below ``max_birge_ratio`` (the
        camera stands; its σ may be optimistic).
    reasons : list of str
        Why inconsistent (or why not tested).
    frames : list of FrameEstimate
    mean : (3,)
        Information-weighted mean f, cx, cy of the tested frames, px (NaN where undetermined).
    chi2, dof, p_value : float, int, float
        The spread test (NaN, 0, NaN when fewer than two frames are tested).
    birge_ratio : float
        ``sqrt(chi2 / dof)``.
    disagreeing : list of str
        Frames outside the largest mutually consistent group.
    group_mean : (3,)
        Information-weighted mean f, cx, cy of that group, px (NaN when the frames were not grouped).
    sigma_residual_joint_px, sigma_residual_in_frame_px, residual_ratio : float
        The joint fit's per-axis residual σ, the frames' pooled in-frame σ, and their ratio.
    alpha, max_birge_ratio, max_residual_ratio : float
        The thresholds used.
    notes : list of str
        Findings that do not refuse the camera (an excess scatter).
    """

    verdict: str
    reasons: list
    frames: list
    mean: np.ndarray
    chi2: float
    dof: int
    p_value: float
    disagreeing: list
    group_mean: np.ndarray
    sigma_residual_joint_px: float
    sigma_residual_in_frame_px: float
    residual_ratio: float
    alpha: float
    max_birge_ratio: float
    max_residual_ratio: float
    notes: list = field(default_factory=list)

    @property
    def birge_ratio(self) -> float:
        return float(np.sqrt(self.chi2 / self.dof)) if self.dof > 0 else float("nan")

    @property
    def consistent(self) -> bool:
        """False only when the frames were shown to be inconsistent."""
        return self.verdict != "inconsistent"

    def to_dict(self) -> dict:
        return {
            "verdict": self.verdict,
            "reasons": list(self.reasons),
            "chi2": _num(self.chi2),
            "dof": int(self.dof),
            "p_value": _num(self.p_value),
            "alpha": self.alpha,
            "birge_ratio": _num(self.birge_ratio),
            "max_birge_ratio": self.max_birge_ratio,
            "notes": list(self.notes),
            "disagreeing": list(self.disagreeing),
            "group_mean": {f"{p}_px": _num(v) for p, v in zip(PARAMS, self.group_mean)},
            "mean": {f"{p}_px": _num(v) for p, v in zip(PARAMS, self.mean)},
            "sigma_residual_joint_px": _num(self.sigma_residual_joint_px),
            "sigma_residual_in_frame_px": _num(self.sigma_residual_in_frame_px),
            "residual_ratio": _num(self.residual_ratio),
            "max_residual_ratio": self.max_residual_ratio,
            "frames": [f.to_dict() for f in self.frames],
        }


def fit_frames_alone(
    frames: list[FrameMatches], camera: Camera, *, min_dof: int = 10, max_sigma_pp_px: float | None = None
) -> list[FrameEstimate]:
    """Calibrate every frame alone: one f, cx, cy and its attitude, the distortion of ``camera`` held.

    Parameters
    ----------
    frames : list of FrameMatches
        Matched stars per frame (as for :func:`startrack.calibrate.calibrate_camera`).
    camera : Camera
        Starting camera (its lens model, aspect ratio fy/fx and distortion terms are kept).
    min_dof : int
        A frame needs this many residual degrees of freedom to be tested (its σ comes from
        its own residuals).
    max_sigma_pp_px : float, optional
        A frame's cx, cy take part only when both σ are below this (default 5 % of the
        imager's smaller side); otherwise only its f (marginal σ).
    """
    if max_sigma_pp_px is None:
        max_sigma_pp_px = 0.05 * min(camera.width_px, camera.height_px)
    out = []
    for i, fm in enumerate(frames):
        name = str(getattr(fm, "name", f"#{i}"))
        try:
            res = calibrate_camera([fm], camera, fit_distortion=False, min_dof=min_dof)
        except (CalibrationError, ValueError) as exc:
            out.append(FrameEstimate(name, False, f"no single-frame fit: {exc}"))
            continue
        est = FrameEstimate(
            name,
            False,
            "",
            (),
            np.array([res.estimate[p] for p in PARAMS]),
            np.array(res.covariance, float),
            res.sigma_residual,
            res.dof,
            res.n_stars_used,
        )
        sig = est.sigma
        if res.dof < min_dof:
            est.reason = f"only {res.dof} residual degrees of freedom (need >= {min_dof})"
        elif not np.all(np.isfinite(res.covariance)) or not sig[0] > 0:
            est.reason = "its stars do not determine f (singular information matrix)"
        else:
            est.tested = True
            est.params = PARAMS if np.all(sig[1:] <= max_sigma_pp_px) else ("f",)
        out.append(est)
    return out


def check_consistency(
    estimates: list[FrameEstimate],
    sigma_residual_joint_px: float | None = None,
    *,
    alpha: float = 1e-3,
    max_birge_ratio: float = 4.0,
    max_residual_ratio: float = 3.0,
) -> ConsistencyResult:
    """Test per-frame fits (from :func:`fit_frames_alone`) for one camera.

    Parameters
    ----------
    estimates : list of FrameEstimate
    sigma_residual_joint_px : float, optional
        Per-axis residual σ of the joint fit over the same frames, px (``CalibrationResult.sigma_residual``
        when the frames carry no ``sigma_px``); None skips the residual test.
    alpha : float
        Significance level of the spread test (and of the pairwise tests that group the frames).
    max_birge_ratio : float
        A significant spread refuses the camera only when sqrt(χ²/dof) exceeds this.
    max_residual_ratio : float
        The joint residual σ may exceed the pooled in-frame σ by this factor.
    """
    if not 0 < alpha < 1 or not max_residual_ratio > 1 or not max_birge_ratio >= 1:
        raise ValueError(
            f"alpha must be in (0, 1), max_birge_ratio >= 1 and max_residual_ratio > 1, got {alpha}, "
            f"{max_birge_ratio}, {max_residual_ratio}"
        )
    tested = [e for e in estimates if e.tested]
    mean, chi2, dof, p_value = _spread(tested)
    reasons, notes = [], []
    if len(tested) >= 2 and p_value < alpha:
        f = np.array([e.value[0] for e in tested])
        birge = float(np.sqrt(chi2 / dof))
        text = (
            f"χ² = {chi2:.4g} for {dof} degrees of freedom (p = {p_value:.2g} < {alpha:g}), {birge:.3g} times "
            f"their σ; per-frame f from {f.min():.2f} to {f.max():.2f} px, median σ "
            f"{np.median([e.sigma[0] for e in tested]):.2g} px"
        )
        if birge > max_birge_ratio:
            reasons.append(f"the per-frame fits disagree beyond their σ: {text}")
        else:
            notes.append(
                f"the per-frame fits scatter a little beyond their σ (at most {max_birge_ratio:g} times "
                f"for one camera; unmodelled distortion?): {text}"
            )
    pooled = _pooled_sigma(tested)
    ratio = float("nan")
    if sigma_residual_joint_px is not None and np.isfinite(pooled) and pooled > 0:
        ratio = float(sigma_residual_joint_px) / pooled
        if ratio > max_residual_ratio:
            reasons.append(
                f"the joint fit's residuals ({sigma_residual_joint_px:.3g} px per axis) are {ratio:.3g} "
                f"times the frames' own in-frame residuals ({pooled:.3g} px; at most "
                f"{max_residual_ratio:g} for one camera)"
            )
    disagreeing, group_mean = [], np.full(3, np.nan)
    if reasons and len(tested) >= 2:
        member, group_mean = _consistent_group(tested, alpha)
        disagreeing = [e.name for e, m in zip(tested, member) if not m]
    if reasons:
        verdict = "inconsistent"
    elif len(tested) < 2 and not np.isfinite(ratio):
        verdict = "not tested"
        reasons.append(f"{len(tested)} frame(s) could be fitted alone: nothing to compare")
    else:
        verdict = "excess scatter" if notes else "consistent"
    return ConsistencyResult(
        verdict,
        reasons,
        list(estimates),
        mean,
        chi2,
        dof,
        p_value,
        disagreeing,
        group_mean,
        float("nan") if sigma_residual_joint_px is None else float(sigma_residual_joint_px),
        pooled,
        ratio,
        alpha,
        max_birge_ratio,
        max_residual_ratio,
        notes,
    )


def frames_consistency(
    frames: list[FrameMatches],
    camera: Camera,
    sigma_residual_joint_px: float | None = None,
    *,
    alpha: float = 1e-3,
    max_birge_ratio: float = 4.0,
    max_residual_ratio: float = 3.0,
    min_dof: int = 10,
    max_sigma_pp_px: float | None = None,
) -> ConsistencyResult:
    """:func:`fit_frames_alone` then :func:`check_consistency`."""
    est = fit_frames_alone(frames, camera, min_dof=min_dof, max_sigma_pp_px=max_sigma_pp_px)
    return check_consistency(
        est,
        sigma_residual_joint_px,
        alpha=alpha,
        max_birge_ratio=max_birge_ratio,
        max_residual_ratio=max_residual_ratio,
    )


# ---- statistics ----------------------------------------------------------------
def _information(e: FrameEstimate):
    """Indices of the frame's parameters and the inverse of their (marginal) covariance."""
    idx = np.array([PARAMS.index(p) for p in e.params])
    return idx, np.linalg.inv(e.covariance[np.ix_(idx, idx)])


def _weighted_mean(tested: list[FrameEstimate]):
    """Information-weighted mean (3,) (NaN where no frame contributes) and the dimensions it covers."""
    info, vec = np.zeros((3, 3)), np.zeros(3)
    for e in tested:
        idx, W = _information(e)
        info[np.ix_(idx, idx)] += W
        vec[idx] += W @ e.value[idx]
    dims = np.flatnonzero(np.diag(info) > 0)
    mean = np.full(3, np.nan)
    if dims.size:
        mean[dims] = np.linalg.solve(info[np.ix_(dims, dims)], vec[dims])
    return mean, dims, info


def _spread(tested: list[FrameEstimate]):
    """Mean, χ², degrees of freedom and p-value of the per-frame fits (each frame's χ² share set on it)."""
    if len(tested) < 2:
        return (tested[0].value.copy() if tested else np.full(3, np.nan)), float("nan"), 0, float("nan")
    mean, dims, _ = _weighted_mean(tested)
    total = 0.0
    for e in tested:
        idx, W = _information(e)
        d = e.value[idx] - mean[idx]
        e.chi2 = float(d @ W @ d)
        total += e.chi2
    dof = sum(len(e.params) for e in tested) - dims.size
    return mean, total, int(dof), float(chi2_dist.sf(total, dof)) if dof > 0 else float("nan")


def _pair_distance(a: FrameEstimate, b: FrameEstimate) -> tuple[float, int]:
    """Mahalanobis distance² of two frames' fits on their common parameters, and their number."""
    idx = np.array([PARAMS.index(p) for p in PARAMS if p in a.params and p in b.params])
    C = a.covariance[np.ix_(idx, idx)] + b.covariance[np.ix_(idx, idx)]
    d = a.value[idx] - b.value[idx]
    return float(d @ np.linalg.solve(C, d)), idx.size


def _consistent_group(tested: list[FrameEstimate], alpha: float, max_passes: int = 10):
    """Membership (n,) bool of the largest group of frames consistent with one camera (module docstring), its mean."""
    n = len(tested)
    agree = np.eye(n, dtype=bool)
    dist = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            d2, k = _pair_distance(tested[i], tested[j])
            dist[i, j] = dist[j, i] = d2
            agree[i, j] = agree[j, i] = d2 <= chi2_dist.isf(alpha, k)
    seed = min(range(n), key=lambda i: (-agree[i].sum(), dist[i][agree[i]].sum(), i))
    member = agree[seed].copy()
    for _ in range(max_passes):
        group = [e for e, m in zip(tested, member) if m]
        mean, dims, info = _weighted_mean(group)
        cov_mean = np.zeros((3, 3))
        cov_mean[np.ix_(dims, dims)] = np.linalg.inv(info[np.ix_(dims, dims)])
        new = np.array([_fits_mean(e, mean, cov_mean, alpha) for e in tested])
        new[seed] = True
        if np.array_equal(new, member):
            break
        member = new
    return member, mean


def _fits_mean(e: FrameEstimate, mean, cov_mean, alpha: float) -> bool:
    idx = np.array([PARAMS.index(p) for p in e.params])
    d = e.value[idx] - mean[idx]
    C = e.covariance[np.ix_(idx, idx)] + cov_mean[np.ix_(idx, idx)]
    return bool(d @ np.linalg.solve(C, d) <= chi2_dist.isf(alpha, idx.size))


def _pooled_sigma(tested: list[FrameEstimate]) -> float:
    """Per-axis residual σ pooled over the frames' own fits, px."""
    dof = sum(e.dof for e in tested)
    if dof <= 0:
        return float("nan")
    return float(np.sqrt(sum(e.dof * e.sigma_residual_px**2 for e in tested) / dof))


def _num(x):
    x = float(x)
    return x if np.isfinite(x) else None


__all__ = ["FrameEstimate", "ConsistencyResult", "fit_frames_alone", "check_consistency", "frames_consistency"]
