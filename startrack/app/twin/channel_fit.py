"""``[output] channel_noise_correlation``: how much of their noise a colour file's channels share.

A colour camera's channels are digitised on their own, and startrack's reader averages them into grey
(:func:`startrack.imageio.to_grey`): openstartracker's PNGs hold three channels that differ in 17 % of
the pixels, so their grey levels come in 1/3-ADU steps, at a noise (~0.33 ADU) below the file's 1-ADU
step. A twin with three equal channels is integer-valued at that noise, which the centroider treats
differently (its quantisation floor, 1/√12 ADU), so its noise and detections cannot match.

The real channels' correlation is measured on the star-free pixels of every colour frame
(:func:`startrack.render.channels.channel_correlation`, the median over frames); the model's ρ is
the one whose digitised channels, rendered on a star-free patch at the scene's sensor, sky and output
(:func:`startrack.render.channels.channel_adu`, then the output stage), correlate alike
(:func:`rho_for_correlation`; digitising lowers the correlation, most at sub-ADU noise). Frames whose
channels are equal (grey stored as colour) give no term, nor do frames whose grey noise is above
:data:`SUB_ADU_NOISE`: there the reader's 1/3-ADU steps are a small part of the noise, and on science_cam
(2.7 ADU) the term moved the later faint-end fit off its fit (not kept) and the twin detected 1.25× the
real stars, against 1.05× with equal channels.
"""

from __future__ import annotations

import numpy as np

from startrack.app.twin.estimate import Estimate

#: channels correlating above this are taken as equal (grey written as colour)
EQUAL_CHANNELS = 0.98
#: the term is fitted where the frames' grey noise is below this (ADU): there the channels' own digitising decides
#: what the centroider sees (1-ADU against 1/3-ADU steps, its quantisation floor); above it the steps are a small
#: part of the noise (module docstring)
SUB_ADU_NOISE = 1.0
#: side of the star-free patch :func:`rho_for_correlation` renders (px), and its generator's seed
PATCH_PX = 256
PATCH_SEED = 12345


def real_channel_correlation(frames) -> tuple[float, float, int]:
    """``(median, σ of the median, frames)`` of the colour frames' channel correlation over their star-free
    pixels (:func:`startrack.app.twin.measure.star_free_mask` of each frame's detections); NaN, NaN, 0 where no
    frame is colour."""
    from startrack.app.twin.measure import star_free_samples
    from startrack.render.channels import channel_correlation

    vals = []
    for f in frames:
        got = star_free_samples(f)
        if got is None or got[0].ndim != 3 or got[0].shape[2] < 3:  # no result, or a grey file
            continue
        raw, free = got
        r = channel_correlation(raw[:, :, :3], free)
        if np.isfinite(r):
            vals.append(r)
    if not vals:
        return float("nan"), float("nan"), 0
    v = np.asarray(vals)
    sig = float(1.2533 * np.std(v) / np.sqrt(v.size)) if v.size > 1 else float("nan")
    return float(np.median(v)), sig, int(v.size)


def patch_correlation(rho: float, sensor, output, lam_e: float, sigma_px: float = 0.0) -> float:
    """The digitised channels' correlation of a star-free :data:`PATCH_PX` patch of expected charge ``lam_e``
    (e) at ``sensor`` (:class:`startrack.render.sensor.SensorModel`) and ``output`` (``[output]``: dark
    subtraction, tone curve), channel noise correlation ``rho`` and pixel correlation ``sigma_px``."""
    from startrack.render.channels import channel_adu, channel_correlation
    from startrack.render.output import stored_levels

    lam = np.full((PATCH_PX, PATCH_PX), max(float(lam_e), 0.0))
    adu = channel_adu(lam, sensor, float(rho), np.random.default_rng(PATCH_SEED), sigma_px)
    return channel_correlation(stored_levels(adu, output, sensor.bit_depth))


def rho_for_correlation(target: float, sensor, output, lam_e: float, sigma_px: float = 0.0) -> float:
    """The ρ in [0, 1] whose :func:`patch_correlation` is ``target`` (bisection: it grows with ρ; the nearer bound
    where none is)."""
    lo, hi = 0.0, 1.0
    if patch_correlation(hi, sensor, output, lam_e, sigma_px) <= target:
        return 1.0
    if patch_correlation(lo, sensor, output, lam_e, sigma_px) >= target:
        return 0.0
    for _ in range(14):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if patch_correlation(mid, sensor, output, lam_e, sigma_px) < target else (lo, mid)
    return 0.5 * (lo + hi)


def _centroider_noise_adu(frame) -> float:
    """The noise the centroider measured on a frame (ADU; NaN without its result)."""
    res = getattr(frame, "result", None)
    cents = getattr(res, "centroids", None)
    return float(cents.noise_adu) if cents is not None else float("nan")


def channel_term(frames, scene) -> Estimate | None:
    """``[output] channel_noise_correlation`` for the colour frames ``frames`` (measured ``FrameMeasurement``s,
    their results kept) with the sensor, sky and output of ``scene`` (a :class:`startrack.scene.Scene`); None
    where no frame is colour, their channels are equal or the noise the centroider measured on them (median) is
    not below :data:`SUB_ADU_NOISE` (module docstring)."""
    from startrack.render.sensor import SensorModel

    noise = np.asarray([_centroider_noise_adu(f) for f in frames], float)
    if not (noise[np.isfinite(noise)].size and float(np.median(noise[np.isfinite(noise)])) < SUB_ADU_NOISE):
        return None
    real, sig, n = real_channel_correlation(frames)
    if n == 0 or not np.isfinite(real) or real >= EQUAL_CHANNELS:
        return None
    s = scene.sensor
    sensor = SensorModel.of_scene(s)
    lam = (scene.background.sky_e_per_s + s.dark_current_e_per_s) * s.exposure_s
    rho = rho_for_correlation(real, sensor, scene.output, lam, float(s.noise_correlation_px))
    got = patch_correlation(rho, sensor, scene.output, lam, float(s.noise_correlation_px))
    note = (
        f"the colour channels' correlation on star-free pixels {real:.3f}"
        + (f" ± {sig:.2g}" if np.isfinite(sig) else "")
        + f", median of {n} frame(s) (1: equal channels); the noise correlation ρ whose digitised channels, "
        f"rendered at the scene's sensor and sky, correlate alike ({got:.3f}): each channel its own noise, so the "
        "reader's grey levels come in 1/3-ADU steps as the real frames' do"
    )
    return Estimate(round(rho, 4), None, "measured", note)


__all__ = ["channel_term", "real_channel_correlation", "rho_for_correlation", "patch_correlation"]
