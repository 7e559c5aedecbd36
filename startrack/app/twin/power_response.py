"""A power-law response for dark-subtracted frames whose binned tone curve is undetermined (feb16).

Dark-subtracted frames (background at ~0 ADU, most star-free pixels at 0) leave the binned tone-curve fit
(:mod:`startrack.app.twin.tone_curve`) too few background levels to work with, and the scene used to stay
linear although the stars' aperture light grows as a power p of catalogue flux clearly above 1
(:func:`~startrack.app.twin.tone_curve.response_power_term`: feb16 p = 1.84–1.89 ± 0.10). A linear twin of such a
camera must choose between the stars' light and their width: feb16's twin had the light and a PSF σ 1.6× the
real one, and identified 1.3× the real stars.

Where both hold, :func:`power_response` gives the scene ``[output] gamma`` = 1/p (where the binned fit did give
a γ, p = 1/γ and only the sensor below is taken from here: the linear model's level, a bias removed again
after the curve, leaves such a twin's background at 0), i.e. the file value
``v = round(M (a/M)^p)`` of the sensor's ADU ``a``, with no dark level subtracted after the curve (the camera
removed it before its curve). The sensor's level ``L`` and noise ``σ`` (ADU, before the curve) are those
whose curve gives the star-free pixels' lowest file levels: with ``a = max(round(L + σ z), 0)``,
``P(v <= j) = Φ((K_j + 0.5 − L)/σ)``, ``K_j`` the largest ``a`` with ``v <= j``; the fractions of pixels at 0
and at most 1 fix ``L`` and ``σ``, those at 2 and 3 are the check quoted in the note. The gain is 1 e/ADU
(assumed: the curve hides the photon transfer) and what the centroider sees (its noise, the detection's,
the light in the box and window, the faint end) is matched by rendering afterwards, as for other frames.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr, ndtri

from startrack.app.twin.estimate import Estimate, assumed

#: file levels whose fractions are measured (0 .. LEVELS - 1)
LEVELS = 4


def file_level_fractions(frames) -> tuple[np.ndarray, int]:
    """``(fractions (LEVELS,), pixels)``: the share of the identified frames' star-free samples (each colour
    channel of a colour file) at the file values 0, 1, 2, 3 (:func:`~startrack.app.twin.measure.star_free_samples`)."""
    from startrack.app.twin.measure import star_free_samples

    counts, total = np.zeros(LEVELS), 0
    for got in filter(None, map(star_free_samples, frames)):
        samples, free = got
        values = samples[free]  # (N,) grey or (N, channels)
        total += values.size
        counts += np.bincount(np.clip(values.ravel(), 0, LEVELS).astype(np.int64), minlength=LEVELS + 1)[:LEVELS]
    if total == 0:
        raise ValueError("no star-free pixels to measure the file levels on")
    return counts / total, int(total)


@dataclass(frozen=True)
class CurvedBackground:
    """The sensor's background under a curve: ``level_adu`` L and ``sigma_adu`` σ (ADU before the curve) and the
    file-level fractions they give (``predicted``, against the ``measured`` ones)."""

    level_adu: float
    sigma_adu: float
    predicted: np.ndarray
    measured: np.ndarray


def level_thresholds(power: float, full_adu: float, levels: int = LEVELS) -> np.ndarray:
    """``K_j`` (j = 0 .. levels − 1): the largest integer ADU ``a`` whose file value ``round(M (a/M)^p)`` is <= j."""
    j = np.arange(levels, dtype=float)
    edge = float(full_adu) * ((j + 0.5) / float(full_adu)) ** (1.0 / float(power))  # v <= j  <=>  a < edge
    return np.ceil(edge) - 1.0


def curved_background(fractions, power: float, full_adu: float) -> CurvedBackground:
    """L and σ whose Gaussian noise, digitised (clipped at 0) and put through ``v = round(M (a/M)^p)``, gives the
    file-level ``fractions`` (at 0, 1, ...) at 0 and at most 1 (module docstring)."""
    f = np.asarray(fractions, float)
    if f.size < 2 or not (0.0 < f[0] < 1.0 and f[0] + f[1] < 1.0 and f[1] > 0.0):
        raise ValueError(f"the file-level fractions {f} do not fix a level and a noise (0 < P0 < P0 + P1 < 1 needed)")
    if not (np.isfinite(power) and power > 0):
        raise ValueError(f"power must be > 0, got {power!r}")
    K = level_thresholds(power, full_adu, f.size)
    z0, z1 = ndtri(f[0]), ndtri(f[0] + f[1])
    sigma = (K[1] - K[0]) / (z1 - z0)
    level = K[0] + 0.5 - sigma * z0
    cum = ndtr((K + 0.5 - level) / sigma)
    return CurvedBackground(float(level), float(sigma), np.diff(np.concatenate([[0.0], cum])), f)


@dataclass(frozen=True)
class PowerResponse:
    """What the scene gets: ``gamma`` (1/p), the ``sensor`` estimates under the curve, and the ``background`` fit."""

    gamma: Estimate
    sensor: object
    background: CurvedBackground


def power_response(frames, power: Estimate | None, sensor, full_adu: float) -> PowerResponse | None:
    """The power-law response of dark-subtracted frames (module docstring), or None where it does not apply: no
    response power beyond linear (``power`` None, :func:`~startrack.app.twin.tone_curve.response_power_term`),
    frames not dark-subtracted (``sensor.dark_subtract`` 0), or fractions that fix no noise.

    ``frames``: the identified :class:`~startrack.app.twin.measure.FrameMeasurement` s (their ``result`` kept);
    ``sensor``: :func:`~startrack.app.twin.sensor_fit.fit_sensor`'s estimates of the file-unit frames.
    """
    if power is None or float(sensor.dark_subtract.value) <= 0.0:
        return None
    p = float(power.value)
    p_sig = float(power.sigma) if power.sigma is not None else float("nan")
    fractions, n = file_level_fractions(frames)
    try:
        bg = curved_background(fractions, p, full_adu)
    except ValueError:
        return None
    if not (bg.sigma_adu > 0 and bg.level_adu >= 0.0):  # a level below the ADC's 0: not this model
        return None
    shares = ", ".join(f"{m:.4f}/{q:.4f}" for m, q in zip(bg.measured, bg.predicted))
    source = f"aperture light ∝ flux^{p:.2f} ± {p_sig:.2f}" if np.isfinite(p_sig) else f"{power.note}: p = {p:.3f}"
    why = (
        f"dark-subtracted frames with a power-law response ({source}): the "
        f"curve v = M (a/M)^p put on the sensor's ADU, no dark level subtracted after it; level and noise before "
        f"the curve from the star-free pixels' file levels 0 and ≤ 1 ({n} samples; shares at 0, 1, 2, 3 measured/"
        f"model {shares})"
    )
    gamma = Estimate(1.0 / p, p_sig / p**2 if np.isfinite(p_sig) else None, "measured", f"1/p: {why}")
    curved = dataclasses.replace(
        sensor,
        gain=assumed(1.0, f"{why}; the curve hides the photon transfer: gain 1 e/ADU taken"),
        read_noise=Estimate(bg.sigma_adu, None, "measured", f"{why}; noise taken as read noise"),
        bias=Estimate(bg.level_adu, None, "measured", why),
        dark_subtract=Estimate(0.0, None, "measured", why),
        mode="effective",
        transfer=None,
    )
    return PowerResponse(gamma, curved, bg)


__all__ = [
    "LEVELS",
    "file_level_fractions",
    "CurvedBackground",
    "level_thresholds",
    "curved_background",
    "PowerResponse",
    "power_response",
]
