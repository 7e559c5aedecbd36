"""The memory budget: how much memory startrack lets one process plan for.

Inputs that would need more memory than the machine has (a 20000² image, a
magnitude limit of 9 that asks for 2·10⁸ star pairs, a scene that draws half
the sky) are refused with a clear error, or scaled down with a message, before
anything large is allocated, instead of growing until the operating system
kills the process.

The budget is, in order of precedence:

1. an explicit ``budget_mb`` argument of the functions below;
2. the environment variable ``STARTRACK_MEMORY_BUDGET_MB`` (MiB, a positive number);
3. :data:`DEFAULT_BUDGET_MB` = 2048 MiB (2 GB).

Images are planned at :data:`BYTES_PER_PIXEL_WORK` bytes per pixel on top of
the decoded samples: the grey float32 copy (4 bytes) plus
:data:`CENTROID_WORK_COPIES` float64 working copies for
``startrack.centroid.extract_centroids``. Its peak, measured with
``tracemalloc`` on float32 frames of 1024² to 4096² pixels with 30 to 200
stars (after a first call, which also pays for imports), is 1.13-1.15 float64
copies of the frame beyond the input (the peak RSS of a 4096² frame agrees);
the factor is rounded up to 2 for OpenCV's temporaries, which ``tracemalloc``
does not see. The identification databases are
planned in ``startrack.app.databases`` from the same budget.
"""

from __future__ import annotations

import math
import os

DEFAULT_BUDGET_MB = 2048.0
"""Default memory budget, MiB (2 GB)."""

ENV_VAR = "STARTRACK_MEMORY_BUDGET_MB"
"""Environment variable that sets the budget, MiB."""

CENTROID_WORK_COPIES = 2
"""Float64 copies of the frame that the centroider holds at its peak (measured 1.15, see the module docstring)."""

BYTES_PER_PIXEL_WORK = 4 + 8 * CENTROID_WORK_COPIES
"""Bytes per pixel besides the decoded samples: the grey float32 image and the centroider's float64 copies."""

MAX_CENTROID_FILE_BYTES = 200 * 2**20
"""Largest centroid JSON file read (200 MiB): a million centroids as JSON take ~60 MB."""

MAX_CENTROIDS_PER_FRAME = 1_000_000
"""Most centroids one frame of a centroid file may list."""

_MIB = 2**20


def resolve_budget_mb(budget_mb: float | None = None) -> float:
    """The memory budget in MiB: ``budget_mb`` if given, else ``$STARTRACK_MEMORY_BUDGET_MB``, else 2048.

    Raises
    ------
    ValueError
        If the argument or the environment variable is not a positive finite number.
    """
    if budget_mb is not None:
        value, source = budget_mb, "budget_mb"
    else:
        text = os.environ.get(ENV_VAR, "").strip()
        if not text:
            return DEFAULT_BUDGET_MB
        value, source = text, ENV_VAR
    try:
        mb = float(value)
    except (TypeError, ValueError):
        raise ValueError(
            f"{source} = {value!r} is not allowed: expected a memory budget in MiB (a positive number, e.g. 2048)"
        ) from None
    if not (math.isfinite(mb) and mb > 0):
        raise ValueError(
            f"{source} = {value!r} is not allowed: expected a memory budget in MiB (a positive number, e.g. 2048)"
        )
    return mb


def budget_bytes(budget_mb: float | None = None) -> int:
    """The memory budget in bytes (see :func:`resolve_budget_mb`)."""
    return int(resolve_budget_mb(budget_mb) * _MIB)


def format_bytes(n_bytes: float) -> str:
    """``n_bytes`` as a short human-readable size in powers of 1024 (``"1.5 GB"``, ``"300 MB"``)."""
    n = float(n_bytes)
    for unit, scale in (("TB", 2**40), ("GB", 2**30), ("MB", _MIB), ("kB", 2**10)):
        if n >= scale:
            return f"{n / scale:.4g} {unit}"
    return f"{n:.0f} B"


def budget_text(budget_mb: float | None = None) -> str:
    """``"the memory budget of 2 GB (STARTRACK_MEMORY_BUDGET_MB)"``: for error messages."""
    return f"the memory budget of {format_bytes(budget_bytes(budget_mb))} ({ENV_VAR})"


def image_bytes(width: int, height: int, channels: int = 1, bytes_per_sample: int = 2) -> int:
    """Bytes needed to decode and centroid a ``width`` × ``height`` image.

    The decoded samples (``channels × bytes_per_sample`` a pixel) plus
    :data:`BYTES_PER_PIXEL_WORK` (grey float32 and the centroider's float64 copies).
    """
    return int(width) * int(height) * (int(channels) * int(bytes_per_sample) + BYTES_PER_PIXEL_WORK)


def max_image_pixels(channels: int = 1, bytes_per_sample: int = 2, budget_mb: float | None = None) -> int:
    """The largest number of pixels an image of that sample layout may have under the budget."""
    return budget_bytes(budget_mb) // (int(channels) * int(bytes_per_sample) + BYTES_PER_PIXEL_WORK)


def check_image_size(
    width: int,
    height: int,
    channels: int = 1,
    bytes_per_sample: int = 2,
    name: str = "image",
    budget_mb: float | None = None,
) -> int:
    """Refuse an image that would need more memory than the budget; return the bytes it needs.

    Parameters
    ----------
    width, height : int
        Image size, pixels.
    channels : int
        Samples per pixel (1 grey, 3 RGB, ...).
    bytes_per_sample : int
        1 for 8-bit, 2 for 16-bit, 4 for float32 ...
    name : str
        What the message calls the image (its file name).
    budget_mb : float, optional
        Budget in MiB (default: :func:`resolve_budget_mb`).

    Raises
    ------
    ValueError
        ``"IMAGE: 20000x20000 pixels need ~7.823 GB to process, over the memory budget of 2 GB
        (STARTRACK_MEMORY_BUDGET_MB)"`` (8-bit grey), or when a size is not a positive integer.
    """
    for label, v in (
        ("width", width),
        ("height", height),
        ("channels", channels),
        ("bytes_per_sample", bytes_per_sample),
    ):
        if int(v) != v or v < 1:
            raise ValueError(f"{name}: {label} = {v!r} is not allowed: expected a positive integer")
    need = image_bytes(width, height, channels, bytes_per_sample)
    if need > budget_bytes(budget_mb):
        raise ValueError(
            f"{name}: {int(width)}x{int(height)} pixels need ~{format_bytes(need)} to process, "
            f"over {budget_text(budget_mb)}"
        )
    return need


__all__ = [
    "DEFAULT_BUDGET_MB",
    "ENV_VAR",
    "CENTROID_WORK_COPIES",
    "BYTES_PER_PIXEL_WORK",
    "resolve_budget_mb",
    "budget_bytes",
    "budget_text",
    "MAX_CENTROID_FILE_BYTES",
    "MAX_CENTROIDS_PER_FRAME",
    "format_bytes",
    "image_bytes",
    "max_image_pixels",
    "check_image_size",
]
