"""Columns of a whitespace-separated table of decimal numbers, parsed in one compiled pass (issue 13).

A cold set-up of a camera parses Hipparcos-2's ``hip2.dat`` (32 MB, 117,955 lines of 27 fields) for the
seven columns the catalogue keeps: ``numpy.loadtxt`` takes ~130 ms of a set-up of ~2 s, tokenising every
field. :func:`parse_columns` reads the bytes once and converts only the wanted fields (~30 ms), each a
plain decimal (an optional sign, digits, an optional point and digits: no exponent) whose integer ``m``
(the digits without the point) is below 2⁵³ and whose fraction has at most 22 digits. Such a value is
``m / 10^f`` with both operands exact doubles, and IEEE division rounds that quotient correctly: the double
``strtod`` (and so ``loadtxt``) gives, bit for bit. Anything else (an exponent, a ``nan``, more digits, a
short line) makes it give up, and the caller parses with ``loadtxt``. Fields are separated by whitespace
only (no comments); the fields after the last wanted one are not read.
"""

from __future__ import annotations

import os

import numpy as np

from startrack.compiled import njit

#: the powers of ten that are exact doubles (10²² is the largest)
_POW10 = np.array([10.0**k for k in range(23)])


@njit(cache=True, nogil=True, inline="always")
def _decimal(buf, a, b):  # pragma: no cover - compiled
    """The value of the plain decimal ``buf[a:b]`` (ASCII) and whether it is one :func:`parse_columns` takes."""
    neg = False
    if buf[a] == 45 or buf[a] == 43:  # '-' or '+'
        neg = buf[a] == 45
        a += 1
    m = np.int64(0)
    digits = 0  # significant: leading zeros not counted
    frac = -1  # digits after the point, -1 before one
    for i in range(a, b):
        c = buf[i]
        if 48 <= c <= 57:
            if digits or c != 48:
                digits += 1
            if digits > 18:
                return 0.0, False
            m = m * 10 + (c - 48)
            if frac >= 0:
                frac += 1
        elif c == 46 and frac < 0:  # '.'
            frac = 0
        else:
            return 0.0, False
    if b - a - (1 if frac >= 0 else 0) < 1 or m >= (np.int64(1) << 53) or frac > 22:
        return 0.0, False  # no digit, or not exact as m / 10^f
    v = np.float64(m) / _POW10[max(frac, 0)]
    return (-v if neg else v), True


@njit(cache=True, nogil=True)
def parse_columns(buf, cols, out):  # pragma: no cover - compiled
    """Fields ``cols`` (ascending 0-based indices of the whitespace-separated fields) of each non-empty line of
    the ASCII bytes ``buf`` (uint8) as float64 into the rows of ``out`` (at least one a line); returns the
    number of lines, or ``-1 - k`` when line ``k`` has a wanted field :func:`_decimal` does not take or
    too few fields (the caller then parses otherwise)."""
    n = buf.shape[0]
    ncol = cols.shape[0]
    i = 0
    row = 0
    while i < n:
        field = 0
        c = 0
        while i < n and buf[i] != 10:
            if buf[i] <= 32:  # space, tab, carriage return
                i += 1
                continue
            j = i
            while j < n and buf[j] > 32:
                j += 1
            if c < ncol and field == cols[c]:
                v, ok = _decimal(buf, i, j)
                if not ok:
                    return -1 - row
                out[row, c] = v
                c += 1
                if c == ncol:  # the line's wanted fields are read: on to its end
                    field += 1
                    while j < n and buf[j] != 10:
                        j += 1
                    i = j
                    break
            field += 1
            i = j
        if field:
            if c != ncol:
                return -1 - row
            row += 1
        i += 1
    return row


def read_columns(path, cols) -> np.ndarray | None:
    """``numpy.loadtxt(path, usecols=cols, dtype=float)`` (a 2-D array, lines by fields) by
    :func:`parse_columns`, or None when the file holds a wanted field that it does not take.

    The file is memory-mapped (its pages are the page cache's: no copy), and the output sized for the
    most lines the file could hold (each wanted line has at least two bytes a field up to the last wanted
    one), of which only the rows written are ever touched: no pass to count the lines."""
    cols = np.asarray(cols, dtype=np.int64)
    if cols.ndim != 1 or cols.size == 0 or np.any(np.diff(cols) <= 0) or cols[0] < 0:
        raise ValueError(f"cols must be ascending field indices, got {cols.tolist()!r}")
    size = os.path.getsize(path)
    if size == 0:
        return np.empty((0, cols.size))
    buf = np.memmap(path, dtype=np.uint8, mode="r").view(np.ndarray)  # (a plain array: the built type)
    out = np.empty((size // (2 * (int(cols[-1]) + 1)) + 1, cols.size))
    rows = parse_columns(buf, cols, out)
    del buf
    return out[:rows] if rows >= 0 else None


__all__ = ["parse_columns", "read_columns"]
