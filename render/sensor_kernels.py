"""Compiled (numba) kernels of the constant-level sampler (:class:`startrack.render.sensor.ConstantLevelSampler`).

:func:`_lookup_marking` is ``np.take(table, draws)`` for uint16 tables and draws (without the int64 copy of
the draws that ``np.take`` makes first) that lists, in the same pass, the draws the table does not settle
(those that hit its sentinel): a 1024² frame's 2**20 draws in ~0.8 ms instead of ~3 ms for ``np.take``,
``==`` and ``np.flatnonzero``. :func:`_digitise` is the ADC of :func:`startrack.render.sensor.sample_adu`.
"""

from __future__ import annotations

import numpy as np

from startrack.compiled import njit


@njit(cache=True, nogil=True)
def _lookup_marking(table, head, body, out, sentinel, marked):
    """``out[i] = table[d[i]]`` for the draws ``d = head ++ body`` (uint16, ``out.size`` of them, ``body`` may be
    longer); the indices ``i`` where ``out[i] == sentinel`` go to ``marked`` (int64, ``out.size``) in
    increasing order. Returns how many.

    Blocks of 1024 draws are looked up with a running "sentinel seen" flag (no branch, no index store per
    draw) and only the rare blocks that hold one are scanned again.
    """
    n = out.shape[0]
    h = min(head.shape[0], n)
    m = 0
    for i in range(h):
        out[i] = table[head[i]]
        if out[i] == sentinel:
            marked[m] = i
            m += 1
    block = 1024
    for start in range(h, n, block):
        stop = min(n, start + block)
        seen = 0
        for i in range(start, stop):
            a = table[body[i - h]]
            out[i] = a
            seen |= a == sentinel
        if seen:
            for i in range(start, stop):
                if out[i] == sentinel:
                    marked[m] = i
                    m += 1
    return m


@njit(cache=True, nogil=True)
def _digitise(counts, z, read_noise_e, full_well_e, gain_e_per_adu, bias_adu, max_adu, out):
    """The ADC of :func:`startrack.render.sensor.sample_adu`, in numpy's float64 arithmetic and order:
    ``out[i] = clip(floor((min(counts[i], full_well_e) + read_noise_e * z[i]) / gain_e_per_adu + bias_adu
    + 0.5), 0, max_adu)`` (no read-noise term when ``z`` is empty)."""
    noisy = z.shape[0] > 0
    for i in range(counts.shape[0]):
        c = float(counts[i])
        if c > full_well_e:
            c = full_well_e
        if noisy:
            c += read_noise_e * z[i]
        a = np.floor(c / gain_e_per_adu + bias_adu + 0.5)
        if a < 0.0:
            a = 0.0
        elif a > max_adu:
            a = max_adu
        out[i] = np.uint16(a)
