"""The sensor terms of a camera twin from the frames' star-free tiles: gain, read noise, bias, sky, gradient.

The renderer's read-out (startrack.render.sensor; the scene's ``[sensor]``) gives a pixel of mean
level ``m`` ADU the variance ``r²/g² + (m - bias)/g`` (read noise ``r`` e, gain ``g`` e/ADU). The
photon transfer line ``var = a + b·m`` over the tiles of every frame (:func:`photon_transfer`)
measures ``g = 1/b`` when the tiles span enough levels, and only ``a = r²/g² - bias/g``: bias and
read noise trade off along it, and every pair on it reproduces each level's variance. Unless the
bias is given, the split with the fewest assumptions is taken: ``bias = 0`` and ``r² = a g²``
when ``a ≥ 0``, else ``r = 0`` and ``bias = -a g`` (both flagged as assumed).

When the line cannot be measured (one level: a single frame with a flat sky; 8-bit or JPEG frames,
whose tone curve and compression make the variance no photon count), the model is fitted directly
as an *effective* one: the noise at the level seen is attributed to the sky's shot noise
(``r = 0``, ``g = (m - bias)/var``) and said so. A dark-subtracted background (a level at ~0 with
pixels clipped at 0) is reproduced as a bias of ``dark_subtract_adu`` removed again at the output.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from startrack.app.twin.estimate import Estimate, assumed
from startrack.app.twin.noise import photon_transfer

#: the slope must exceed this many σ (and the tiles span this many noise σ) for a measured gain
MIN_SLOPE_SIGMAS = 5.0
MIN_SPAN_NOISE = 3.0


@dataclass(frozen=True)
class SensorEstimates:
    """Estimates of ``gain_e_per_adu``, ``read_noise_e``, ``bias_adu``, ``dark_subtract_adu`` and the mode
    (``"photon-transfer"``, ``"effective"``); ``transfer``: the fitted line, or None."""

    gain: Estimate
    read_noise: Estimate
    bias: Estimate
    dark_subtract: Estimate
    mode: str
    transfer: object


def _dark_subtracted(frames) -> bool:
    z = np.array([f.zero_fraction for f in frames])
    lvl = np.array([f.level_median_adu for f in frames])
    noise = np.array([f.level_q84_adu - f.level_median_adu for f in frames])
    return bool(np.median(z) > 0.02 and np.median(lvl) < 3.0 * max(np.median(noise), 1.0))


def _unclipped_level_noise(frames) -> tuple[float, float]:
    """Median level and σ (84th percentile - median) of the star-free pixels, over frames: robust to the clip at 0."""
    lvl = float(np.median([f.level_median_adu for f in frames]))
    sig = float(np.median([max(f.level_q84_adu - f.level_median_adu, 0.5) for f in frames]))
    return lvl, sig


def fit_sensor(frames, low_bit: bool, bias_adu: float | None = None) -> SensorEstimates:
    """Sensor estimates from :class:`~startrack.app.twin.measure.FrameMeasurement` s (see the module docstring).

    ``low_bit``: 8-bit or JPEG input (photon transfer not attempted); ``bias_adu``: a bias the user
    measured (dark frames), then read noise follows from the intercept.
    """
    frames = [f for f in frames if f.tiles is not None and f.tiles.mean_adu.size >= 4]
    if not frames:
        raise ValueError("no star-free background tiles in any frame (frames too small or full of stars)")
    if _dark_subtracted(frames):
        return _effective_dark_subtracted(frames)
    m = np.concatenate([f.tiles.mean_adu for f in frames])
    v = np.concatenate([f.tiles.var_adu2 for f in frames])
    n = np.concatenate([f.tiles.n for f in frames])
    pt = photon_transfer(m, v, n)
    noise = float(np.sqrt(np.median(v)))
    measured = (
        not low_bit and pt.slope_adu > MIN_SLOPE_SIGMAS * pt.sigma_slope and pt.mean_span_adu > MIN_SPAN_NOISE * noise
    )
    if measured:
        return _from_transfer(pt, bias_adu, len(frames))
    return _effective(frames, m, v, pt, bias_adu, low_bit)


def _from_transfer(pt, bias_adu, n_frames: int) -> SensorEstimates:
    g = 1.0 / pt.slope_adu
    sg = pt.sigma_slope / pt.slope_adu**2
    a, sa = pt.intercept_adu2, pt.sigma_intercept
    note = (
        f"photon transfer over {pt.n_tiles} star-free tiles of {n_frames} frame(s), "
        f"levels spanning {pt.mean_span_adu:.4g} ADU"
    )
    gain = Estimate(g, sg, "measured", note)
    if bias_adu is not None:
        r2 = (a + bias_adu * pt.slope_adu) * g * g
        r = float(np.sqrt(max(r2, 0.0)))
        sr = float(g * g * sa / (2 * max(r, 1e-9))) if r > 0 else None
        return SensorEstimates(
            gain,
            Estimate(r, sr, "measured", "from the photon-transfer intercept with the given bias"),
            Estimate(float(bias_adu), None, "assumed", "given (--bias-adu)"),
            Estimate(0.0, None, "assumed", "no dark subtraction seen (background well above 0)"),
            "photon-transfer",
            pt,
        )
    split = f"intercept {a:.4g} ± {sa:.3g} ADU² = r²/g² - bias/g: bias and read noise trade off along it"
    if a >= 0:
        r = float(np.sqrt(a) * g)
        sr = float(g * sa / (2 * np.sqrt(a))) if a > 0 else None
        rn = Estimate(r, sr, "assumed", f"{split}; bias taken as 0, read noise from the intercept")
        bias = assumed(0.0, f"{split}; 0 taken (give --bias-adu when known)")
    else:
        rn = assumed(0.0, f"{split}; negative intercept: read noise 0, bias from the intercept")
        bias = Estimate(float(-a * g), float(sa * g), "assumed", f"{split}; -intercept × gain (read noise 0)")
    return SensorEstimates(
        gain,
        rn,
        bias,
        Estimate(0.0, None, "assumed", "no dark subtraction seen (background well above 0)"),
        "photon-transfer",
        pt,
    )


def _effective(frames, m, v, pt, bias_adu, low_bit: bool) -> SensorEstimates:
    why = (
        "8-bit/JPEG input: photon transfer is ill-posed (tone curve, compression), an effective noise model"
        if low_bit
        else f"tile levels span only {pt.mean_span_adu:.3g} ADU (one level: photon transfer undetermined)"
    )
    lvl = float(np.median(m))
    var = float(np.median(v))
    b = float(bias_adu) if bias_adu is not None else 0.0
    sig_var = var * np.sqrt(2.0 / max(m.size, 1))
    if lvl - b > 0.5 * np.sqrt(var):
        g = (lvl - b) / var
        gain = Estimate(g, float(g * sig_var / var), "assumed", f"{why}: all noise taken as the sky's shot noise")
        rn = assumed(0.0, f"{why}: read noise folded into the sky's shot noise")
    else:  # no signal above the bias: the noise is read noise at an assumed gain of 1
        gain = assumed(1.0, f"{why}: level at the bias, gain 1 e/ADU taken")
        rn = Estimate(
            float(np.sqrt(var)), float(sig_var / (2 * np.sqrt(var))), "assumed", f"{why}: all noise as read noise"
        )
    bias = Estimate(b, None, "assumed", "given (--bias-adu)" if bias_adu is not None else f"{why}: 0 taken")
    ds = Estimate(0.0, None, "assumed", "no dark subtraction seen (background well above 0)")
    return SensorEstimates(gain, rn, bias, ds, "effective", pt)


def _effective_dark_subtracted(frames) -> SensorEstimates:
    lvl, sig = _unclipped_level_noise(frames)
    d = float(np.ceil(6.0 * sig + 2.0))
    why = (
        "dark-subtracted frames (background at ~0 ADU, clipped): level and σ from the median and 84th "
        "percentile of the star-free pixels, reproduced as a bias removed again at the output"
    )
    if lvl > 0.5 * sig:
        g = lvl / sig**2
        gain = Estimate(float(g), None, "assumed", f"{why}; noise taken as the sky's shot noise")
        rn = assumed(0.0, f"{why}; read noise folded into the sky's shot noise")
    else:
        gain = assumed(1.0, f"{why}; no level above 0: gain 1 e/ADU taken")
        rn = Estimate(float(sig), None, "assumed", f"{why}; noise taken as read noise")
    return SensorEstimates(
        gain,
        rn,
        Estimate(d, None, "assumed", f"{why}; bias = dark_subtract_adu"),
        Estimate(d, None, "measured", f"{why}: {np.median([f.zero_fraction for f in frames]):.1%} of pixels at 0"),
        "effective",
        None,
    )


def sky_and_gradient(frames, sensor: SensorEstimates, exposure_s) -> tuple[Estimate, Estimate, list]:
    """``sky_e_per_s`` (median over frames; per-frame values returned too) and ``gradient_fraction`` [gx, gy].

    The sky is the background plane's level above the bias (plus the dark subtraction), in
    electrons per second; dark current cannot be told from the sky without dark frames and is in it.
    """
    g = float(sensor.gain.value)
    bias = float(sensor.bias.value) - float(sensor.dark_subtract.value)
    per_frame, gx, gy, plane_sig = [], [], [], []
    for f, t in zip(frames, exposure_s):
        if f.plane is None:
            per_frame.append(float("nan"))
            continue
        level = f.plane.level_adu if sensor.dark_subtract.value == 0 else max(f.level_median_adu, 0.0)
        sky_adu = level - bias
        per_frame.append(float(sky_adu * g / t))
        # a gradient is a fraction of the sky: not of a level within its own noise of 0 (a dark-subtracted
        # frame's under a power-law curve: its linearised level is the bias's, ± the plane's σ)
        if sky_adu > 3.0 * float(f.plane.sigma[0]) and sensor.dark_subtract.value == 0:
            gx.append(f.plane.slope_x_adu / sky_adu)
            gy.append(f.plane.slope_y_adu / sky_adu)
            sl, sx, sy = f.plane.sigma  # one frame: the plane fit's own σ (statistical only)
            plane_sig.append((sl * g / t, sx / sky_adu, sy / sky_adu))
    s = np.asarray(per_frame, float)
    s = s[np.isfinite(s)]
    one = s.size == 1 and len(plane_sig) == 1
    sky_sig = float(np.std(s) / np.sqrt(s.size)) if s.size > 1 else (float(plane_sig[0][0]) if one else None)
    note = f"median over {s.size} frame(s) of the background plane above the bias; dark current included"
    if s.size > 1:
        note += f" (frames range {s.min():.4g}–{s.max():.4g} e/s)"
    sky = Estimate(float(max(np.median(s), 0.0)), sky_sig, "measured", note)
    if not gx:
        grad = assumed((0.0, 0.0), "no background above the bias to measure a gradient on")
    else:
        g_sum = np.abs(np.asarray(gx)) + np.abs(np.asarray(gy))
        shrink = np.minimum(1.0, 2.0 / np.maximum(g_sum, 1e-12))  # |gx| + |gy| <= 2: the sky stays >= 0
        gxa, gya = np.asarray(gx) * shrink, np.asarray(gy) * shrink
        if gxa.size > 1:
            sig = (float(np.std(gxa) / np.sqrt(gxa.size)), float(np.std(gya) / np.sqrt(gya.size)))
        else:
            sig = (float(plane_sig[0][1]), float(plane_sig[0][2]))
        mx, my = float(np.median(gxa)), float(np.median(gya))
        k = min(1.0, 2.0 / max(abs(mx) + abs(my), 1e-12))  # the medians of frames within it may not be
        grad = Estimate(
            (mx * k, my * k),
            sig,
            "measured",
            f"robust plane over star-free tiles, median over {gxa.size} frame(s)"
            + ("; one frame: σ of its plane fit" if gxa.size == 1 else ""),
        )
    return sky, grad, per_frame


__all__ = ["SensorEstimates", "fit_sensor", "sky_and_gradient"]
