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
    "cell_keys": (I64, [P, P, I64, I64, I64, I64, F64, I64, P]),
    "cell_quantiles": (None, [P, I64, I64, F64, F64, I64, P, P]),
    "link_labels": (None, [P, P, I64, I64, F64, P]),
    "plane_fit": (None, [P, P, I64, I64, P, I64, P, I64, P, P]),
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


def cell_keys(ij, z, nx, ny, z0, bits, keys) -> int:
    """See :func:`ipmap.maps.terrain._cell_keys_py`."""
    n = len(array(ij, "ij", 2))
    ijp = ptr(ij, np.int64, "ij", 2, shape=(n, 2))
    z = array(z, "z", 1)
    if z.dtype != np.float64 or len(z) != n or z.strides[0] <= 0 or z.strides[0] % 8:
        raise ValueError("z: float64 heights, one per cell, with a positive stride")
    kp = ptr(keys, np.int64, "keys", 1, written=True, shape=(n,))
    bits = int64(bits, "bits")
    if not 0 < bits < 63 or int64(nx, "nx") * int64(ny, "ny") >= 1 << (63 - bits):
        raise ValueError("bits: the cell index and the height must fit in 63 bits")
    z_stride = z.strides[0] // 8
    got = _lib.cell_keys(ijp, z.ctypes.data, z_stride, n, nx, ny, float(z0), bits, kp)
    if got < 0:
        raise ValueError("cell_keys: a cell outside the grid or a height outside the bits")
    return int(got)


def cell_quantiles(keys, bits, q, z0, span, out, top) -> None:
    """See :func:`ipmap.maps.terrain._cell_quantiles_py`: fills ``out`` (and ``top``)."""
    n = len(array(keys, "keys", 1))
    kp = ptr(keys, np.int64, "keys", 1)
    bits = int64(bits, "bits")
    if not 0 < bits < 63:
        raise ValueError("bits: between 1 and 62")
    if not 0.0 <= float(q) <= 1.0:  # (NaN too) a pick outside its run
        raise ValueError("q: a quantile between 0 and 1")
    size = len(array(out, "out", 1))
    op = ptr(out, np.float64, "out", 1, written=True)
    tp = 0 if top is None else ptr(top, np.float64, "top", 1, written=True, shape=(size,))
    if n and (keys[0] < 0 or (int(keys[-1]) >> bits) >= size or np.any(keys[1:] < keys[:-1])):
        raise ValueError("cell_quantiles: the keys must be sorted, their cells in out")
    _lib.cell_quantiles(kp, n, bits, float(q), float(z0), int64(span, "span"), op, tp)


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
    # the prefix-sum rows the widest window spans, at most all nx + 1 of them
    ring = min(2 * (int(halves.max()) if nh else 0) + 2, nx + 1)
    scratch = np.empty(ring * (ny + 1) * 9, np.float64)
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
        ring,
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
