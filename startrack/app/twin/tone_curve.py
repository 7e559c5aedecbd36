"""The camera's tone curve ``[output] gamma`` from forced aperture photometry of catalogue stars.

The renderer's output stage (startrack.render.output) stores ``v = M (a/M)**(1/γ)`` for the sensor's
linear ADU ``a`` (``M = 2**bit_depth − 1``), so the frames' values are linearised by ``L_γ(v) = M (v/M)**γ``
(:func:`linearise`). With the right γ the light of a star in ``L_γ`` units is proportional to its
catalogue flux ``10**(−0.4 Hp)``, frame by frame, whatever the frame's background: γ is the exponent
that makes the slope of ln(aperture light) against ``−0.4 ln 10 · Hp`` equal to 1 (:func:`fit_tone_curve`).

The fit is taken without the selection bias a fit to detected stars has (faint detections are biased
bright: only stars that fluctuate up pass the threshold, which flattens the slope of a linear response
too): the light is measured at *every* isolated catalogue star's projected position
(:func:`frame_samples`, the frame's attitude refitted to the scene's camera), detected or not,
grouped by catalogue magnitude (bins of :data:`BIN_MAG` mag per frame, at least :data:`MIN_PER_BIN`
stars, the median light at least :data:`MIN_BIN_SNR` times its noise at γ = 1), and the bins' medians
are fitted. Each frame has its own intercept (a folder mixing gains and exposures: granasat_dmk's frames
differ by up to 2.4 mag in zero point); stars with a pixel within :data:`CLIP_MARGIN` of ``M`` (clipped:
bright stars on a bright background) are left out, so that clipping is not read as a compressive curve.
The aperture is the concentration's (r ≤ R, less the annulus R + 2 … R + 6 px mean,
:func:`startrack.app.twin.concentration.star_stamps`), so the PSF's shape does not enter.
σ(γ) is the larger of the jackknife over frames and the regression's slope error through dβ/dγ (on
simulated frames of γ 0.7, 1 and 1.8, 12 seeds each: pulls of RMS 1.1, γ low by 0–0.05, about 0.5σ).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BIN_MAG = 0.25
MIN_PER_BIN = 5
MIN_BIN_SNR = 5.0
#: stars with a pixel at or above M − CLIP_MARGIN (file units) are clipped
CLIP_MARGIN = 8.0
#: γ is searched within these bounds (the scene's [output] gamma allows 0.1–10)
GAMMA_RANGE = (0.25, 4.0)
#: isolation: no other catalogue star nor detection within the annulus's outer edge + this (px)
ISOLATION_MARGIN_PX = 2.0
LN10_04 = 0.4 * np.log(10.0)


def linearise(values, gamma: float, full_adu: float) -> np.ndarray:
    """``M (v/M)**γ``: file values ``v`` (clipped to [0, M]) back to the sensor's linear ADU (module docstring)."""
    M = float(full_adu)
    v = np.clip(np.asarray(values, float), 0.0, M)
    return v if gamma == 1.0 else M * (v / M) ** float(gamma)


@dataclass(frozen=True)
class FrameSample:
    """One frame's isolated catalogue stars: Hp (k,), their stamps (k, S, S) in file units, the stamp's
    aperture and annulus masks (S, S)."""

    hp_mag: np.ndarray
    stamps: np.ndarray
    aperture: np.ndarray
    annulus: np.ndarray


@dataclass(frozen=True)
class ToneCurveFit:
    """γ ± σ (σ NaN where undetermined); the slope of ln light against catalogue flux at γ = 1 (1: linear);
    how many frames, bins and stars the fit used; per frame left out, the jackknife's γ."""

    gamma: float
    sigma: float
    slope_linear: float
    n_frames: int
    n_bins: int
    n_stars: int
    jackknife: np.ndarray


