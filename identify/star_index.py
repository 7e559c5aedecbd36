"""The integer type of catalogue-row indices stored in the star databases (docs/architecture.md, memory).

The Pyramid pairs (``pair_rows``) and the NDSIA triangles (``stars``) hold catalogue rows, read in no
order by the searches: a memory-mapped database has those members wholly in memory after a few frames
(its pages are mapped 64 kB at a time), so their width is resident memory and bytes written at set-up.
Catalogues of up to 65,536 stars (all that the memory budget allows at the fields of the real sets)
take uint16, larger ones int32.
"""

from __future__ import annotations

import numpy as np

#: most catalogue rows whose indices are kept as uint16 (rows 0 … 65,535)
MAX_UINT16_STARS = 1 << 16


def star_index_dtype(n_stars: int) -> np.dtype:
    """The dtype of the catalogue-row indices of a database over ``n_stars`` stars: uint16 up to
    :data:`MAX_UINT16_STARS`, else int32."""
    n = int(n_stars)
    if n < 0:
        raise ValueError(f"n_stars must be >= 0, got {n_stars!r}")
    return np.dtype(np.uint16) if n <= MAX_UINT16_STARS else np.dtype(np.int32)


__all__ = ["MAX_UINT16_STARS", "star_index_dtype"]
