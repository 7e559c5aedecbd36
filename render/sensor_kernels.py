"""Compiled (numba) kernel of the constant-level sampler (:class:`startrack.render.sensor.ConstantLevelSampler`).

:func:`_table_lookup` is ``np.take(table, index)`` for uint16 tables and indices without the int64 copy of
the indices that ``np.take`` makes first: a 1024² frame's 2**20 draws in ~0.6 ms instead of ~2.3 ms.
"""

from __future__ import annotations

from startrack.compiled import njit


@njit(cache=True, nogil=True)
def _table_lookup(table, index, out):
    """``out[i] = table[index[i]]`` for every ``i`` (``index`` (N,) uint16, every value a row of ``table``)."""
    for i in range(index.shape[0]):
        out[i] = table[index[i]]
