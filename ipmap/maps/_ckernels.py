"""The terrain and distance-transform kernels compiled from C (``_cmaps.c``), with the
interface of their numba twins in :mod:`ipmap.maps.terrain` and :mod:`ipmap.maps.esdf` (the
``*_py`` functions): the same arguments and the same results, bit for bit.

Every array is checked here (dtype, layout, shape, writability) before its pointer reaches C.
The distance-transform passes over a volume run on several threads, each over its own grid
planes or columns (ctypes releases the GIL): no thread writes where another reads, so the
result is the same for any thread count.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ipmap._native import F64, I64, P, array, int64, load_library, pieces, ptr, run_pieces

_SIGNATURES = {
    "run_top": (None, [P, P, P, P, I64, I64, I64, P]),
    "link_labels": (None, [P, P, I64, I64, F64, P]),
    "plane_fit": (None, [P, P, I64, I64, P, I64, P, P, P]),
    "edges": (None, [P, P, P, P, P, P, P, I64, I64, F64, I64, P, P]),
    "feature_transform_planes": (I64, [P, I64, I64, I64, I64, I64, P, P]),
    "feature_transform_columns": (I64, [I64, I64, I64, I64, I64, P, P]),
    "surface_distance": (None, [P, P, P, P, I64, I64, I64, F64, I64, I64, P]),
}
MODULE = "ipmap.maps._cmaps"
_lib: Any = None


def load() -> bool:
    """Load the compiled library; False when it was not built (or cannot be loaded)."""
    global _lib
    if _lib is None:
        _lib = load_library(MODULE, _SIGNATURES)
    return _lib is not None


def _grid(a: np.ndarray, dtype: Any, what: str, shape: tuple[int, ...], written=False) -> int:
    return ptr(a, dtype, what, written=written, shape=shape)


# ---- terrain ---------------------------------------------------------------------------


def run_top(keys, starts, counts, pick, mask, span) -> np.ndarray:
    """See :func:`ipmap.maps.terrain._run_top_py`."""
    n = len(array(starts, "starts", 1))
    kp = ptr(keys, np.int64, "keys", 1)
    runs = [
        ptr(a, np.int64, what, 1, shape=(n,))
        for a, what in ((starts, "starts"), (counts, "counts"), (pick, "pick"))
    ]
    if n and (
        starts.min() < 0
        or (starts + counts).max() > len(keys)
        or np.any(pick < starts)
        or np.any(pick >= starts + counts)
    ):
        raise ValueError("run_top: runs outside the keys")
    out = np.empty(n, np.int64)
    _lib.run_top(kp, *runs, n, int64(mask, "mask"), int64(span, "span"), out.ctypes.data)
    return out


def link_labels(filled, linkable, max_step) -> np.ndarray:
    """See :func:`ipmap.maps.terrain._link_labels_py`."""
    shape = array(filled, "filled", 2).shape
    parent = np.empty(shape, np.int64)
    _lib.link_labels(
        _grid(filled, np.float64, "filled", shape),
        _grid(linkable, np.bool_, "linkable", shape),
        shape[0],
        shape[1],
        float(max_step),
        parent.ctypes.data,
    )
    return parent


def plane_fit(ground, support, halves) -> tuple[np.ndarray, np.ndarray]:
    """See :func:`ipmap.maps.terrain._plane_fit_py`."""
    shape = array(ground, "ground", 2).shape
    nx, ny = shape
    hp = ptr(halves, np.int64, "halves", 1)
    # a window 2^20 cells wide is wider than any grid; above 2^31 the C sums would overflow
    if len(halves) and (halves.min() < 0 or halves.max() > 2**20):
        raise ValueError("halves: window half-widths must lie in [0, 2^20] cells")
    nh = len(halves)
    scratch = np.empty((nx + 1) * (ny + 1) * 9, np.float64)
    gx = np.full((nh, nx, ny), np.nan)
    gy = np.full((nh, nx, ny), np.nan)
    _lib.plane_fit(
        _grid(ground, np.float64, "ground", shape),
        _grid(support, np.bool_, "support", shape),
        nx,
        ny,
        hp,
        nh,
        scratch.ctypes.data,
        gx.ctypes.data,
        gy.ctypes.data,
    )
    return gx, gy


def edges(low, top, observed, support, limit, gx, gy, robot_h, reach, edge, off) -> None:
    """See :func:`ipmap.maps.terrain._edges_py`: updates ``edge`` and ``off`` in place."""
    shape = array(low, "low", 2).shape
    grids = [
        _grid(a, dtype, what, shape)
        for a, dtype, what in (
            (low, np.float64, "low"),
            (top, np.float64, "top"),
            (observed, np.bool_, "observed"),
            (support, np.bool_, "support"),
            (limit, np.float64, "limit"),
            (gx, np.float64, "gx"),
            (gy, np.float64, "gy"),
        )
    ]
    _lib.edges(
        *grids,
        shape[0],
        shape[1],
        float(robot_h),
        int64(reach, "reach"),
        _grid(edge, np.bool_, "edge", shape, written=True),
        _grid(off, np.float32, "off", (*shape, 2), written=True),
    )


# ---- exact Euclidean distance ----------------------------------------------------------


def _volume(occ: np.ndarray) -> tuple[int, int, int]:
    array(occ, "occ", 3)
    if occ.size >= 2**31:
        raise ValueError("occ: more than 2^31 cells (the nearest-cell indices are int32)")
    return occ.shape


def feature_transform(occ, parallel: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """See :func:`ipmap.maps.esdf._feature_transform_py`; ``parallel``: over the CPUs."""
    nx, ny, nz = _volume(occ)
    op = ptr(occ, np.bool_, "occ", 3)
    d = np.empty((nx, ny, nz), np.float32)
    feat = np.empty((nx, ny, nz), np.int32)
    dp, fp = d.ctypes.data, feat.ctypes.data
    status = run_pieces(
        lambda i0, i1: _lib.feature_transform_planes(op, nx, ny, nz, i0, i1, dp, fp),
        pieces(0, nx, parallel),
    )
    status += run_pieces(
        lambda j0, j1: _lib.feature_transform_columns(nx, ny, nz, j0, j1, dp, fp),
        pieces(0, ny, parallel),
    )
    if any(s < 0 for s in status):
        raise MemoryError("distance transform: out of memory for a grid line")
    return d, feat


def surface_distance(d2, feat, occ, sub, band2, parallel: bool = False) -> np.ndarray:
    """See :func:`ipmap.maps.esdf._surface_distance_py`; ``parallel``: over the CPUs."""
    shape = _volume(occ)
    args = (
        _grid(d2, np.float32, "d2", shape),
        _grid(feat, np.int32, "feat", shape),
        _grid(occ, np.bool_, "occ", shape),
        _grid(sub, np.float32, "sub", (*shape, 3)),
    )
    if feat.size and (int(feat.max()) >= feat.size or int(feat.min()) < -1):
        raise ValueError("feat: cell indices outside the grid")
    out = np.empty(shape, np.float32)
    run_pieces(
        lambda i0, i1: _lib.surface_distance(*args, *shape, float(band2), i0, i1, out.ctypes.data),
        pieces(0, shape[0], parallel),
    )
    return out
