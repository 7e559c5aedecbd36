"""The camera's output stage: from the sensor's ADU to the values its file stores (``[output]`` of a scene).

With ``M = 2**bit_depth - 1`` and ``a`` the sensor's ADU (already clipped to [0, M])::

    v = M (a / M) ** (1 / gamma) - dark_subtract_adu       # tone curve, then the subtracted dark level
    stored = clip(floor(v + 1/2), 0, M)                      # uint8 when bit_depth = 8, else uint16

With the defaults (gamma 1, no dark subtraction) ``stored`` is ``a`` itself, bit for bit. What the
file format adds (three equal channels for ``rgb``, JPEG coding) is done when the frame is written
(startrack.frames).
"""

from __future__ import annotations

import numpy as np


def sample_dtype(bit_depth: int) -> np.dtype:
    """The stored sample type: uint8 for an 8-bit sensor, else uint16."""
    return np.dtype(np.uint8) if int(bit_depth) <= 8 else np.dtype(np.uint16)


def stored_levels(adu, output, bit_depth: int) -> np.ndarray:
    """The values the camera's file holds for sensor ADU ``adu`` (module docstring).

    Parameters
    ----------
    adu : (H, W) integer array
        Sensor output, ADU in [0, 2**bit_depth - 1].
    output : startrack.scene.OutputSpec
        ``gamma`` and ``dark_subtract_adu`` are used.
    bit_depth : int
        The sensor's ADC bits.

    Returns
    -------
    (H, W) uint8 (``bit_depth`` 8) or uint16 array.
    """
    dtype = sample_dtype(bit_depth)
    a = np.asarray(adu)
    if output.gamma == 1.0 and output.dark_subtract_adu == 0.0:
        return a if a.dtype == dtype else a.astype(dtype)
    full = float((1 << int(bit_depth)) - 1)
    v = a.astype(float)
    if output.gamma != 1.0:
        v = full * (v / full) ** (1.0 / float(output.gamma))
    v = np.floor(v - float(output.dark_subtract_adu) + 0.5)
    return np.clip(v, 0.0, full).astype(dtype)


__all__ = ["stored_levels", "sample_dtype"]
