"""Compiled decimal formatting of float64 arrays for text maps (numba; the C twin, which
writes the same bytes, is ``_ctext.c``, see :mod:`ipmap.formats._ckernels`).

Each value is written with 17 correctly rounded significant digits, or 15 or 16 where those
are as close (trailing zeros dropped), which any correctly rounding parser (``np.loadtxt``,
``float``) reads back to the very same double. The digits come from the value times 10^k in
double-double arithmetic (Dekker's exact product, no FMA needed), with 10^k itself as a
double-double from exact rationals; the error is below 1e-14 of the last digit. Values
beyond 1e+-270 (and subnormals) are left to Python's ``repr`` (the caller's fallback).
Imported lazily: numba is slow to import.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ipmap.formats._decimal import _K_MIN, _MAX_ABS, _MIN_ABS, _SPLIT, powers_of_ten
from ipmap.formats._decimal import MAX_VALUE_BYTES as MAX_VALUE_BYTES

_P10_HI, _P10_LO = powers_of_ten()  # numba freezes module globals as constants


@njit(cache=True, nogil=True)
def _two_prod(a, b):
    """(p, e) with p + e == a * b exactly (Dekker)."""
    p = a * b
    c = _SPLIT * a
    ah = c - (c - a)
    al = a - ah
    c = _SPLIT * b
    bh = c - (c - b)
    bl = b - bh
    e = ((ah * bh - p) + ah * bl + al * bh) + al * bl
    return p, e


@njit(cache=True, nogil=True)
def _write_value(x, buf, pos, p10_hi, p10_lo, digits):
    """Write x at buf[pos:]; the new position, or -1 if x needs the fallback."""
    if x != x:
        buf[pos] = 110  # n
        buf[pos + 1] = 97  # a
        buf[pos + 2] = 110
        return pos + 3
    neg = x < 0.0 or (x == 0.0 and np.signbit(x))
    a = -x if x < 0.0 else x
    if neg:
        buf[pos] = 45  # -
        pos += 1
    if a == 0.0:
        buf[pos] = 48
        buf[pos + 1] = 46
        buf[pos + 2] = 48
        return pos + 3
    if a == np.inf:
        buf[pos] = 105  # i
        buf[pos + 1] = 110
        buf[pos + 2] = 102
        return pos + 3
    if a < _MIN_ABS or a > _MAX_ABS:
        return -1
    # Decimal exponent from the binary one (log10(2) = 0.30103), off by at most one.
    e10 = int(np.floor((math.frexp(a)[1] - 1) * 0.30102999566398120))
    n = np.int64(0)
    for _ in range(3):  # adjust the exponent and redo
        k = 16 - e10
        p, err = _two_prod(a, p10_hi[k - _K_MIN])
        err += a * p10_lo[k - _K_MIN]
        hi = p + err
        lo = err - (hi - p)
        # hi >= 2^53 is a whole number; the exact value is hi + lo (|lo| <= 8). Near a
        # rounding tie either neighbour is within 0.5 + 1e-14 units of the 17th digit, and
        # that unit is at most 0.9 of the double's spacing: both read back to x.
        n = np.int64(hi) + np.int64(np.floor(lo + 0.5))
        if n < np.int64(10000000000000000):
            e10 -= 1
        elif n >= np.int64(100000000000000000):
            e10 += 1
        else:
            break
    else:
        return -1
    # Shorter is nicer and smaller: 15 or 16 digits where they still read back to x, i.e.
    # lie within the half gap to x's neighbours (h, in units of the 17th digit; the gap
    # below a power of two is half the one above). The margin covers rounding in h.
    h = 0.5 * np.spacing(a) * p10_hi[k - _K_MIN]
    if math.frexp(a)[0] == 0.5:
        h *= 0.5
    whole = np.int64(hi)
    m = (n + 50) // 100 * 100
    if abs(np.float64(m - whole) - lo) < 0.99 * h:
        n = m
    else:
        m = (n + 5) // 10 * 10
        if abs(np.float64(m - whole) - lo) < 0.99 * h:
            n = m
    if n >= np.int64(100000000000000000):
        n //= 10
        e10 += 1
    for i in range(16, -1, -1):
        digits[i] = n % 10
        n //= 10
    last = 16
    while last > 1 and digits[last] == 0:
        last -= 1
    buf[pos] = 48 + digits[0]
    buf[pos + 1] = 46  # .
    pos += 2
    for i in range(1, last + 1):
        buf[pos] = 48 + digits[i]
        pos += 1
    if e10 != 0:
        buf[pos] = 101  # e
        pos += 1
        if e10 < 0:
            buf[pos] = 45
            pos += 1
            e10 = -e10
        if e10 >= 100:
            buf[pos] = 48 + e10 // 100
            pos += 1
        if e10 >= 10:
            buf[pos] = 48 + (e10 // 10) % 10
            pos += 1
        buf[pos] = 48 + e10 % 10
        pos += 1
    return pos


@njit(cache=True, nogil=True)
def format_rows(values, buf):
    """Write the rows of the 2-D float64 ``values`` as space-separated lines into ``buf``
    (at least MAX_VALUE_BYTES per value); returns the byte count, or -1 - (the first row
    holding a value that needs the fallback)."""
    digits = np.empty(17, np.int64)
    pos = 0
    rows, cols = values.shape
    for r in range(rows):
        for c in range(cols):
            if c:
                buf[pos] = 32
                pos += 1
            pos = _write_value(values[r, c], buf, pos, _P10_HI, _P10_LO, digits)
            if pos < 0:
                return -1 - r
        buf[pos] = 10
        pos += 1
    return pos