def frame_samples(image, catalog, R_cam_icrs, camera, radius_px: int, detections_xy=None) -> FrameSample | None:
    """The isolated catalogue stars of one frame (module docstring): ``catalog`` projected with the attitude
    ``R_cam_icrs`` through ``camera``; stars with another catalogue star, or a detection (``detections_xy``
    (N, 2) px) farther than 2 px from it, within the annulus's outer edge + :data:`ISOLATION_MARGIN_PX` are
    left out. None when no star is left."""
    from startrack.app.twin.concentration import star_stamps
    from startrack.camera import stars_in_view

    rows, _, px = stars_in_view(catalog, np.asarray(R_cam_icrs, float), camera, margin_px=0.0)
    if not len(rows):
        return None
    reach = int(radius_px) + 6 + ISOLATION_MARGIN_PX
    d = np.hypot(px[:, None, 0] - px[None, :, 0], px[:, None, 1] - px[None, :, 1])
    np.fill_diagonal(d, np.inf)
    keep = d.min(axis=1) > reach if len(rows) > 1 else np.ones(1, bool)
    if detections_xy is not None and len(detections_xy):
        det = np.asarray(detections_xy, float)
        dd = np.hypot(px[:, None, 0] - det[None, :, 0], px[:, None, 1] - det[None, :, 1])
        keep &= ~np.any((dd > 2.0) & (dd <= reach), axis=1)
    idx = np.flatnonzero(keep)
    n, rr, ann, stamps = star_stamps(image, px[idx, 0], px[idx, 1], int(radius_px))
    got = [(k, s) for k, s in stamps]
    if not got:
        return None
    k = np.array([g[0] for g in got], np.int64)
    return FrameSample(
        hp_mag=np.asarray(catalog.mag, float)[rows[idx[k]]],
        stamps=np.stack([g[1] for g in got]),
        aperture=rr <= int(radius_px),
        annulus=ann,
    )


def aperture_light(sample: FrameSample, gamma: float, full_adu: float) -> tuple[np.ndarray, np.ndarray]:
    """``(light, noise)`` (k,) each: the aperture sum less the annulus mean of the stamps in ``L_γ`` units, and
    its noise from the annulus's scatter."""
    L = linearise(sample.stamps, gamma, full_adu)
    ann = L[:, sample.annulus]
    n_ap, n_ann = int(sample.aperture.sum()), int(sample.annulus.sum())
    light = L[:, sample.aperture].sum(axis=1) - ann.mean(axis=1) * n_ap
    noise = ann.std(axis=1) * np.sqrt(n_ap * (1.0 + n_ap / n_ann))
    return light, noise


def _bins(samples, full_adu: float) -> list[tuple[int, np.ndarray]]:
    """``(frame, star indices)`` of the bins the fit uses (module docstring), chosen at γ = 1."""
    out = []
    for j, s in enumerate(samples):
        light, noise = aperture_light(s, 1.0, full_adu)
        unclipped = s.stamps.reshape(len(s.hp_mag), -1).max(axis=1) < float(full_adu) - CLIP_MARGIN
        ok = unclipped & np.isfinite(light) & np.isfinite(s.hp_mag)
        hp = s.hp_mag
        for lo in np.arange(
            np.floor(hp[ok].min() / BIN_MAG) * BIN_MAG if ok.any() else 0.0, hp.max() + BIN_MAG, BIN_MAG
        ):
            b = np.flatnonzero(ok & (hp >= lo) & (hp < lo + BIN_MAG))
            if b.size >= MIN_PER_BIN and np.median(light[b]) >= MIN_BIN_SNR * np.median(noise[b]):
                out.append((j, b))
    return out


def _usable(bins) -> list[tuple[int, np.ndarray]]:
    """The bins of frames with at least two bins (a frame's intercept takes one)."""
    frames, counts = np.unique([j for j, _ in bins], return_counts=True)
    two = set(frames[counts >= 2].tolist())
    return [(j, b) for j, b in bins if j in two]


def _within_frames(f, x, y, w) -> tuple[float, float, np.ndarray, np.ndarray]:
    """``(β, Σ w xc², xc, yc)``: the weighted least-squares slope of ``y`` on ``x`` with an intercept per frame
    ``f`` (each frame's weighted means taken off; a frame without weight is left as it is); β NaN without
    spread."""
    xc, yc = x.astype(float), y.astype(float)
    for j in np.unique(f):
        s = f == j
        if np.sum(w[s]) > 0:
            xc[s] -= np.average(x[s], weights=w[s])
            yc[s] -= np.average(y[s], weights=w[s])
    sxx = float(np.sum(w * xc * xc))
    beta = float(np.sum(w * xc * yc) / sxx) if sxx > 0 else float("nan")
    return beta, sxx, xc, yc


