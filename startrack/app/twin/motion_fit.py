"""The twin's ``[motion]``: the body rate that trails the real frames' stars, or zero when they are not trailed.

From each identified frame's trailed-PSF fits (:mod:`startrack.app.twin.trail`, measured by
:mod:`startrack.app.twin.measure`) the rate ω (camera axes) is fitted to all stars of all frames at
once, each frame by its own exposure. A narrow field's trails from a rate about the x and y axes are
one constant elongation, which an elliptical PSF gives too: the rate is a trail only when it also
follows the field as a rate does (roll about the boresight, projection), better than one constant
elongation (:func:`elongation_tests`). When it does not but the elongation differs between frames
(the body turned differently during each; an optical elongation is the same in every frame), grows
with the exposure where the exposures differ (an optical one does not) and at least half of the
frames with enough stars are trailed significantly on their own, each frame's trail is its stars' mean
trail (:func:`frame_trail_rates`: a rate about the x and y axes, rendered for that frame by the replay)
and ω the component-wise median of those rates (signs aligned, ω and −ω giving the same trails), its σ
from their scatter. Otherwise the elongation is the PSF's (``[optics] psf_ellipticity``). A trail is
also refused where the brightest stars are narrower than a trail of its length could make them
(:func:`trailed_sigma_floor_px`): every star of a frame trails alike. ω is
written only when significant (:attr:`startrack.app.twin.trail.RateFit.significant`), else
``[motion]`` stays zero and says why. With an unknown exposure, the trail ``ω·t`` is what the frames
give: ω is the rate over the assumed exposure, marked assumed. When a trail is written, the PSF σ is
the trailed fits' un-trailed one and the PSF round (the trail carries the elongation), so that the
renderer does not widen the stars twice.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from startrack.app.twin.estimate import Estimate, assumed
from startrack.app.twin.trail import (
    MIN_LENGTH_SIGMA,
    SIGNIFICANCE,
    RateFit,
    fit_body_rate,
    predicted_q,
    q_weights,
    star_size_px,
)
from startrack.centroid.stars import DEFAULT_PSF_SIGMA_PX

#: Δχ² by which the rate's trails must beat one constant elongation (a PSF's) to be taken as a trail
FIELD_PATTERN_CHI2 = 9.0
#: frames that differ are trailed only if their trails grow with the exposure at least as t^this
#: (when their exposures span a factor 2 or more)
MIN_EXPOSURE_SLOPE = 0.5


def _size_px(f, tf, ok) -> np.ndarray:
    """The stars' size σ: the frame's elliptical PSF fits' median geometric-mean σ, else each trailed fit's
    :func:`~startrack.app.twin.trail.star_size_px`."""
    psf = getattr(f, "psf", None)
    if psf is not None and np.any(psf.ok):
        return np.full(int(ok.sum()), float(np.median(psf.sigma_px[psf.ok])))
    return star_size_px(tf.q_px2[ok], tf.sigma_px[ok])


def _frame_data(frames, exposures_s):
    """Per frame: (m_px (N, 2, 3) scaled by the exposure, q (N, 2), σ_q (N, 2), σ (N,)), ok stars only."""
    out = []
    for f, t in zip(frames, exposures_s):
        tf = getattr(f, "trail", None)
        if tf is None or f.trail_rate_matrix is None:
            out.append(None)
            continue
        ok = tf.ok & np.all(np.isfinite(f.trail_rate_matrix), axis=(1, 2))
        out.append((f.trail_rate_matrix[ok] * float(t), tf.q_px2[ok], tf.q_sigma_px2[ok], _size_px(f, tf, ok)))
    return out


def elongation_tests(data, rate: RateFit) -> dict:
    """Is the stars' elongation a trail, or the PSF's own (the same over the field and the frames)?

    On the stars ``rate`` kept, weighted χ² of three models of the trail components: one constant
    (an elliptical PSF), one constant per frame, and the rate's trails. With ``s²`` the smallest reduced
    χ² of the three (the stars' shapes scatter beyond their fit errors), ``field_pattern_chi2`` =
    (χ²_constant − χ²_rate) / s² (> 9: the trails follow the field as the rate predicts, which a PSF's
    constant ellipticity does not) and ``frames_differ_chi2`` = (χ²_constant − χ²_per-frame) / s²
    against ``frames_differ_threshold``, the χ² of 2·(frames − 1) degrees of freedom exceeded with the
    probability of 3σ (the elongation changes between frames: motion, not optics).
    """
    from scipy.stats import chi2 as chi2_dist

    have = [d for d in data if d is not None and d[1].shape[0]]
    frame = np.concatenate([np.full(d[1].shape[0], k) for k, d in enumerate(have)])
    m, q, qs = (np.concatenate([d[k] for d in have]) for k in range(3))
    keep = rate.kept if rate.kept.size == q.shape[0] else np.ones(q.shape[0], bool)
    m, q, frame = m[keep], q[keep], frame[keep]
    w2 = q_weights(qs[keep], q.shape) ** 2
    qbar = (q * w2).sum(axis=0) / w2.sum(axis=0)
    c_const = float(np.sum((q - qbar) ** 2 * w2))
    c_frames, n_frames = 0.0, 0
    for k in np.unique(frame):
        sel = frame == k
        qk = (q[sel] * w2[sel]).sum(axis=0) / w2[sel].sum(axis=0)
        c_frames += float(np.sum((q[sel] - qk) ** 2 * w2[sel]))
        n_frames += 1
    c_rate = float(np.sum((q - predicted_q(m, rate.omega_rad_per_s)) ** 2 * w2))
    n = q.size
    s2 = max(min(c_const / max(n - 2, 1), c_frames / max(n - 2 * n_frames, 1), c_rate / max(n - 3, 1)), 1e-300)
    df = 2 * (n_frames - 1)
    return {
        "field_pattern_chi2": (c_const - c_rate) / s2,
        "frames_differ_chi2": (c_const - c_frames) / s2,
        "frames_differ_threshold": float(chi2_dist.isf(0.00135, df)) if df > 0 else float("inf"),
        "frames": n_frames,
    }


def fit_frames_rate(frames, exposures_s) -> tuple[RateFit, list, str, dict]:
    """``(rate, per_frame, how, tests)``: the rate chosen (see the module docstring), the per-frame fits
    (None where a frame has no trail fits), ``"global"``, ``"per-frame median"`` or ``"none"``, and
    :func:`elongation_tests` (empty without stars). The chosen rate has ``reason`` set when the
    elongation is not a trail by those tests."""
    data = _frame_data(frames, exposures_s)
    have = [d for d in data if d is not None and d[1].shape[0]]
    per = [None if d is None else fit_body_rate(*d) for d in data]
    if not have:
        return fit_body_rate(np.zeros((0, 2, 3)), np.zeros((0, 2))), per, "none", {}
    glob = fit_body_rate(*(np.concatenate([d[k] for d in have]) for k in range(4)))
    if glob.reason:
        return glob, per, "global", {}
    tests = elongation_tests(data, glob)
    fitted = [r for r in per if r is not None and not r.reason]
    if glob.significant and tests["field_pattern_chi2"] > FIELD_PATTERN_CHI2:
        return glob, per, "global", tests
    differ = tests["frames_differ_chi2"] > tests["frames_differ_threshold"]
    tests["exposure_slope"] = _exposure_slope(per, exposures_s)
    grows = not np.isfinite(tests["exposure_slope"]) or tests["exposure_slope"] >= MIN_EXPOSURE_SLOPE
    if not differ or not grows or not fitted or sum(r.significant for r in fitted) * 2 < len(fitted):
        return _not_a_trail(glob, tests), per, "global", tests
    own = [w for w in _own_rates(frames, exposures_s) if w is not None]
    if len(own) >= 2:  # each frame's own (constant-elongation) trail: no roll, which none determines
        ref = max(own, key=lambda w: float(np.linalg.norm(w)))
        om = np.array([w * (1.0 if w @ ref >= 0 else -1.0) for w in own])
    else:
        ref = max(fitted, key=lambda r: r.significance).omega_rad_per_s
        om = np.array([r.omega_rad_per_s * (1.0 if r.omega_rad_per_s @ ref >= 0 else -1.0) for r in fitted])
    med = np.median(om, axis=0)
    sd = 1.2533 * 1.4826 * np.median(np.abs(om - med), axis=0) / np.sqrt(len(om))
    rate = RateFit(
        med,
        np.diag(sd**2),
        float(np.median([r.significance for r in fitted])),
        int(sum(r.n_stars for r in fitted)),
        int(sum(r.n_input for r in fitted)),
        float(np.median([r.median_length_px for r in fitted])),
        float(np.median([r.median_sigma_px for r in fitted])),
        float(np.median([r.rms_px2 for r in fitted])),
    )
    return rate, per, "per-frame median", tests


def _exposure_slope(per: list, exposures_s) -> float:
    """α of ``trail length ∝ t^α`` over the frames with a fitted trail (NaN when their exposures span less
    than a factor 2): a trail grows with the exposure (α = 1), an optical elongation does not (α = 0)."""
    pairs = [
        (float(t), r.median_length_px)
        for r, t in zip(per, exposures_s)
        if r is not None and not r.reason and r.median_length_px > 0 and t and t > 0
    ]
    if len(pairs) < 3:
        return float("nan")
    t, length = np.log(np.array(pairs)).T
    if np.ptp(t) < np.log(2.0):
        return float("nan")
    return float(np.polyfit(t, length, 1)[0])


def _not_a_trail(glob: RateFit, tests: dict) -> RateFit:
    """``glob`` with the reason its elongation is taken as the PSF's."""
    if not glob.significant:
        return glob
    slope = tests.get("exposure_slope", float("nan"))
    grows = "" if not np.isfinite(slope) else f"; trail length ∝ exposure^{slope:.2f}"
    why = (
        "the elongation is one the PSF gives (rate against one constant elongation "
        f"Δχ² {tests['field_pattern_chi2']:.1f} ≤ {FIELD_PATTERN_CHI2:g}; frames differ by Δχ² "
        f"{tests['frames_differ_chi2']:.1f} against {tests['frames_differ_threshold']:.1f}{grows}, a trail's "
        f"grows as exposure^1, needed ≥ {MIN_EXPOSURE_SLOPE:g}): [optics] psf_ellipticity, not a trail"
    )
    return replace(glob, reason=why)


def trailed_sigma_floor_px(length_px: float) -> float:
    """The smallest σ (px) the centroider can measure on a star trailed over ``length_px``: a point source's
    pixel-sampled variance (1/12 px²) plus the trail's, L²/12 along it and none across, in the centroider's
    ``√(½ (σ_xx² + σ_yy²))`` (:func:`startrack.centroid.stars._psf_of_windows`): ``√(L²/24 + 1/12)``."""
    return float(np.sqrt(float(length_px) ** 2 / 24.0 + 1.0 / 12.0))


def _bright_stars_trailed(rate: RateFit, frames) -> RateFit:
    """``rate``, with the reason it is not a trail when the brightest stars are narrower than a trail of its
    median length could be (:func:`trailed_sigma_floor_px`; the centroider's σ of each frame's brightest
    unsaturated stars, median over frames). Every star of a frame trails alike: trails the fainter stars'
    fits give but the bright stars do not show are the faint stars' diffuse shape (feb16: 6.4 px fitted,
    bright stars 1.05–1.4 px against a floor of 1.34 px), not motion. Frames whose centroider found no star
    to measure (its σ then :data:`startrack.centroid.stars.DEFAULT_PSF_SIGMA_PX`) are left out."""
    bright = np.array([float(getattr(f, "psf_sigma_centroider_px", np.nan)) for f in frames], float)
    bright = bright[np.isfinite(bright) & (bright != DEFAULT_PSF_SIGMA_PX)]
    floor = trailed_sigma_floor_px(rate.median_length_px)
    if bright.size == 0 or float(np.median(bright)) >= floor:
        return rate
    why = (
        f"the brightest stars' σ (centroider, median of {bright.size} frames) is {float(np.median(bright)):.2f} px, "
        f"below the {floor:.2f} px a trail of the fitted {rate.median_length_px:.2f} px gives a point source: the "
        "fainter stars' elongation is their shape, not motion"
    )
    return replace(rate, reason=why)


def _rate_note(rate: RateFit, how: str, per: list) -> str:
    sig = [r for r in per if r is not None and not r.reason]
    n_sig = sum(r.significant for r in sig)
    return (
        f"body rate fitted to the trails of {rate.n_stars} of {rate.n_input} stars (trailed-PSF fits; {how}"
        f"{'' if how == 'global' else ' of ' + str(len(sig)) + ' frames'}): trail variance at "
        f"{rate.significance:.1f}σ, median trail {rate.median_length_px:.2f} px against the stars' size σ "
        f"{rate.median_sigma_px:.2f} px; {n_sig} of {len(sig)} frame(s) trailed on their own"
    )


def motion_terms(frames, exposures_s, exposure: Estimate) -> tuple[dict, RateFit, dict]:
    """``({"angular_rate_deg_per_s": Estimate}, rate, report)`` for the identified ``frames``.

    The Estimate is ω in deg/s (camera axes) with its per-axis 1σ when significant, else ``[0, 0, 0]``
    assumed with the reason; with an assumed ``exposure`` a significant ω is marked assumed too (the
    rate over that exposure). ``report`` holds the chosen rate, its significance and the per-frame fits.
    """
    rate, per, how, tests = fit_frames_rate(frames, exposures_s)
    if rate.significant:
        rate = _bright_stars_trailed(rate, frames)
    own = frame_trail_rates(frames, exposures_s, how) if rate.significant and not rate.reason else [None] * len(frames)
    deg = [float(v) for v in np.degrees(rate.omega_rad_per_s)]
    sd = [float(v) for v in np.degrees(rate.sigma_rad_per_s)]
    report = {
        "how": how,
        "significant": bool(rate.significant),
        "angular_rate_deg_per_s": deg,
        "sigma_deg_per_s": sd,
        "significance": rate.significance,
        "median_trail_px": rate.median_length_px,
        "median_sigma_px": rate.median_sigma_px,
        "stars": rate.n_stars,
        "reason": rate.reason,
        "exposure_assumed": exposure.status == "assumed",
        "tests": tests,
        "per_frame": [
            None
            if r is None
            else {
                "name": f.name,
                "angular_rate_deg_per_s": [float(v) for v in np.degrees(r.omega_rad_per_s)],
                "sigma_deg_per_s": [float(v) for v in np.degrees(r.sigma_rad_per_s)],
                "significance": r.significance,
                "median_trail_px": r.median_length_px,
                "stars": r.n_stars,
                "reason": r.reason,
                "own_rate_deg_per_s": None if w is None else [float(v) for v in np.degrees(w)],
            }
            for f, r, w in zip(frames, per, own)
        ],
    }
    if rate.reason:
        est = assumed([0.0, 0.0, 0.0], f"no trail fitted: {rate.reason}; [motion] stays zero")
        return {"angular_rate_deg_per_s": est}, rate, report
    note = _rate_note(rate, how, per)
    if not rate.significant:
        why = (
            f"not significant (needs > {SIGNIFICANCE:g}σ and a median trail ≥ {MIN_LENGTH_SIGMA:g} × the "
            "stars' size σ): "
            f"no motion rendered; fitted {[round(v, 5) for v in deg]} ± {[round(v, 5) for v in sd]} deg/s"
        )
        return {"angular_rate_deg_per_s": assumed([0.0, 0.0, 0.0], f"{note}; {why}")}, rate, report
    value = [round(v, 8) for v in deg]
    if exposure.status == "assumed":
        note += (
            f"; the exposure is unknown: the frames give the trail ω·t, and ω is the rate over the assumed "
            f"{float(exposure.value):g} s exposure"
        )
        return {"angular_rate_deg_per_s": Estimate(value, sd, "assumed", note)}, rate, report
    est = Estimate(value, sd, "measured", note + "; sign-free (−ω trails alike)")
    return {"angular_rate_deg_per_s": est}, rate, report


def frame_trail_rates(frames, exposures_s, how: str) -> list:
    """Per frame, the rate (rad/s, camera axes, (3,)) that gives its stars their own trail, or None.

    Only where the chosen rate is ``"per-frame median"`` (:func:`fit_frames_rate`): the frames trail
    differently and, within a frame, as one constant elongation (the rate's field pattern is not
    significant). Each frame's trail is then the weighted mean of its stars' trail tensors ``q̄`` (the
    constant-per-frame model of :func:`elongation_tests`): the segment ``d`` of length ``√(12 |q̄|)`` along
    its direction, turned into the rate about the camera's x and y axes that moves the frame's stars by
    ``d`` over its exposure (least squares on their mean pixel motion per rate; no roll, which the
    elongation does not determine). A frame without trail fits, or any frame with a global rate: None
    (the scene's ``[motion]``). Sign-free, as every rate here.
    """
    if how != "per-frame median":
        return [None] * len(frames)
    return _own_rates(frames, exposures_s)


def _own_rates(frames, exposures_s) -> list:
    """Each frame's translation rate from its mean trail tensor (:func:`frame_trail_rates`), or None."""
    from startrack.app.twin.trail import q_weights

    out = [None] * len(frames)
    for k, (f, t) in enumerate(zip(frames, exposures_s)):
        tf, m = getattr(f, "trail", None), getattr(f, "trail_rate_matrix", None)
        if tf is None or m is None or not t or t <= 0:
            continue
        ok = tf.ok & np.all(np.isfinite(m), axis=(1, 2)) & np.all(np.isfinite(tf.q_sigma_px2), axis=1)
        if ok.sum() < 3:
            continue
        w2 = q_weights(tf.q_sigma_px2[ok], tf.q_px2[ok].shape) ** 2
        q = (tf.q_px2[ok] * w2).sum(axis=0) / w2.sum(axis=0)
        length = float(np.sqrt(12.0 * np.hypot(q[0], q[1])))
        th = 0.5 * float(np.arctan2(q[1], q[0]))
        d = length * np.array([np.cos(th), np.sin(th)])
        mxy = np.mean(m[ok], axis=0)[:, :2] * float(t)  # px per rad: rates about x and y
        wxy, *_ = np.linalg.lstsq(mxy, d, rcond=None)
        om = np.array([wxy[0], wxy[1], 0.0])
        big = int(np.argmax(np.abs(om)))
        out[k] = om * (1.0 if om[big] >= 0 else -1.0)
    return out


def untrailed_optics(optics: dict, frames) -> dict:
    """``[optics]`` with the PSF σ the trailed fits' un-trailed one (median over stars) and the PSF round."""
    s = np.concatenate([f.trail.sigma_px[f.trail.ok] for f in frames if getattr(f, "trail", None) is not None])
    if s.size < 3:
        return optics
    med = float(np.median(s))
    sd = float(1.2533 * np.std(s) / np.sqrt(s.size))
    out = dict(optics)
    out["psf_sigma_px"] = Estimate(
        med, sd, "measured", f"median un-trailed σ of {s.size} trailed-PSF fits (the trail is rendered by [motion])"
    )
    note = "the trail ([motion]) carries the stars' elongation"
    out["psf_ellipticity"] = assumed(0.0, note)
    out["psf_angle_deg"] = assumed(0.0, note)
    return out


__all__ = ["fit_frames_rate", "frame_trail_rates", "motion_terms", "trailed_sigma_floor_px", "untrailed_optics"]
