"""Optics across the field: the normalised field radius, the PSF width there and the vignetting.

Both follow the scene's ``[optics]`` and ``[vignetting]`` sections (startrack.scene_schema):

- the normalised field radius of pixel (x, y) is ``ρ = hypot(x - cx, y - cy) / (½ hypot(W, H))``
  with (cx, cy) = ((W-1)/2, (H-1)/2) the imager centre, so ρ = 1 at the imager's outer corners;
- the PSF's σ there is ``σ0 (1 + a ρ²)`` (``psf_sigma_radial_fraction`` a);
- the relative throughput is ``max(0, 1 + v2 ρ² + v4 ρ⁴)`` (``radial_coeffs`` [v2, v4]).

Pixels follow docs/architecture.md: (0, 0) is the centre of the top-left pixel.
"""

from __future__ import annotations

import numpy as np


def normalised_field_radius(x_px, y_px, width_px: int, height_px: int) -> np.ndarray:
    """ρ of pixel positions: distance from the imager centre over the half-diagonal ½ hypot(W, H) (1 at the corners).

    Parameters
    ----------
    x_px, y_px : array_like
        Pixel positions, px.
    width_px, height_px : int
        Imager size, px.

    Returns
    -------
    ndarray
        ρ, dimensionless, the broadcast shape of ``x_px`` and ``y_px``.
    """
    cx, cy = (width_px - 1) / 2.0, (height_px - 1) / 2.0
    half_diag = 0.5 * np.hypot(width_px, height_px)
    return np.hypot(np.asarray(x_px, float) - cx, np.asarray(y_px, float) - cy) / half_diag


def psf_sigma_at(x_px, y_px, sigma_px: float, radial_fraction: float, width_px: int, height_px: int):
    """The PSF σ (px) at pixel positions: ``sigma_px (1 + radial_fraction ρ²)``.

    Returns the float ``sigma_px`` itself when ``radial_fraction`` is 0 (the PSF is the same
    everywhere), else an array of the positions' shape.
    """
    if radial_fraction == 0:
        return float(sigma_px)
    rho = normalised_field_radius(x_px, y_px, width_px, height_px)
    return float(sigma_px) * (1.0 + float(radial_fraction) * rho**2)


def vignetting_throughput(x_px, y_px, radial_coeffs, width_px: int, height_px: int) -> np.ndarray:
    """Relative throughput ``max(0, 1 + v2 ρ² + v4 ρ⁴)`` at pixel positions (``radial_coeffs = (v2, v4)``)."""
    v2, v4 = (float(c) for c in radial_coeffs)
    rho2 = normalised_field_radius(x_px, y_px, width_px, height_px) ** 2
    return np.maximum(0.0, 1.0 + v2 * rho2 + v4 * rho2**2)


def throughput_map(radial_coeffs, width_px: int, height_px: int) -> np.ndarray:
    """The throughput of every pixel, (H, W) float64."""
    y, x = np.mgrid[0:height_px, 0:width_px]
    return vignetting_throughput(x, y, radial_coeffs, width_px, height_px)


__all__ = ["normalised_field_radius", "psf_sigma_at", "vignetting_throughput", "throughput_map"]