def slope(samples, bins, gamma: float, full_adu: float) -> tuple[float, float]:
    """``(β, σ_β)``: the weighted slope of the bins' ln(median light) against ``−0.4 ln 10 · median Hp``, each
    frame with its own intercept (weights: the bins' star counts); NaN with fewer than 3 bins."""
    lights = [aperture_light(s, gamma, full_adu)[0] for s in samples]
    f, x, y, w = [], [], [], []
    for j, b in bins:
        m = float(np.median(lights[j][b]))
        if m > 0:
            f.append(j), x.append(-LN10_04 * float(np.median(samples[j].hp_mag[b]))), y.append(np.log(m))
            w.append(float(b.size))
    f, x, y, w = (np.asarray(v) for v in (f, x, y, w))
    if x.size < 3:
        return float("nan"), float("nan")
    beta, sxx, xc, yc = _within_frames(f, x, y, w)
    if sxx <= 0:
        return float("nan"), float("nan")
    dof = max(x.size - np.unique(f).size - 1, 1)
    s2 = float(np.sum(w * (yc - beta * xc) ** 2)) / dof
    return beta, float(np.sqrt(s2 / sxx))


def _solve_gamma(samples, bins, full_adu: float) -> float:
    """The γ in :data:`GAMMA_RANGE` whose slope is 1 (bisection in ln γ: the slope grows with γ); the nearer
    bound where none is."""
    lo, hi = np.log(GAMMA_RANGE[0]), np.log(GAMMA_RANGE[1])

    def f(lg):
        return slope(samples, bins, float(np.exp(lg)), full_adu)[0] - 1.0

    flo, fhi = f(lo), f(hi)
    if not (np.isfinite(flo) and np.isfinite(fhi)):
        return float("nan")
    if flo >= 0:
        return float(np.exp(lo))
    if fhi <= 0:
        return float(np.exp(hi))
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(mid) < 0 else (lo, mid)
        if hi - lo < 1e-4:
            break
    return float(np.exp(0.5 * (lo + hi)))


def _regression_sigma(samples, bins, gamma: float, full_adu: float) -> float:
    """σ(γ) from the slope's own σ through dβ/dγ (a 5 % step in γ); NaN where the slope does not move."""
    b1, sb = slope(samples, bins, gamma, full_adu)
    b2, _ = slope(samples, bins, gamma * 1.05, full_adu)
    dbdg = (b2 - b1) / (0.05 * gamma)
    return float(abs(sb / dbdg)) if np.isfinite(dbdg) and dbdg != 0 else float("nan")


def fit_tone_curve(samples, full_adu: float) -> ToneCurveFit | None:
    """γ from the frames' :class:`FrameSample` s (module docstring); None with fewer than 3 usable bins."""
    samples = [s for s in samples if s is not None and len(s.hp_mag)]
    bins = _usable(_bins(samples, full_adu)) if samples else []
    if len(bins) < 3:
        return None
    beta1, _ = slope(samples, bins, 1.0, full_adu)
    g = _solve_gamma(samples, bins, full_adu)
    if not np.isfinite(g):
        return None
    frames = sorted({j for j, _ in bins})
    jack = []
    if len(frames) >= 3:
        for out in frames:
            sub = [(j, b) for j, b in bins if j != out]
            if len(sub) >= 3:
                jack.append(_solve_gamma(samples, sub, full_adu))
    jack = np.asarray([v for v in jack if np.isfinite(v)], float)
    sigma = _regression_sigma(samples, bins, g, full_adu)
    if jack.size >= 3:  # the larger: 5 frames' jackknife alone gave pulls of RMS 1.3 on simulated frames, 1.1 with it
        n = jack.size
        sigma = float(np.nanmax([sigma, np.sqrt((n - 1) / n * np.sum((jack - jack.mean()) ** 2))]))
    n_stars = int(sum(b.size for _, b in bins))
    return ToneCurveFit(g, sigma, beta1, len(frames), len(bins), n_stars, jack)


