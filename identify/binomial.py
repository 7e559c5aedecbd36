"""Binomial tail probabilities in log space, exact for integer counts, without scipy.special.

The false-match test (:mod:`startrack.identify.acceptance`) needs ``log10 P(X >= k)`` for
``X ~ Binomial(n, p)`` far into the tail (1e-30 and below). scipy's regularised incomplete beta
gives it, but importing ``scipy.special`` costs ~0.1–0.2 s in every process that identifies a frame;
the counts here are small integers (stars in a field), so the tail is summed term by term instead
(a compiled loop that stops where the terms fall below round-off):

    P(X >= k) = Σ_{j=k}^{n} C(n, j) p^j (1 − p)^(n−j),

relative to its first term, whose logarithm comes from ``math.lgamma`` (no underflow: the result
is exact to ~1e-13 relative wherever it is above the 1e-300 floor of the test).
"""

from __future__ import annotations

import math

import numpy as np

from startrack.compiled import njit

#: log10 of the smallest probability reported (the false-match test's floor)
LOG10_FLOOR = -300.0
_LOG10_E = 1.0 / math.log(10.0)


@njit(cache=True, nogil=True, inline="always")
def _log_sf(k, n, p):
    """log P(X >= k), X ~ Binomial(n, p) (natural log; 0 < p < 1, 1 <= k <= n integers).

    The first term from :func:`math.lgamma`, the next ones by their ratio
    ``(n − j) p / ((j + 1)(1 − p))``, summed relative to the first (rescaled before overflow)
    until a term below 1e-17 of the sum once the terms fall: the rest is smaller still.
    """
    log_first = (
        math.lgamma(n + 1.0)
        - math.lgamma(k + 1.0)
        - math.lgamma(n - k + 1.0)
        + k * math.log(p)
        + (n - k) * math.log1p(-p)
    )
    odds = p / (1.0 - p)
    total, term, offset = 1.0, 1.0, 0.0
    for j in range(k, n):
        ratio = (n - j) * odds / (j + 1.0)
        term *= ratio
        total += term
        if ratio < 1.0 and term < 1e-17 * total:
            break
        if total > 1e250:
            total *= 1e-250
            term *= 1e-250
            offset += 250.0 * math.log(10.0)
    return log_first + math.log(total) + offset


@njit(cache=True, nogil=True)
def _log10_sf_kernel(k, n, p, out):  # pragma: no cover - compiled
    """``out[i] = log10 P(X >= k_i)`` of X ~ Binomial(n_i, p_i) as :func:`log10_binomial_sf` defines it
    (p clipped to [0, 1]; certain 0, impossible the floor); False (``out`` unfinished) when a k or n
    is not a finite integer or an n is negative."""
    for i in range(k.size):
        ki, ni, pi = k[i], n[i], p[i]
        if not (np.isfinite(ki) and np.isfinite(ni)) or ki != np.floor(ki) or ni != np.floor(ni) or ni < 0:
            return False
        if pi < 0.0:
            pi = 0.0
        elif pi > 1.0:
            pi = 1.0
        if ki <= 0 or (pi >= 1.0 and ki <= ni):
            out[i] = 0.0
        elif ki <= ni and pi > 0:
            v = _log_sf(np.int64(ki), np.int64(ni), pi) * _LOG10_E
            out[i] = max(min(v, 0.0), LOG10_FLOOR)
        else:  # k > n, p == 0 (or NaN)
            out[i] = LOG10_FLOOR
    return True


def log10_binomial_sf(k, n, p) -> np.ndarray:
    """log10 P(X >= k) for X ~ Binomial(n, p), elementwise, exact far into the tail.

    Parameters
    ----------
    k, n : array_like of int
        Successes needed and trials (broadcast together with ``p``); integer-valued.
    p : array_like of float
        Success probability of a trial, clipped to [0, 1].

    Returns
    -------
    ndarray of float
        ``k <= 0`` gives 0 (certain), ``k > n`` or ``p == 0`` the floor :data:`LOG10_FLOOR`;
        every value is at least the floor and at most 0.
    """
    k, n, p = (np.asarray(a, float) for a in (k, n, p))
    if not k.shape == n.shape == p.shape:
        k, n, p = np.broadcast_arrays(k, n, p)
    out = np.empty(k.shape)
    flat = [np.array(a, float).reshape(-1) for a in (k, n, p)]  # copies: writeable, C order (the built types)
    if not _log10_sf_kernel(*flat, out.reshape(-1)):
        raise ValueError("k and n must be integers and n >= 0")
    return out


__all__ = ["LOG10_FLOOR", "log10_binomial_sf"]
