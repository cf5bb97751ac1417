"""The text-map formatting compiled from C (``_ctext.c``), with the interface of its numba
twin :func:`ipmap.formats._text_kernels.format_rows`: the same bytes for the same values."""

from __future__ import annotations

from typing import Any

import numpy as np

from ipmap._native import I64, P, array, load_library, ptr
from ipmap.formats._decimal import MAX_VALUE_BYTES, powers_of_ten

_SIGNATURES = {"format_rows": (I64, [P, I64, I64, P, P, P])}
MODULE = "ipmap.formats._ctext"
_lib: Any = None


def load() -> bool:
    """Load the compiled library; False when it was not built (or cannot be loaded)."""
    global _lib
    if _lib is None:
        _lib = load_library(MODULE, _SIGNATURES)
    return _lib is not None


def format_rows(values: np.ndarray, buf: np.ndarray) -> int:
    """See :func:`ipmap.formats._text_kernels.format_rows`."""
    vp = ptr(array(values, "values", 2), np.float64, "values", 2)
    rows, cols = values.shape
    bp = ptr(buf, np.uint8, "buf", 1, written=True)
    if len(buf) < rows * cols * MAX_VALUE_BYTES + rows:
        raise ValueError("buf: too small for these values")
    p10_hi, p10_lo = powers_of_ten()
    return int(_lib.format_rows(vp, rows, cols, bp, p10_hi.ctypes.data, p10_lo.ctypes.data))
