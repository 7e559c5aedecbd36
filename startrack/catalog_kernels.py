"""Compiled look-ups of the star catalogue (issue 13): HIP numbers to rows through the catalogue's table.

:meth:`startrack.catalog.Catalog.rows_of` runs ~10 times a frame on a few dozen HIP numbers; its range
checks and gather were four small array calls (~10 µs); :func:`table_rows` is one pass.
"""

from __future__ import annotations

from startrack.compiled import njit


@njit(cache=True, nogil=True)
def table_rows(table, hip, rows_out):
    """``rows_out[i] = table[hip[i]]`` for every HIP number (int64 arrays); False, ``rows_out`` unfinished, at
    the first HIP number outside the table or absent from it (``table`` -1: the caller then says which)."""
    n = table.shape[0]
    for i in range(hip.shape[0]):
        h = hip[i]
        if h < 0 or h >= n:
            return False
        r = table[h]
        if r < 0:
            return False
        rows_out[i] = r
    return True


__all__ = ["table_rows"]