def frame_offsets_mag(samples, exposures_s, full_adu: float, gamma: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """``(Δm, σ)`` (n,) each, mag: each frame's light per catalogue flux and second (its forced aperture
    photometry in ``L_γ`` units, the bins of :func:`fit_tone_curve` with a slope of 1) against the median frame's
    (> 0: the frame's stars fainter); NaN for a frame without two usable bins (``samples[i]`` None or too few
    stars). σ: the scatter of the frame's bins about their mean over √bins."""
    n = len(samples)
    dm, sig = np.full(n, np.nan), np.full(n, np.nan)
    keep = [i for i, s in enumerate(samples) if s is not None and len(s.hp_mag)]
    bins = _usable(_bins([samples[i] for i in keep], full_adu)) if keep else []
    per = {}
    for j, b in bins:
        s = samples[keep[j]]
        light = aperture_light(s, gamma, full_adu)[0]
        m = float(np.median(light[b]))
        if m > 0:
            per.setdefault(keep[j], []).append(-2.5 * np.log10(m) - float(np.median(s.hp_mag[b])))
    for i, v in per.items():
        if len(v) >= 2:
            dm[i] = float(np.mean(v)) - 2.5 * np.log10(1.0 / float(exposures_s[i]))
            sig[i] = float(np.std(v, ddof=1) / np.sqrt(len(v)))
    if np.isfinite(dm).any():
        dm -= np.nanmedian(dm)
    return dm, sig


#: the fitted γ is written where it is this many σ from 1: 8-bit / JPEG input; other input (16-bit TIFF, FITS,
#: PNG: a linear sensor unless the data clearly say otherwise) at TIGHT_SIGMAS and MIN_DEPARTURE from 1
CLEAR_SIGMAS = 3.0
TIGHT_SIGMAS = 5.0
MIN_DEPARTURE = 0.1


def measure_tone_curve(frames, catalog, camera, full_adu: float) -> tuple[ToneCurveFit | None, list]:
    """:func:`fit_tone_curve` on the identified :class:`~startrack.app.twin.measure.FrameMeasurement` s: each
    frame read again (:func:`startrack.imageio.read_image`, the reader's units), its catalogue stars projected
    with its attitude refitted to the scene's ``camera`` (``R_cam_icrs``), apertures of its concentration
    radius (at least :data:`startrack.app.twin.concentration.APERTURE_MIN_PX`). Returns the fit and the
    frames' :class:`FrameSample` s (None for a frame not identified or without isolated stars)."""
    from startrack.app.twin.concentration import APERTURE_MIN_PX
    from startrack.imageio import read_image

    samples = []
    for f in frames:
        if not f.identified or f.R_cam_icrs is None:
            samples.append(None)
            continue
        c = f.result.centroids if f.result is not None else None
        det = None if c is None else np.column_stack([c.x, c.y])
        R = max(int(f.concentration_radius_px), APERTURE_MIN_PX)
        samples.append(frame_samples(np.asarray(read_image(f.path), float), catalog, f.R_cam_icrs, camera, R, det))
    return fit_tone_curve(samples, full_adu), samples


def gamma_estimate(fit: ToneCurveFit | None, low_bit: bool, linearity=None):
    """``[output] gamma`` from the fit (module docstring): the fitted γ where it departs from 1 clearly
    (:data:`CLEAR_SIGMAS` σ on 8-bit / JPEG input; :data:`TIGHT_SIGMAS` σ and :data:`MIN_DEPARTURE` on other
    input), else 1, measured, with the fitted γ ± σ in the note; 1, assumed, without a fit. ``linearity``: the
    flux–magnitude slope of the detected stars ``(s, σ)`` (:func:`startrack.app.twin.terms.flux_slope`), quoted
    as the check it was."""
    from startrack.app.twin.estimate import Estimate, assumed

    check = ""
    if linearity is not None and np.isfinite(linearity[1]):
        check = (
            f"; the detected stars' flux-magnitude slope {linearity[0]:.3f} ± {linearity[1]:.3f} (one zero point "
            "over all frames, faint detections biased bright) is not used"
        )
    at_bound = fit is not None and not GAMMA_RANGE[0] < fit.gamma < GAMMA_RANGE[1]
    if at_bound:
        return assumed(
            1.0,
            f"tone curve not determined: the fit reached the bound {fit.gamma:g} of {GAMMA_RANGE} (slope at γ = 1: "
            f"{fit.slope_linear:.3f}; {fit.n_stars} stars in {fit.n_frames} frame(s)): a linear response taken" + check,
        )
    if fit is None or not np.isfinite(fit.sigma):
        return assumed(
            1.0,
            "tone curve not estimated (too few isolated catalogue stars over too narrow a "
            "magnitude range): a linear response taken" + check,
        )
    how = (
        f"forced aperture photometry of {fit.n_stars} isolated catalogue stars (detected or not) in {fit.n_frames} "
        f"frame(s), {fit.n_bins} bins of {BIN_MAG:g} mag: the γ whose linearised light M (v/M)^γ is proportional "
        f"to the catalogue flux within each frame (slope at γ = 1: {fit.slope_linear:.3f}); fitted γ "
        f"{fit.gamma:.3f} ± {fit.sigma:.3f} (the larger of the jackknife over frames and the slope's σ)"
    )
    k = CLEAR_SIGMAS if low_bit else TIGHT_SIGMAS
    dep = abs(fit.gamma - 1.0)
    if dep > k * fit.sigma and (low_bit or dep > MIN_DEPARTURE):
        return Estimate(float(fit.gamma), float(fit.sigma), "measured", how + check)
    why = f"within {k:g}σ of 1" if dep <= k * fit.sigma else f"within {MIN_DEPARTURE:g} of 1"
    return Estimate(1.0, float(fit.sigma), "measured", f"{how}: {why}, a linear response written{check}")


#: a response steeper than linear by this much (and 3σ) is reported (:func:`response_power`)
POWER_WARNING = 0.15


def response_power(samples, full_adu: float) -> tuple[float, float, int]:
    """``(p, σ, stars)``: the power of light against catalogue flux, star by star, where the binned fit cannot say.

    Every isolated unclipped star of the frames' :class:`FrameSample` s whose aperture light (file units) is at
    least :data:`MIN_BIN_SNR` times its noise: ``log10 light = p · (−0.4 Hp) + c_frame`` by least squares, each
    frame with its own intercept, after one clip at 3 robust σ (1: linear). Selecting bright-enough stars biases
    the faint end bright, which flattens the slope: a p above 1 is a lower bound. NaN with fewer than 5 stars.
    """
    xs, ys, fs = [], [], []
    for j, smp in enumerate(s for s in samples if s is not None and len(s.hp_mag)):
        light, noise = aperture_light(smp, 1.0, full_adu)
        unclipped = smp.stamps.reshape(len(smp.hp_mag), -1).max(axis=1) < float(full_adu) - CLIP_MARGIN
        ok = unclipped & np.isfinite(light) & (light > MIN_BIN_SNR * noise) & (light > 0)
        if np.count_nonzero(ok) >= 3:
            xs.append(-0.4 * smp.hp_mag[ok]), ys.append(np.log10(light[ok])), fs.append(np.full(ok.sum(), j))
    if not xs or sum(x.size for x in xs) < 5:
        return float("nan"), float("nan"), 0
    x, y, f = (np.concatenate(v) for v in (xs, ys, fs))
    keep = np.ones(x.size, bool)
    for _ in range(2):  # fit, clip at 3 robust σ, fit again
        p, sxx, xc, yc = _within_frames(f, x, y, keep.astype(float))
        if sxx <= 0:
            return float("nan"), float("nan"), 0
        res = yc - p * xc
        mad = 1.4826 * float(np.median(np.abs(res[keep] - np.median(res[keep]))))
        keep = np.abs(res) <= 3 * max(mad, 1e-6)
    dof = max(int(keep.sum()) - np.unique(f[keep]).size - 1, 1)
    sig = float(np.sqrt(np.sum(res[keep] ** 2) / dof / max(sxx, 1e-300)))
    return p, sig, int(keep.sum())


def response_power_term(samples, full_adu: float, gamma: float):
    """A diagnostic :class:`~startrack.app.twin.estimate.Estimate` of :func:`response_power` where the scene keeps a
    linear response (``gamma`` 1) and the frames' light is clearly steeper than linear (by :data:`POWER_WARNING`
    and 3σ: feb16's 8-bit copies, p ≈ 1.9); None otherwise. The twin is then linear where the camera is not, and
    what is fitted to it (PSF, zero point, faint end) is fitted to the wrong response."""
    from startrack.app.twin.estimate import Estimate

    if gamma != 1.0:
        return None
    p, sig, n = response_power(samples, full_adu)
    if not (np.isfinite(p) and np.isfinite(sig)) or p - 1.0 <= max(POWER_WARNING, 3.0 * sig):
        return None
    note = (
        f"the frames' aperture light grows as catalogue flux^{p:.2f} ± {sig:.2f} ({n} isolated unclipped stars, star "
        "by star, each frame its own intercept; a linear response gives 1, a little less with the selection of "
        "bright-enough stars): the camera's response is not linear, the twin's is ([output] gamma 1, the binned "
        "tone-curve fit undetermined), so its PSF, zero point and faint end are fitted to the wrong response"
    )
    return Estimate(p, sig, "measured", note)


__all__ = [
    "response_power_term",
    "response_power",
    "POWER_WARNING",
    "linearise",
    "FrameSample",
    "ToneCurveFit",
    "frame_samples",
    "aperture_light",
    "slope",
    "fit_tone_curve",
    "measure_tone_curve",
    "frame_offsets_mag",
    "gamma_estimate",
]
