"""Colour channels with their own noise: a demosaiced colour camera written as RGB, read back as grey.

A colour camera's file holds three channels, each digitised on its own; startrack's reader averages
them (:func:`startrack.imageio.to_grey`), so a real colour frame's grey levels come in steps of 1/3 ADU
and its noise is the mean of three partly shared noises (openstartracker's frames: 17 % of pixels
differ between R and G, whose noise correlates by ~0.4). Three equal channels give 1-ADU steps
instead, and below ~0.5 ADU of noise the centroider then sees integer data at its quantisation
floor, which a real colour frame never is.

With ``[output] channel_noise_correlation`` ρ < 1 every channel ``c`` gets the expected charge λ of
the mono model and a noise of its own that shares the share ρ of its variance with the other
channels::

    shot_c = √ρ s₀ + √(1-ρ) s_c,   s_k = Poisson(λ) - λ   (independent draws)
    read_c = √ρ r₀ + √(1-ρ) r_c,   r_k ~ N(0, read_noise_e²)
    v_c = min(λ + shot_c, full_well) + read_c
    adu_c = clip(floor(v_c / gain + bias + ½), 0, 2**bits - 1)

so each channel keeps the mono model's mean and variance and any two channels' noise correlates by
ρ (before digitising). With ``[sensor] noise_correlation_px`` > 0 each noise field is correlated
between pixels as in :mod:`startrack.render.correlated`. Pixel convention (docs/architecture.md):
``image[y, x]``; the channels are the last axis, ``(H, W, C)``.
"""

from __future__ import annotations

import numpy as np

from startrack.render.sensor import SensorModel, charge_map

#: the channels a colour file holds
N_CHANNELS = 3


def _mixed(common: np.ndarray, own: np.ndarray, rho: float) -> np.ndarray:
    return np.sqrt(rho) * common + np.sqrt(1.0 - rho) * own


def channel_adu(
    lam_e,
    sensor: SensorModel,
    rho: float,
    rng: np.random.Generator,
    sigma_px: float = 0.0,
    n_channels: int = N_CHANNELS,
) -> np.ndarray:
    """ADU of ``n_channels`` channels, ``(H, W, n_channels)`` uint16, for the expected charges ``lam_e`` (H, W).

    ``rho``: the channels' noise correlation in [0, 1] (module docstring); ``sigma_px`` > 0 also correlates
    each noise field between neighbouring pixels (:func:`startrack.render.correlated.correlation_kernel`).
    Draws, in order, the shared and then each channel's Poisson charges, then the shared and each channel's
    read noise, from ``rng``.
    """
    lam = charge_map(lam_e)
    r = float(rho)
    if not 0.0 <= r <= 1.0:
        raise ValueError(f"channel noise correlation must be in [0, 1], got {rho!r}")
    if int(n_channels) < 1:
        raise ValueError(f"need at least one channel, got {n_channels!r}")

    smooth = _smoother(sigma_px)
    shot = [smooth(rng.poisson(lam).astype(float) - lam) for _ in range(n_channels + 1)]
    if sensor.read_noise_e > 0:
        read = [smooth(sensor.read_noise_e * rng.standard_normal(lam.shape)) for _ in range(n_channels + 1)]
    else:
        read = [np.zeros(lam.shape)] * (n_channels + 1)
    out = np.empty(lam.shape + (int(n_channels),), np.uint16)
    for c in range(int(n_channels)):
        v = np.minimum(lam + _mixed(shot[0], shot[c + 1], r), sensor.full_well_e) + _mixed(read[0], read[c + 1], r)
        out[..., c] = sensor.digitise(v)
    return out


def _smoother(sigma_px: float):
    """The noise fields' spatial correlation: identity for ``sigma_px`` 0, else the correlated model's kernel."""
    if float(sigma_px) <= 0:
        return lambda field: field
    from startrack.render.correlated import correlate_field, correlation_kernel

    k = correlation_kernel(sigma_px)
    return lambda field: correlate_field(field, k)


def channel_correlation(channels, mask=None) -> float:
    """The mean over channel pairs of the correlation of their values, ``(H, W, C)`` (over ``mask``, (H, W) bool).

    NaN with fewer than two channels or no spread; what :func:`channel_adu`'s ρ gives after digitising.
    """
    a = np.asarray(channels, float)
    if a.ndim != 3 or a.shape[2] < 2:
        return float("nan")
    v = a[mask] if mask is not None else a.reshape(-1, a.shape[2])
    if v.shape[0] < 2:
        return float("nan")
    c = np.corrcoef(v, rowvar=False)
    iu = np.triu_indices(c.shape[0], 1)
    vals = c[iu]
    return float(np.mean(vals)) if np.all(np.isfinite(vals)) else float("nan")


__all__ = ["channel_adu", "channel_correlation", "N_CHANNELS"]
