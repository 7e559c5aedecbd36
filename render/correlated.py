"""Pixel noise correlated between neighbouring pixels, with the per-pixel σ of the white model.

Real frames that were demosaiced, resampled, compressed or smoothed carry noise correlated over a
pixel or two (``[sensor] noise_correlation_px``). Rendered here as the white detector noise of
:mod:`startrack.render.sensor` (Poisson shot noise and read noise, electrons) convolved with a
separable, pixel-sampled Gaussian of σ = ``noise_correlation_px``: the 1-D kernel
``k(i) ∝ exp(-i²/(2σ²))``, ``|i| <= max(1, ceil(4σ))``, is normalised to ``Σ k² = 1``, so where the
expected charge is uniform every pixel keeps the white model's variance while neighbours share
noise. Its autocorrelation is ``ρ(dx, dy) = a(dx) a(dy)`` with ``a(d) = Σ_i k(i) k(i + d)``, and the
variance of the mean of an m×m block is ``(σ²/m²) · R_m`` with
``R_m = [(1/m) Σ_{|d|<m} (m - |d|) a(d)]²`` (1 for white noise, at most m²): :func:`block_ratio`.

The charge is then ``min(λ + shot, full_well) + read`` (both correlated, reflected at the borders)
and digitised as in the white model: ``clip(floor(v/gain + bias + ½), 0, 2**bits - 1)``. A star's own
shot noise is spread over its neighbours the same way (its mean charge is unchanged). Pixel
convention (docs/architecture.md): ``image[y, x]``.
"""

from __future__ import annotations

import numpy as np

from startrack.render.sensor import SensorModel, charge_map


def correlation_kernel(sigma_px: float) -> np.ndarray:
    """The 1-D kernel (2r+1,) of the module docstring: sampled Gaussian of σ ``sigma_px``, ``Σ k² = 1``."""
    s = float(sigma_px)
    if not (s > 0 and np.isfinite(s)):
        raise ValueError(f"noise correlation σ must be > 0 px, got {sigma_px!r}")
    r = max(1, int(np.ceil(4.0 * s)))
    i = np.arange(-r, r + 1, dtype=float)
    k = np.exp(-0.5 * (i / s) ** 2)
    return k / np.sqrt(np.sum(k * k))


def autocorrelation_1d(sigma_px: float, max_lag: int) -> np.ndarray:
    """``a(d)`` for ``d = 0 .. max_lag`` (``a(0) = 1``); all 1 at lag 0 and 0 beyond for ``sigma_px = 0``."""
    out = np.zeros(int(max_lag) + 1)
    if float(sigma_px) <= 0:
        out[0] = 1.0
        return out
    k = correlation_kernel(sigma_px)
    full = np.correlate(k, k, mode="full")[k.size - 1 :]  # lags 0, 1, ...
    n = min(full.size, out.size)
    out[:n] = full[:n]
    return out


def block_ratio(sigma_px, m: int) -> np.ndarray:
    """``R_m``: m² × the variance of m×m block means over the per-pixel variance (1 for white noise).

    ``sigma_px``: scalar or array of kernel σ (px, >= 0); returns an array of its shape.
    """
    s = np.atleast_1d(np.asarray(sigma_px, float))
    d = np.arange(m)
    w = np.where(d == 0, m, 2 * (m - d)).astype(float)  # lags ±d counted once each
    out = np.array([(np.dot(w, autocorrelation_1d(v, m - 1)) / m) ** 2 for v in s.ravel()])
    return out.reshape(np.shape(sigma_px))


def sigma_for_block_ratio(ratio: float, m: int, hi_px: float = 4.0) -> float:
    """The kernel σ (px) whose :func:`block_ratio` is ``ratio`` (bisection; 0 at or below 1, ``hi_px`` at most)."""
    r = float(ratio)
    if not np.isfinite(r) or r <= 1.0:
        return 0.0
    if r >= float(block_ratio(hi_px, m)):
        return float(hi_px)
    lo, hi = 0.0, float(hi_px)
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if float(block_ratio(mid, m)) < r else (lo, mid)
    return 0.5 * (lo + hi)


def correlate_field(field: np.ndarray, k: np.ndarray) -> np.ndarray:
    """``field`` (H, W) correlated by the separable 1-D kernel ``k`` along both axes (reflected borders)."""
    from scipy.ndimage import correlate1d

    return correlate1d(correlate1d(field, k, axis=0, mode="reflect"), k, axis=1, mode="reflect")


def correlated_adu(lam_e, sensor: SensorModel, sigma_px: float, rng: np.random.Generator) -> np.ndarray:
    """ADU values (uint16, shape of the 2-D ``lam_e``) with noise correlated by ``sigma_px`` (module docstring).

    Draws, in order, the Poisson charges and the read noise of every pixel from ``rng``.
    """
    lam = charge_map(lam_e)
    k = correlation_kernel(sigma_px)
    shot = rng.poisson(lam).astype(float) - lam
    v = np.minimum(lam + correlate_field(shot, k), sensor.full_well_e)
    if sensor.read_noise_e > 0:
        v += correlate_field(sensor.read_noise_e * rng.standard_normal(lam.shape), k)
    return sensor.digitise(v).astype(np.uint16)


__all__ = [
    "correlation_kernel",
    "correlate_field",
    "autocorrelation_1d",
    "block_ratio",
    "sigma_for_block_ratio",
    "correlated_adu",
]
