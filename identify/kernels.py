"""Star kernel generators: the order in which star triples are tried.

The pattern-shifting generator (Mortari, Bruccoleri & Junkins 2004; Arnas,
Fialho & Mortari 2017) walks index gaps ``dj, dk`` in the outer loops and the
first index in the inner loop, so consecutive triples share as few stars as
possible: a spike at index 0 is left behind after one triple instead of
poisoning the first ``(n-1)(n-2)/2`` of them.
"""

from __future__ import annotations

from collections.abc import Iterator
from functools import lru_cache

import numpy as np


def pattern_shifting_triples(n: int) -> Iterator[tuple[int, int, int]]:
    """Yield every triple ``(i, j, k)``, ``i < j < k < n``, in pattern-shifting order."""
    for dj in range(1, n - 1):
        for dk in range(1, n - dj):
            for i in range(0, n - dj - dk):
                yield i, i + dj, i + dj + dk


@lru_cache(maxsize=64)
def _triples_array(n: int) -> np.ndarray:
    out = np.fromiter((v for t in pattern_shifting_triples(n) for v in t), dtype=np.int32)
    out = out.reshape(-1, 3)
    out.setflags(write=False)
    return out


def pattern_shifting_array(n: int) -> np.ndarray:
    """All triples of :func:`pattern_shifting_triples` as a read-only (M, 3) int32 array (cached)."""
    if n < 3:
        return np.zeros((0, 3), dtype=np.int32)
    return _triples_array(int(n))
