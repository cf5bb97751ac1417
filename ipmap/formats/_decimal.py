"""The constants of ipmap's decimal formatting of text maps (the kernels:
:mod:`ipmap.formats._text_kernels` in numba, ``_ctext.c`` in C), without numba.

10^k for every k the formatting needs, as a double-double from exact rationals, and the
fast path's limits.
"""

from __future__ import annotations

import functools
from fractions import Fraction

import numpy as np

#: Fast-path range of |x|: 10^k for the needed k stays below 1e290, where Dekker's split
#: (x * 2^27) cannot overflow.
_MIN_ABS, _MAX_ABS = 1e-270, 1e270
_K_MIN, _K_MAX = -290, 290
_SPLIT = 134217729.0  # 2^27 + 1

#: Most bytes one value takes: sign, 17 digits, point, 'e', sign, 3 exponent digits, space.
MAX_VALUE_BYTES = 25


@functools.cache
def powers_of_ten() -> tuple[np.ndarray, np.ndarray]:
    """10^k for k in [_K_MIN, _K_MAX] as (hi, lo) doubles: hi the nearest double, lo the
    nearest double to the remainder (exact rational arithmetic; computed on first use, 5 ms,
    which every command importing the text formats would otherwise pay)."""
    ks = range(_K_MIN, _K_MAX + 1)
    hi = np.empty(len(ks))
    lo = np.empty(len(ks))
    for i, k in enumerate(ks):
        exact = Fraction(10) ** k
        hi[i] = float(exact)
        lo[i] = float(exact - Fraction(hi[i]))
    hi.flags.writeable = lo.flags.writeable = False
    return hi, lo
